
"""Runs inside the vcan VM: checks raw sockets, the broadcast manager and candump on vcan0."""
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time

import can

CHANNEL = "vcan0"
FRAMES = 1000
BURST_ID = 0x123
PERIODIC_ID = 0x321
PROBE_ID = 0x7FF
PERIOD_S = 0.02
RCVBUF_BYTES = 4 * 1024 * 1024
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
COMPLETED = 42


def open_bus():
    bus = can.Bus(interface="socketcan", channel=CHANNEL)
    # Python under emulation drains slowly; the default queue overflows on bursts.
    bus.socket.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, RCVBUF_BYTES)
    return bus


def send_burst():
    with can.Bus(interface="socketcan", channel=CHANNEL) as bus:
        for sequence in range(FRAMES):
            bus.send(can.Message(arbitration_id=BURST_ID, is_extended_id=False,
                                 data=sequence.to_bytes(4, "little")), timeout=5.0)


def start_candump(log_path):
    if shutil.which("candump") is None:
        return None, None
    log = open(log_path, "w")
    process = subprocess.Popen(["candump", "-L", CHANNEL], stdout=log)
    return process, log


def wait_until_candump_listens(bus, log_path, deadline_s=30.0):
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        bus.send(can.Message(arbitration_id=PROBE_ID, is_extended_id=False, data=b"\x01"))
        time.sleep(0.1)
        with open(log_path) as handle:
            if f"{PROBE_ID:03X}#" in handle.read():
                return True
    return False


def main(out_path):
    results = {}
    receiver = open_bus()
    results["rcvbuf"] = receiver.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    candump_log = os.path.join(os.path.dirname(out_path), "candump.log")
    candump, candump_file = start_candump(candump_log)
    results["candump_installed"] = candump is not None
    if candump is not None:
        results["candump_listening"] = wait_until_candump_listens(receiver, candump_log)

    started = time.monotonic()
    sender = subprocess.Popen([sys.executable, __file__, "send"])
    sequences = []
    while len(sequences) < FRAMES:
        message = receiver.recv(timeout=30.0)
        if message is None:
            break
        if message.arbitration_id == BURST_ID:
            sequences.append(int.from_bytes(message.data, "little"))
    results["sender_returncode"] = sender.wait(timeout=60)
    results["burst_s"] = time.monotonic() - started
    results["burst_in_order"] = sequences == list(range(FRAMES))
    results["burst_received"] = len(sequences)

    periodic_bus = can.Bus(interface="socketcan", channel=CHANNEL)
    task = periodic_bus.send_periodic(
        can.Message(arbitration_id=PERIODIC_ID, is_extended_id=False, data=b"\xaa\x55"), period=PERIOD_S
    )
    results["periodic_task_type"] = f"{type(task).__module__}.{type(task).__qualname__}"
    stamps, payloads = [], set()
    window_end = time.monotonic() + 1.0
    while time.monotonic() < window_end:
        message = receiver.recv(timeout=0.5)
        if message is not None and message.arbitration_id == PERIODIC_ID:
            stamps.append(message.timestamp)
            payloads.add(bytes(message.data))
    task.stop()
    time.sleep(5 * PERIOD_S)
    while receiver.recv(timeout=0.0) is not None:  # drain what was queued before stop
        pass
    after_stop = 0
    quiet_end = time.monotonic() + 10 * PERIOD_S
    while time.monotonic() < quiet_end:
        message = receiver.recv(timeout=0.05)
        if message is not None and message.arbitration_id == PERIODIC_ID:
            after_stop += 1
    intervals = sorted(b - a for a, b in zip(stamps, stamps[1:]))
    results["periodic_count"] = len(stamps)
    results["periodic_payloads"] = sorted(payload.hex() for payload in payloads)
    results["periodic_median_interval_s"] = intervals[len(intervals) // 2] if intervals else None
    results["periodic_after_stop"] = after_stop
    periodic_bus.shutdown()

    if candump is not None:
        candump.send_signal(signal.SIGINT)
        candump.wait(timeout=10)
        candump_file.close()
        burst_lines = [line for line in open(candump_log) if f" {CHANNEL} {BURST_ID:03X}#" in line]
        results["candump_burst_frames"] = len(burst_lines)
        results["candump_first_last"] = [burst_lines[0].split("#")[1].strip(), burst_lines[-1].split("#")[1].strip()] if burst_lines else []
    receiver.shutdown()
    results["in_vm_flag"] = os.environ.get("SUSP_IN_VCAN_VM")
    with open(out_path, "w") as handle:
        json.dump(results, handle)
    return COMPLETED


if __name__ == "__main__":
    if sys.argv[1] == "send":
        send_burst()
    else:
        sys.exit(main(sys.argv[1]))

"""Stop times of a real controller process (README "States and faults", Stop).

For each trigger and signal: start ``python -m firmware_py run`` on a private udp_multicast group,
play 60 sensor sets (a driving vehicle), either keep playing them ("sending") or let the bus go
silent for 0.5 s ("silent"), send the signal, and measure, in this process's monotonic time,
from the signal to the last DAMPER_CMD heard (the fail-safe command of the way out) and to the
process's exit. It uses the lifecycle tests' own helpers (tests/test_lifecycle.py), so it
measures what those tests check. Usage, from the repository root:

    PYTHONPATH=$PWD python docs/results/stop_times.py [--repeats 5] [--json OUT.json]

Wall-clock figures of a shared machine: they are reported, never asserted.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import can

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
import test_lifecycle as life  # noqa: E402  - the tests' helpers, not a test run
from bus_support import multicast_usable, private_multicast_group  # noqa: E402

from firmware_py.bus import set_receive_buffer  # noqa: E402
from firmware_py.codec import DAMPER_CMD  # noqa: E402

TRIGGERS = ("clock", "sensor", "frame", "lockstep")
SIGNALS = (signal.SIGTERM, signal.SIGINT)


def one_stop(group: str, trigger: str, signum: int, bus_state: str) -> dict:
    ready = life.ReadySocket()
    env = dict(os.environ, NOTIFY_SOCKET=ready.name)
    cmd = [sys.executable, "-m", "firmware_py", "run", "--interface", "udp_multicast",
           "--channel", group, "--trigger", trigger, "-q"]
    with can.Bus(interface="udp_multicast", channel=group, receive_own_messages=False) as bus:
        set_receive_buffer(bus, 0)
        listener = life.Listener(bus)
        listener.start()
        process = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env,
                                   text=True)
        feeding = threading.Event()

        def feed():
            while feeding.is_set():
                for frames in life.sensor_sets(10):
                    for frame_id, data in frames:
                        bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
                    time.sleep(life.CONFIG.runtime.period_s)
        try:
            ready.wait_ready(process, life.READY_WITHIN_S)
            for frames in life.sensor_sets(60):
                for frame_id, data in frames:
                    bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
                time.sleep(life.CONFIG.runtime.period_s)
            feeder = None
            if bus_state == "sending":
                feeding.set()
                feeder = threading.Thread(target=feed, daemon=True)
                feeder.start()
            time.sleep(0.5)
            sent_at = time.monotonic()
            process.send_signal(signum)
            process.wait(timeout=life.EXIT_WITHIN_S)
            exited_at = time.monotonic()
            feeding.clear()
            if feeder is not None:
                feeder.join(timeout=2)
        finally:
            if process.poll() is None:
                process.kill()
            process.communicate()
            ready.close()
            time.sleep(0.1)
            listener.done.set()
            listener.join(timeout=2)
    commands = [t for t, m in listener.heard if m.arbitration_id == DAMPER_CMD and t >= sent_at]
    return {"trigger": trigger, "signal": signal.Signals(signum).name, "bus": bus_state,
            "exit_code": process.returncode,
            "to_last_command_ms": (commands[-1] - sent_at) * 1e3 if commands else None,
            "to_exit_ms": (exited_at - sent_at) * 1e3}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="stops per row (default 5)")
    parser.add_argument("--json", type=Path, help="also write every stop to this file")
    args = parser.parse_args()
    group = private_multicast_group(84)
    reason = multicast_usable(group)
    if reason:
        print(f"error: {reason}", file=sys.stderr)
        return 3
    rows = [one_stop(group, trigger, signum, bus_state)
            for bus_state in ("silent", "sending") for trigger in TRIGGERS for signum in SIGNALS
            for _ in range(args.repeats)]
    print(f"load average (1 min) at the end: {os.getloadavg()[0]:.2f}")
    print("| bus | trigger | signal | exit 0 | signal → last DAMPER_CMD, median / max [ms] "
          "| signal → exit, median / max [ms] |")
    print("|---|---|---|---|---|---|")
    keys = sorted({(r["bus"], r["trigger"], r["signal"]) for r in rows},
                  key=lambda k: (k[0] != "silent", TRIGGERS.index(k[1]), k[2]))
    for key in keys:
        group_rows = [r for r in rows if (r["bus"], r["trigger"], r["signal"]) == key]
        to_cmd = [r["to_last_command_ms"] for r in group_rows if r["to_last_command_ms"] is not None]
        to_exit = [r["to_exit_ms"] for r in group_rows]
        ok = sum(r["exit_code"] == 0 for r in group_rows)
        cmd_text = (f"{statistics.median(to_cmd):.1f} / {max(to_cmd):.1f}" if len(to_cmd) == len(group_rows)
                    else f"{len(group_rows) - len(to_cmd)} stops sent none")
        print(f"| {key[0]} | {key[1]} | {key[2]} | {ok}/{len(group_rows)} | {cmd_text} | "
              f"{statistics.median(to_exit):.0f} / {max(to_exit):.0f} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

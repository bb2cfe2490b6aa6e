"""Plant and controller as separate processes on a real bus (udp_multicast or socketcan).

    python -m plant_sim run --interface BUS --channel CH --track T ... --lockstep|--realtime
        --metrics-out DIR/plant.npz
    python -m firmware_py run --interface BUS --channel CH --mode M --trigger frame|clock
        --duration S

This process only listens on the same channel and logs every frame (``can.log``, timestamps as
received here: wall clock). The plant's recorder comes back as ``plant.npz``. Lockstep means the
plant waits for each DAMPER_CMD before its next 10 ms step (``plant_sim run --lockstep``) while the
controller runs its frame trigger; ``--realtime`` runs both on the wall clock (controller on its
clock trigger). Passive runs start no controller.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np

from hil.record import RunRecord

DEFAULT_CHANNELS = {"udp_multicast": "239.74.163.2", "socketcan": "vcan0"}
PLANT_DAMPER = {"sky-cg": "semi-active", "sky-ra": "semi-active", "passive": "passive",
                "passive-ride": "passive-ride", "passive-handling": "passive-handling"}
MODE_REQ = {"sky-cg": "SKYHOOK_CG", "sky-ra": "SKYHOOK_RA"}
STARTUP_S = 3.0          # the controller process opens its bus before the plant's first frame
SHUTDOWN_S = 10.0


class _Sniffer(can.Listener):
    """Logs every frame on the channel; the controller's frames are marked as transmissions."""

    def __init__(self, path: Path, controller_ids: frozenset[int]):
        self.writer = can.Logger(str(path))
        self.controller_ids = controller_ids
        self.count = 0
        self.lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        msg.is_rx = msg.arbitration_id not in self.controller_ids
        with self.lock:
            self.writer.on_message_received(msg)
            self.count += 1

    def stop(self) -> None:
        with self.lock:
            self.writer.stop()


def _bus(interface: str, channel: str) -> can.BusABC:
    kwargs = {"interface": interface, "channel": channel}
    if interface == "udp_multicast":
        kwargs["receive_own_messages"] = False
    return can.Bus(**kwargs)


def run_separate_processes(config, controller: str, track: str, speed_kmh: float, duration_s: float,
                           seed: int, *, bus: str, channel: str | None, realtime: bool,
                           log_path: Path, out_dir: Path) -> RunRecord:
    from firmware_py.codec import sent_frame_ids  # noqa: PLC0415
    channel = channel or DEFAULT_CHANNELS[bus]
    npz_path = out_dir / "plant.npz"
    config_args = ["--config", config.source] if config.source != "<defaults>" else []
    active = controller in MODE_REQ
    plant_cmd = [sys.executable, "-m", "plant_sim", "run", "--interface", bus, "--channel", channel,
                 "--track", track, "--speed-kmh", repr(speed_kmh), "--duration", repr(duration_s),
                 "--seed", str(seed), "--damper", PLANT_DAMPER[controller],
                 "--realtime" if realtime else "--lockstep", "--metrics-out", str(npz_path), *config_args]
    if active:
        plant_cmd += ["--mode-req", MODE_REQ[controller]]
    ctrl_cmd = [sys.executable, "-m", "firmware_py", "run", "--interface", bus, "--channel", channel,
                "--mode", controller, "--trigger", "clock" if realtime else "frame", "-q", *config_args]

    sniffer_bus = _bus(bus, channel)
    sniffer = _Sniffer(log_path, sent_frame_ids())
    notifier = can.Notifier(sniffer_bus, [sniffer], timeout=0.05)
    ctrl = None
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    try:
        with open(out_dir / "processes.log", "w", encoding="utf-8") as plog:
            if active:
                ctrl = subprocess.Popen(ctrl_cmd, stdout=plog, stderr=subprocess.STDOUT, env=env)
                time.sleep(STARTUP_S)
                if ctrl.poll() is not None:
                    raise RuntimeError(f"controller process exited early ({ctrl.returncode}); "
                                       f"see {out_dir / 'processes.log'}")
            plog.write("$ " + " ".join(plant_cmd) + "\n")
            plog.flush()
            plant = subprocess.run(plant_cmd, stdout=plog, stderr=subprocess.STDOUT, env=env,
                                   timeout=max(60.0, 20.0 * duration_s), check=False)
            if plant.returncode != 0:
                raise RuntimeError(f"plant process failed ({plant.returncode}); see {out_dir / 'processes.log'}")
    finally:
        if ctrl is not None and ctrl.poll() is None:
            ctrl.send_signal(signal.SIGTERM)   # the controller sends its fail-safe frame and exits
            try:
                ctrl.wait(timeout=SHUTDOWN_S)
            except subprocess.TimeoutExpired:
                ctrl.kill()
                ctrl.wait()
        time.sleep(0.2)   # the last frames reach the sniffer
        notifier.stop()
        sniffer.stop()
        sniffer_bus.shutdown()
    return record_from_npz(npz_path, config)


def record_from_npz(path: Path, config) -> RunRecord:
    """The plant's recorder saved by ``plant_sim run --metrics-out`` (PlantRecorder.to_npz)."""
    from plant_sim import dynamics  # noqa: PLC0415
    from plant_sim.vehicle import PlantRecorder  # noqa: PLC0415
    from hil.harness import record_from_recorder  # noqa: PLC0415
    with np.load(path) as data:
        fs = float(data["sample_rate_hz"])
        rec = PlantRecorder(1, fs, data["static_tire_load"], data["free_stroke_bump"], data["free_stroke_rebound"])
        columns = np.column_stack([data[name] for name in dynamics.REC_NAMES])
    buffer = rec.reserve(columns.shape[0])
    buffer[: columns.shape[0]] = columns
    rec.rows = columns.shape[0]
    return record_from_recorder(rec, config)

"""What the command's age does by itself, without a bus or a wall clock: the plant and the
controller in closed loop in this process, each DAMPER_CMD acting a fixed DELAY after its
sensor sample (the sensor trigger: about 0.5 ms; the clock trigger: wherever its grid falls,
up to a period; the lockstep harness: 8 ms). Deterministic: the same arguments give the same
table.

    python docs/results/trigger_delay.py [--tracks T,...] [--controllers C,...] [--delays-ms D,...]

Same vehicle (nominal), seed 1, run-up, track length and metrics window as ``hil run``.
"""
from __future__ import annotations

import argparse
import logging

import can
import numpy as np

from firmware_py.config import load_config
from firmware_py.runtime import ControllerCore
from firmware_py.types import ControlMode
from hil.harness import DEFAULT_SETTLE_S, metrics_window, record_from_recorder, resolve_run, track_is_flat_over
from hil.metrics import dynamic_tire_load_rms
from plant_sim.params import load_vehicle
from plant_sim.vehicle import VehiclePlant, drive_profile


def run(config, track_name: str, controller: str, delay_s: float, seed: int = 1) -> dict:
    period = float(config.runtime.period_s)
    phase = float(config.plant.sensor_phase_s)
    if not 0.0 <= delay_s < period:
        raise ValueError(f"delay {delay_s} s: give one in [0, {period}) s")
    mode = ControlMode.from_cli(controller)
    track, speed, on_track = resolve_run(track_name, None, None, seed)
    drive = drive_profile(load_vehicle("nominal"), speed, True)
    window = metrics_window(drive, on_track, DEFAULT_SETTLE_S,
                            ramp_is_flat=track_is_flat_over(track, drive.ramp_m))
    cycles = int(round(window["end_s"] / period))
    plant = VehiclePlant("nominal", track, speed, seed, damper="semi-active", mode_request=int(mode))
    core = ControllerCore(config, mode)
    for k in range(cycles):
        for msg in plant.sensor_frames(k * period):      # the plant advances to the sample
            core.on_frame(msg.arbitration_id, bytes(msg.data), msg.timestamp)
        t_command = k * period + phase + delay_s
        for frame_id, data in core.cycle(t_command):
            plant.on_frame(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False,
                                       timestamp=t_command))
    plant.advance(cycles * period)
    record = record_from_recorder(plant.recorder, config)
    keep = (record.t >= window["start_s"]) & (record.t < window["end_s"])
    dtl = [dynamic_tire_load_rms(record.tire_force_N[keep, i], record.tire_static_N[i]) / 1e3 for i in range(4)]
    return {"heave_rms": float(np.sqrt(np.mean(record.heave_acc[keep] ** 2))), "dtl_rms_max_kN": max(dtl)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tracks", default="iso-rough,nf-wheelhop,nf-heave")
    parser.add_argument("--controllers", default="sky-ra,comfort-ra")
    parser.add_argument("--delays-ms", default="0.5,2,4,8,9.5")
    args = parser.parse_args()
    logging.getLogger("firmware_py").setLevel(logging.ERROR)   # the warm-up's timeouts
    config = load_config(None)
    delays = [float(d) for d in args.delays_ms.split(",")]
    print("| track | controller | figure | " + " | ".join(f"{d:g} ms" for d in delays)
          + f" | {delays[0]:g} vs {delays[-1]:g} ms |")
    print("|---|---|---|" + "---|" * (len(delays) + 1))
    for track in args.tracks.split(","):
        for controller in args.controllers.split(","):
            rows = [run(config, track, controller, d * 1e-3) for d in delays]
            for key, name in (("heave_rms", "heave RMS [m/s²]"), ("dtl_rms_max_kN", "dyn. tire load RMS, worst tire [kN]")):
                values = [r[key] for r in rows]
                print(f"| {track} | {controller} | {name} | " + " | ".join(f"{v:.4f}" for v in values)
                      + f" | {100 * (values[0] / values[-1] - 1):+.1f} % |")


if __name__ == "__main__":
    main()

"""Synthetic sensor streams and a scripted control law for the runtime/supervision tests.

Imported by the other runtime tests; its own tests check the stream is what they assume: every
frame E2E-valid and every signal plausible and moving.
"""
from __future__ import annotations

import math

import numpy as np

from firmware_py.codec import (IMU_ACCEL, IMU_RATE, STRUT_POS, SUSP_MODE_REQ, E2EReceiver,
                               FrameDecoder, FrameEncoder)
from firmware_py.config import load_config

PERIOD_S = 0.01
PHASE_S = 0.002   # sensor frames 2 ms after each cycle's grid time (the plant's default phase)
NAMES = {STRUT_POS: "STRUT_POS", IMU_ACCEL: "IMU_ACCEL", IMU_RATE: "IMU_RATE",
         SUSP_MODE_REQ: "SUSP_MODE_REQ"}


def make_config(**supervision):
    return load_config(overrides={"supervision": supervision} if supervision else None)


class SensorStream:
    """Plausible, moving, noisy sensor frames for cycle k at t = k * period + phase.

    ``override[signal] = value`` pins a signal (physical DBC units), ``drop`` holds frame names
    not sent, ``mode_req`` (None = not sent) goes out every 10th cycle.
    """

    def __init__(self, seed: int = 0, period_s: float = PERIOD_S, phase_s: float = PHASE_S):
        self.encoder = FrameEncoder()
        self.rng = np.random.default_rng(seed)
        self.period_s, self.phase_s = period_s, phase_s
        self.override: dict[str, float] = {}
        self.drop: set[str] = set()
        self.mode_req: int | None = None

    def signals(self, k: int) -> dict[str, dict[str, float]]:
        t = k * self.period_s
        n = self.rng.normal(0.0, 1.0, 10)
        heave = 10.0 * math.sin(2 * math.pi * 1.1 * t)
        roll = 4.0 * math.sin(2 * math.pi * 1.7 * t + 0.4)
        out = {
            "STRUT_POS": {"StrutDefl_FL": heave + roll + 0.3 * n[0], "StrutDefl_FR": heave - roll + 0.3 * n[1],
                          "StrutDefl_RL": heave + 0.5 * roll + 0.3 * n[2], "StrutDefl_RR": heave - 0.5 * roll + 0.3 * n[3]},
            "IMU_ACCEL": {"AccelX": 0.05 * n[4], "AccelY": 0.2 * math.sin(2 * math.pi * 1.7 * t) + 0.02 * n[5],
                          "AccelZ": 9.81 + 0.5 * math.sin(2 * math.pi * 1.1 * t) + 0.02 * n[6]},
            "IMU_RATE": {"RollRate": 0.03 * math.cos(2 * math.pi * 1.7 * t) + 0.002 * n[7],
                         "PitchRate": 0.02 * math.cos(2 * math.pi * 0.9 * t) + 0.002 * n[8],
                         "YawRate": 0.002 * n[9]},
        }
        if self.mode_req is not None and k % 10 == 0:
            out["SUSP_MODE_REQ"] = {"ModeReq": self.mode_req}
        for signals in out.values():
            for name in signals:
                if name in self.override:
                    signals[name] = self.override[name]
        return out

    def frames(self, k: int) -> list[tuple[int, bytes, float]]:
        t = k * self.period_s + self.phase_s
        out = []
        for name, signals in self.signals(k).items():
            if name in self.drop:
                continue
            frame_id, data = self.encoder.encode(name, signals)
            out.append((frame_id, data, t))
        return out


class ScriptedLaw:
    """Stands in for ControlLaw where a test needs to steer its verdicts: constant currents,
    a settable kinematics flag; records what it was given."""

    class Output:
        __slots__ = ("currents_A", "kinematics_ok")

        def __init__(self):
            self.currents_A = [2.0, 2.0, 2.0, 2.0]
            self.kinematics_ok = True

    def __init__(self, current_A: float = 2.0):
        self.output = self.Output()
        self.output.currents_A = [current_A] * 4
        self.steps: list = []
        self.observed = 0
        self.resets = 0
        self.raise_error = False

    def reset(self):
        self.resets += 1

    def observe(self, inputs, applied_currents_A=None):
        self.observed += 1

    def step(self, inputs, mode):
        if self.raise_error:
            raise FloatingPointError("scripted failure")
        self.steps.append((inputs.t_s, list(inputs.strut_valid), mode))
        return self.output


def run_cycles(trigger, stream: SensorStream, k_from: int, k_to: int, hook=None):
    """Feeds the frames of cycles k_from..k_to-1 and runs every cycle that sees them (up to
    T = k_to * period, which sees the frames of k_to - 1); returns [(t_cycle, frames)].
    ``hook(k)`` may change the stream before cycle k's frames are made."""
    results = []
    for k in range(k_from, k_to):
        if hook is not None:
            hook(k)
        for frame_id, data, t in stream.frames(k):
            results += trigger.feed(frame_id, data, t)
    results += trigger.advance_to(k_to * stream.period_s)
    return results


def decode_status(frames):
    decoder = FrameDecoder()
    return {NAMES.get(fid, hex(fid)): decoder.decode(fid, data) for fid, data in frames}


# ------------------------------------------------------------------------------------------------
def test_stream_frames_pass_e2e_and_move():
    stream = SensorStream(seed=3)
    receiver = E2EReceiver()
    decoder = FrameDecoder()
    first, last = {}, {}
    for k in range(30):
        for frame_id, data, _ in stream.frames(k):
            assert receiver.check(frame_id, data).accepted
            values = decoder.decode(frame_id, data)
            first.setdefault(frame_id, values)
            last[frame_id] = values
    for frame_id in (STRUT_POS, IMU_ACCEL, IMU_RATE):
        assert any(first[frame_id][s] != last[frame_id][s] for s in first[frame_id] if not s.startswith("E2E"))


def test_stream_values_within_supervision_limits():
    cfg = load_config().supervision
    stream = SensorStream(seed=4)
    for k in range(200):
        s = stream.signals(k)
        assert all(abs(v) < cfg.strut_defl_limit_mm for v in s["STRUT_POS"].values())
        assert all(abs(v) < cfg.accel_limit_m_per_s2 for v in s["IMU_ACCEL"].values())
        assert all(abs(v) < cfg.gyro_limit_rad_per_s for v in s["IMU_RATE"].values())

"""Fault-injection hook point between plant and controller.

A *tap* sits on the wire at each receiver: every frame a node sends passes through the tap before
the other node sees it (in the virtual lockstep harness; the separate-process buses are not
tapped). Its signature is

    tap(direction: str, msg: can.Message, t_s: float) -> list[can.Message]

- ``direction`` is ``TO_CONTROLLER`` (sensor and mode frames from the plant) or ``TO_PLANT``
  (DAMPER_CMD and SUSP_STATUS from the controller);
- ``msg`` is the frame as sent (timestamp = simulation time of sending); ``t_s`` the simulation
  time at which it reaches the tap;
- the returned frames are delivered instead: ``[]`` drops it, ``[msg]`` passes it, a modified
  copy corrupts it (flip bits, wrong length, stale counter...), several frames inject extras.
  A returned frame whose ``timestamp`` is later than ``t_s`` is held back and delivered, in
  timestamp order, when the receiver's time reaches it (a delay); the harness never delivers a
  frame earlier than the tap hands it over.

Frames are logged in ``can.log`` as the receivers got them (after the tap), so the log shows what
the controller and the plant actually saw. The tap must be deterministic for a run to be
reproducible (take a seed). ``TapCounter`` wraps a tap and counts what it did; the harness puts
those counts into ``metrics.json`` under ``tap``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import can

TO_CONTROLLER = "to_controller"
TO_PLANT = "to_plant"
DIRECTIONS = (TO_CONTROLLER, TO_PLANT)

Tap = Callable[[str, can.Message, float], list[can.Message]]


def pass_through(direction: str, msg: can.Message, t_s: float) -> list[can.Message]:
    """The identity tap: the wire as it is."""
    return [msg]


@dataclass
class TapCounter:
    """Wraps a tap and counts frames in and out per direction."""
    tap: Tap
    frames_in: dict[str, int] = field(default_factory=lambda: dict.fromkeys(DIRECTIONS, 0))
    frames_out: dict[str, int] = field(default_factory=lambda: dict.fromkeys(DIRECTIONS, 0))
    dropped: dict[str, int] = field(default_factory=lambda: dict.fromkeys(DIRECTIONS, 0))

    def __call__(self, direction: str, msg: can.Message, t_s: float) -> list[can.Message]:
        out = list(self.tap(direction, msg, t_s))
        self.frames_in[direction] += 1
        self.frames_out[direction] += len(out)
        if not out:
            self.dropped[direction] += 1
        return out

    def summary(self) -> dict:
        return {"frames_in": dict(self.frames_in), "frames_out": dict(self.frames_out),
                "dropped": dict(self.dropped)}


def chain(*taps: Tap) -> Tap:
    """Apply taps in order; each sees what the previous one let through."""
    def chained(direction: str, msg: can.Message, t_s: float) -> list[can.Message]:
        frames = [msg]
        for tap in taps:
            frames = [out for m in frames for out in tap(direction, m, t_s)]
        return frames
    return chained

"""The controller's state machine (CAN_MATRIX.md "State"): which state the causes call for.

The caller (``firmware_py.runtime.ControllerCore``) works out the causes every cycle from the
supervised inputs and the control law's verdicts; this module only decides, records and logs the
transitions. No I/O and no clock: times are the cycles' nominal times.

- INIT: fail-safe currents until every input is available and valid (``ready``: STRUT_POS,
  IMU_ACCEL, IMU_RATE received and within their deadlines, all ten sensor signals plausible).
  Never re-entered. Kinematics outside the map is not an input fault and leaves INIT for
  DEGRADED.
- ACTIVE: the selected mode runs. A requested mode SAFE is *not* a fault: the state stays ACTIVE
  with ActiveMode SAFE and the dampers get the fail-safe current.
- DEGRADED: running on reduced information: a *degraded cause* and no SAFE cause.
- SAFE: all four dampers at the fail-safe current, in the same cycle a *SAFE cause* is seen. Left
  when no SAFE cause remains (each input's own debounce, see supervision.py) and no sooner than
  ``safe_dwell_s`` after SAFE was entered (an input's debounce runs from its frame's stamp, which
  may lie before the cycle that acted on it); left for DEGRADED while a degraded cause remains.

The transition history is bounded (``history``, the newest kept): a service that runs for months
must not grow with every gateway hiccup. ``transition_count`` counts them all.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from firmware_py.supervision import DEADLINE_TOLERANCE_S
from firmware_py.types import ControllerState

log = logging.getLogger("firmware_py.runtime")

_INIT, _ACTIVE, _DEGRADED, _SAFE = (ControllerState.INIT, ControllerState.ACTIVE,
                                    ControllerState.DEGRADED, ControllerState.SAFE)

TRANSITION_HISTORY = 1000


@dataclass(frozen=True, slots=True)
class Transition:
    t_s: float
    from_state: ControllerState
    to_state: ControllerState
    cause: str


class StateMachine:
    """INIT, ACTIVE, DEGRADED, SAFE and the transitions between them."""

    def __init__(self, safe_dwell_s: float, history: int = TRANSITION_HISTORY):
        self.state = ControllerState.INIT
        self.transitions: list[Transition] = []      # the newest ``history`` ones
        self.transition_count = 0
        self.history = history
        self.safe_dwell_s = safe_dwell_s
        self.safe_entered_t = -math.inf

    def decide(self, t_s: float, safe_causes: list[str], degraded_causes: list[str],
               ready: bool) -> None:
        """One decision on this cycle's causes; ``ready``: everything INIT waits for is there."""
        state = self.state
        if state is _INIT:
            if not safe_causes and ready:
                target = ControllerState.DEGRADED if degraded_causes else ControllerState.ACTIVE
                cause = "all essential inputs valid"
                if degraded_causes:
                    cause += "; " + "; ".join(degraded_causes)
                self.enter(t_s, target, cause)
            return
        if safe_causes:
            if state is not _SAFE:
                self.enter(t_s, ControllerState.SAFE, "; ".join(safe_causes))
            return
        if state is _SAFE and t_s - self.safe_entered_t < self.safe_dwell_s - DEADLINE_TOLERANCE_S:
            return
        if degraded_causes:
            if state is not _DEGRADED:
                self.enter(t_s, ControllerState.DEGRADED, "; ".join(degraded_causes))
            return
        if state is not _ACTIVE:
            cause = ("inputs valid for the recovery debounce" if state is _SAFE
                     else "degraded cause cleared")
            self.enter(t_s, ControllerState.ACTIVE, cause)

    def enter(self, t_s: float, to_state: ControllerState, cause: str) -> None:
        if to_state is _SAFE:
            self.safe_entered_t = t_s
        record = Transition(t_s, self.state, to_state, cause)
        history = self.transitions
        history.append(record)
        if len(history) > self.history:
            del history[0]
        self.transition_count += 1
        log.info("transition %s -> %s at t=%.3f s: %s", record.from_state.name, to_state.name,
                 t_s, cause,
                 extra={"fields": {"event": "transition", "t_s": t_s, "from": record.from_state.name,
                                   "to": to_state.name, "cause": cause}})
        self.state = to_state

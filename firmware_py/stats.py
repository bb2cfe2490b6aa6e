"""The controller's counters and its cycle-timing statistics.

``RuntimeStats`` is what the runtime counts (frames, faults, states; read by the runner's report,
the monitor and the replay). ``CycleTiming`` keeps the start lateness over a sliding window (its
maximum is SUSP_STATUS.CycleLatenessMax) and the overruns within it.
"""
from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field

OVERRUN_COUNT_MAX = 65535


@dataclass
class RuntimeStats:
    cycles: int = 0
    # Counted on the hot path, so plain dicts (a Counter increment costs three times as much);
    # ControllerCore fills in every ID (and every state) with 0.
    frames_in: dict = field(default_factory=dict)              # every data frame by ID
    frames_accepted: dict = field(default_factory=dict)        # passed length/CRC/counter
    frames_out: dict = field(default_factory=dict)             # encoded by cycle()/safe_frames()
    ignored_ids: Counter = field(default_factory=Counter)      # IDs SUSP does not receive
    error_frames: int = 0
    remote_frames: int = 0
    extended_frames: int = 0
    e2e: dict = field(default_factory=dict)                    # ID -> codec.E2ECounters
    plausibility: Counter = field(default_factory=Counter)     # kind -> samples
    plausibility_by_signal: dict = field(default_factory=dict)  # (signal, kind) -> samples
    timeouts: Counter = field(default_factory=Counter)         # ID -> loss events
    mode_req_invalid: int = 0                                  # frames with ModeReq 4..15
    mode_req_lost: int = 0                                     # SUSP_MODE_REQ loss events
    mode_unavailable_cycles: int = 0
    overruns: int = 0                                          # missed deadlines
    bus_errors: Counter = field(default_factory=Counter)       # reason -> events
    state_cycles: dict = field(default_factory=dict)           # ControllerState -> cycles
    law_errors: int = 0
    law_nonfinite: int = 0
    # The frame log (written off the cycle thread by the runner): counted, never a fault of the
    # controller's state.
    log_write_failures: int = 0
    log_frames_dropped: int = 0


class CycleTiming:
    """Start lateness and overruns of the control cycles over ``window_s``."""

    __slots__ = ("window_s", "overrun_count", "overruns", "_lateness", "_overrun_times")

    def __init__(self, window_s: float):
        self.window_s = window_s
        self.overrun_count = 0       # missed deadlines, saturating at the DBC maximum
        self.overruns = 0            # missed deadlines, not saturating
        self._lateness: deque = deque()       # (t, lateness) with decreasing lateness: window max
        self._overrun_times: deque = deque()  # cycles within the window that overran

    def record(self, t_s: float, lateness_s: float, overrun: bool,
               missed_cycles: int | None) -> int:
        """One cycle's start; returns the deadlines it missed (0 unless ``overrun``)."""
        window = self._lateness
        while window and window[-1][1] <= lateness_s:
            window.pop()
        window.append((t_s, lateness_s))
        horizon = t_s - self.window_s
        while window[0][0] <= horizon:
            window.popleft()
        times = self._overrun_times
        missed = 0
        if overrun:
            missed = 1 if missed_cycles is None else max(1, int(missed_cycles))
            self.overruns += missed
            self.overrun_count = min(OVERRUN_COUNT_MAX, self.overrun_count + missed)
            times.append(t_s)
        while times and times[0] <= horizon:
            times.popleft()
        return missed

    @property
    def lateness_max_s(self) -> float:
        return self._lateness[0][1] if self._lateness else 0.0

    @property
    def overruns_in_window(self) -> int:
        """Cycles within the window that overran."""
        return len(self._overrun_times)

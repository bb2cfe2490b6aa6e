"""``python -m hil bench [--quick] [--json]``: timing of the controller, side by side with the
baseline a user would otherwise have, measured in one run on one machine.

Everything is reported as percentiles and ratios (shared machines are noisy; a single timing
means little). Sections of the JSON object:

- ``loop``: the runtime's ``ClockTrigger`` over N cycles (default 3000, ``--quick`` 300) running
  the real ``ControllerCore`` on recorded sensor traffic over python-can ``virtual`` buses: a
  feeder thread replays the recorded frames on one bus at their recorded phase within each
  period, the controller receives on its own bus while it idles to the next deadline (exactly as
  ``firmware_py run`` does), runs the cycle and sends DAMPER_CMD and SUSP_STATUS. Start lateness
  (cycle start minus its deadline: p50, p99, max), overruns (deadlines skipped), and drift: the
  achieved period (least-squares slope of the cycle start times over the cycle index, so the
  end points' jitter does not count) against the nominal one, in ppm (negative: slower).
  ``loop`` has one section per loop, all on the same sensor source (``SOURCE_DRIFT_PPM`` clock
  drift, each frame jittered uniformly within +-``SOURCE_JITTER_S``): ``clock`` (the
  ``ClockTrigger`` above), ``sensor`` (``SensorTrigger`` as ``run --trigger sensor`` runs it:
  the receive wait bounded by its deadline; lateness is the start after the decision, i.e. after
  the completing frame's reception or the fallback deadline; ``fallback_lateness_ms`` the
  fallback cycles' alone; ``past_fallback_deadline_ms`` every cycle's start minus its slot's
  fallback deadline, negative when the set came first (the target: p99 at most 0.5 ms);
  ``fallbacks`` their count, lock and tracking figures beside),
  ``baseline_ratekeeper`` (the fair baseline a user would write, openpilot's Ratekeeper style:
  the work, then sleep to the next deadline, ``next += period``, no skip) and
  ``baseline_naive`` (``time.sleep(period)`` after each cycle, its lateness measured against the
  same nominal grid t0 + k * period). Each has ``start_jitter_us``: |cycle start - the
  least-squares line of the starts over the index| (against the loop's own achieved rate, so a
  loop locked to the drifting sensors is not charged their drift), p50/p99/max; ``fallbacks`` is
  null for the loops that have none.
- ``sensor_outage``: the sensor loop again over ``OUTAGE_RUN_CYCLES`` periods of the same source,
  silent for ``OUTAGE_CYCLES`` periods (100 ms) after ``OUTAGE_AT_CYCLE``; ``lock`` says whether
  the trigger was locked before, when it lost the lock after the outage began and when it
  regained it after the first frame that followed (``regained_after_outage_ended_s``, the
  target: within 1 s; null: not regained in the run). Wall clock here; the trigger's decisions
  around an outage are tested with simulated clocks (tests/test_sensor_trigger.py).
- ``cycle_compute_us``: one full cycle (every ``on_frame`` of the period's frames, then
  ``cycle()``) timed offline on the same recorded frames, with the configured GC mode. The
  per-stage breakdown (``STAGES``) comes from a second, instrumented core: the functions the
  core calls on its hot path (E2E check, the DBC-generated ``MessageCodec.decode_raw`` and
  ``encode_values``, ``FrameEncoder.encode_values`` with its alive counter and E2E protect, map
  lookup, estimation, roll-axis frame, allocation) are wrapped on that core's own objects only
  (its own DBC, hence its own generated codecs, so the shared ones are not touched) and timed per
  call; stages are exclusive (a parent minus the timed calls inside it) and add up to the
  instrumented cycle. ``stages_not_timed`` lists any stage that read 0 (a hook the core no longer
  calls). The production objects carry no hooks, so the instrumentation costs nothing when off;
  the instrumented total is reported so the wrappers' own cost is visible.
- ``latency_us``: per loop (``clock``, ``sensor``, ``baseline_ratekeeper``, ``baseline_naive``),
  from the last sensor frame before a cycle going onto the bus (the feeder's clock reading at
  its send, so a loop that reads its queue only at its deadline is charged the wait) to the
  return of ``bus.send`` of that cycle's DAMPER_CMD, p50/p99/max; with a clock loop this is dominated by where the sensors'
  phase puts their frames in the period (``plant.sensor_phase_s``, drifting at 100 ppm), so the
  split (waiting for the deadline, cycle start to send) is given too.
- ``plant_realtime_factor``: simulated seconds per wall second of ``VehiclePlant.advance`` on
  ``iso-rough`` (semi-active damper, one command per control period, no CAN).
- ``replay``: ``firmware_py.replay.replay`` (the function behind ``firmware_py replay``) on a
  generated candump log of plant-in-the-loop sensor traffic (10 minutes, ``--quick`` 1 minute),
  against python-can ``LogReader`` + cantools ``decode_message`` of the same file with no
  controller; every replay run is bracketed by a baseline run before and after it (the speed
  of a shared machine drifts within seconds), its ratio is to the two together, and the
  reported ratio is the median over the runs.
- ``machine``, ``realtime`` (scheduling policy, priority, affinity, GC mode in effect) and
  ``targets`` (pass/fail of each target).

Traffic: the plant (``plant_sim.vehicle.VehiclePlant``) in closed loop with a ``ControllerCore``
on a ``FrameTrigger`` (no bus), on an ISO 8608 road of the iso-rough class made as long as the
recording; the sensor frames are recorded and written as a candump log.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import gc
import json
import logging
import math
import os
import platform
import statistics
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from pathlib import Path

import can
import numpy as np

DEFAULT_CYCLES = 3000
QUICK_CYCLES = 300
DEFAULT_REPLAY_MINUTES = 10.0
QUICK_REPLAY_MINUTES = 1.0
DEFAULT_REPEATS = 3
PLANT_TRACK = "iso-rough"
PLANT_SECONDS = 30.0
QUICK_PLANT_SECONDS = 5.0
# The naive loop drifts behind the grid; its feeder keeps sending this much longer so the loop
# never runs out of input.
NAIVE_FEED_MARGIN = 0.10
# The feeder and the triggers start on a common t0 this far in the future, so the feeder thread
# is running before the first frame is due.
START_LEAD_S = 0.05
LOG_CHANNEL = "vcan0"

# The sensor source of every loop: the sensor ECU's clock this far off ours, each frame jittered
# uniformly within +- this (issue figures for a production sensor cluster).
SOURCE_DRIFT_PPM = 100.0
SOURCE_JITTER_S = 0.5e-3
# The outage run of the sensor trigger: locked well before it (8 sets lock), 100 ms of silence,
# then 2 s to regain the lock (the target is 1 s).
OUTAGE_AT_CYCLE = 100
OUTAGE_CYCLES = 10
OUTAGE_RUN_CYCLES = 320

TARGETS = {
    "lateness_p99_ms": 0.5,
    "sensor_latency_p50_us": 300.0,
    "sensor_latency_p99_us": 1000.0,
    "sensor_fallback_lateness_p99_ms": 0.5,
    "sensor_past_fallback_deadline_p99_ms": 0.5,
    "sensor_relock_after_outage_s": 1.0,
    "abs_drift_ppm": 50.0,
    "cycle_compute_p99_us": 500.0,
    "plant_realtime_factor": 50.0,
    "replay_ratio_to_baseline": 0.25,
    "replay_x_realtime": 60.0,
}

_channel_numbers = iter(range(1 << 30))


def _say(progress, text: str) -> None:
    if progress:
        print(f"bench: {text}", file=sys.stderr, flush=True)


def _percentiles(values, scale: float = 1.0) -> dict:
    arr = np.asarray(values, float) * scale
    if arr.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {"p50": float(np.percentile(arr, 50)), "p99": float(np.percentile(arr, 99)),
            "max": float(arr.max())}


# ------------------------------------------------------------------------------------------
# Recorded sensor traffic
# ------------------------------------------------------------------------------------------
@dataclasses.dataclass
class SensorTraffic:
    """Sensor frames (t_s, frame_id, data) in time order; cycle k's frames lie in [kP, (k+1)P)."""
    period_s: float
    cycles: int
    frames: list
    source: str

    def by_cycle(self) -> list[list[tuple[float, int, bytes]]]:
        """Per cycle: (offset within the period, frame_id, data)."""
        out = [[] for _ in range(self.cycles)]
        period = self.period_s
        for t, frame_id, data in self.frames:
            k = min(self.cycles - 1, int(math.floor(t / period + 1e-9)))
            out[k].append((t - k * period, frame_id, data))
        return out

    @property
    def duration_s(self) -> float:
        return self.cycles * self.period_s


def long_track(name: str, length_m: float, seed: int):
    """The named track's class and character, made ``length_m`` long (the shipped iso tracks are
    100-200 m: a 10-minute recording would end on a flat road after 40 s)."""
    from plant_sim import tracks  # noqa: PLC0415

    spec = dataclasses.replace(tracks.TRACKS[name], length_m=float(length_m))
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), tracks._stable_hash(name)]))  # noqa: SLF001
    left, right, dx = spec.builder(spec, rng)
    return tracks.Track(f"{name} ({length_m:.0f} m)", 0.0, dx, left, right, spec.length_m,
                        spec.default_speed_kmh, spec.description)


def record_sensor_traffic(config, duration_s: float, seed: int = 1, mode=None,
                          progress: bool = False) -> SensorTraffic:
    """The plant in closed loop with a ControllerCore (lockstep, no bus); the plant's sensor
    frames are recorded."""
    from firmware_py.runtime import ControllerCore  # noqa: PLC0415
    from firmware_py.scheduler import FrameTrigger  # noqa: PLC0415
    from firmware_py.types import ControlMode  # noqa: PLC0415
    from plant_sim.tracks import TRACKS  # noqa: PLC0415
    from plant_sim.vehicle import VehiclePlant  # noqa: PLC0415

    period = float(config.runtime.period_s)
    mode = mode if mode is not None else ControlMode.from_cli(config.controller.default_mode)
    speed = TRACKS[PLANT_TRACK].default_speed_kmh
    length = duration_s * speed / 3.6 + 20.0
    track = long_track(PLANT_TRACK, length, seed)
    plant = VehiclePlant("nominal", track, speed, seed, damper="semi-active", record_hz=0.0,
                         mode_request=int(mode), start_at_rest=False)
    core = ControllerCore(config, mode)
    trigger = FrameTrigger(core, period)
    cycles = int(round(duration_s / period))
    frames = []
    t_wall = time.perf_counter()
    for k in range(cycles):
        for msg in plant.sensor_frames(k * period):
            data = bytes(msg.data)
            frames.append((msg.timestamp, msg.arbitration_id, data))
            trigger.feed(msg.arbitration_id, data, msg.timestamp)
        for t_cycle, out in trigger.advance_to((k + 1) * period):
            for frame_id, data in out:
                plant.on_frame(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False,
                                           timestamp=t_cycle))
        if progress and k and k % 6000 == 0:
            _say(progress, f"recorded {k * period:.0f} of {duration_s:.0f} s of traffic")
    active = core.stats.state_cycles
    source = (f"VehiclePlant closed loop with ControllerCore ({mode.cli_name}), {track.name} at "
              f"{speed:g} km/h, seed {seed}; controller states {dict((s.name, n) for s, n in active.items() if n)}; "
              f"recorded in {time.perf_counter() - t_wall:.1f} s")
    return SensorTraffic(period, cycles, frames, source)


def write_candump(traffic: SensorTraffic, path: Path) -> None:
    writer = can.Logger(str(path))
    try:
        for t, frame_id, data in traffic.frames:
            writer.on_message_received(can.Message(timestamp=t, arbitration_id=frame_id, data=data,
                                                   is_extended_id=False, channel=LOG_CHANNEL))
    finally:
        writer.stop()


# ------------------------------------------------------------------------------------------
# Real-time settings and machine
# ------------------------------------------------------------------------------------------
def machine_info() -> dict:
    cpu_model = platform.processor() or None
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text("utf-8", "replace").splitlines():
            if line.lower().startswith("model name"):
                cpu_model = line.split(":", 1)[1].strip()
                break
    info = {"cpu_model": cpu_model, "cores_logical": os.cpu_count(),
            "python": f"{platform.python_implementation()} {platform.python_version()}",
            "platform": platform.platform()}
    with contextlib.suppress(OSError, AttributeError):
        info["load_average_1_5_15"] = [round(x, 2) for x in os.getloadavg()]
    import cantools  # noqa: PLC0415
    info["python_can"] = can.__version__
    info["cantools"] = cantools.__version__
    return info


def realtime_settings(config, warnings: list[str]) -> dict:
    """What is in effect for this process (after ``apply_realtime``)."""
    policy = priority = affinity = None
    with contextlib.suppress(OSError, AttributeError):
        names = {getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH",
                                             "SCHED_IDLE") if hasattr(os, n)}
        policy = names.get(os.sched_getscheduler(0), str(os.sched_getscheduler(0)))
        priority = os.sched_getparam(0).sched_priority
    with contextlib.suppress(OSError, AttributeError):
        affinity = sorted(os.sched_getaffinity(0))
    return {
        "requested_priority": int(config.runtime.realtime_priority),
        "requested_cpu_affinity": list(config.runtime.cpu_affinity),
        "policy": policy, "priority": priority, "cpu_affinity": affinity,
        "gc_mode": ("frozen + automatic collection off, generation 0 collected in idle time"
                    if config.runtime.gc_freeze else "automatic (CPython default thresholds)"),
        "warnings": list(warnings),
    }


@contextlib.contextmanager
def realtime_scope(config, apply: bool = True):
    """The configured priority and CPU affinity (``apply_realtime``) for the timing sections;
    the process's previous scheduling afterwards, so the throughput sections (plant, replay)
    do not hold a real-time priority for tens of seconds. Yields the settings in effect."""
    from firmware_py.scheduler import apply_realtime  # noqa: PLC0415

    saved = None
    with contextlib.suppress(OSError, AttributeError):
        saved = (os.sched_getscheduler(0), os.sched_getparam(0), os.sched_getaffinity(0))
    warnings = (apply_realtime(config.runtime.realtime_priority, config.runtime.cpu_affinity)
                if apply else ["real-time settings not applied (apply_settings=False)"])
    try:
        yield realtime_settings(config, warnings)
    finally:
        if saved is not None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, saved[0], saved[1])
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, saved[2])


class _LogCounter(logging.Handler):
    """Counts the runtime's log records (overruns, timeouts, transitions) instead of printing
    them in the middle of a timed loop."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.counts: Counter = Counter()

    def emit(self, record: logging.LogRecord) -> None:
        event = (getattr(record, "fields", None) or {}).get("event") or record.msg
        self.counts[f"{record.levelname} {event}"] += 1


@contextlib.contextmanager
def _captured_logs():
    logger = logging.getLogger("firmware_py")
    handler = _LogCounter()
    saved = logger.handlers[:], logger.propagate
    logger.handlers[:] = [handler]
    logger.propagate = False
    try:
        yield handler.counts
    finally:
        logger.handlers[:], logger.propagate = saved


# ------------------------------------------------------------------------------------------
# Loop: ClockTrigger versus a naive sleep loop, over the virtual bus
# ------------------------------------------------------------------------------------------
class _Feeder(threading.Thread):
    """Replays recorded frames on its own bus at t0 + k * P (1 + drift) + offset + jitter
    (absolute times): the sensor ECU's clock ``drift_ppm`` off ours (positive: slower), each
    frame's jitter uniform in +-``jitter_s`` (seeded; frames of a set go out in due order)."""

    def __init__(self, bus, per_cycle, period_s: float, t0: float, cycles: int, clock, *,
                 drift_ppm: float = 0.0, jitter_s: float = 0.0, seed: int = 1,
                 outage: tuple[int, int] | None = None):
        super().__init__(name="bench-feeder", daemon=True)
        self.bus, self.per_cycle, self.t0 = bus, per_cycle, t0
        # (first, end) sensor periods in which nothing is sent; outage_began_at / outage_ended_at:
        # our clock at the first frame not sent and at the first frame sent after it
        self.outage = outage
        self.outage_began_at: float | None = None
        self.outage_ended_at: float | None = None
        self.period_s = period_s * (1.0 + drift_ppm * 1e-6)
        self.cycles = min(cycles, len(per_cycle))
        rng = np.random.default_rng(seed)
        self.schedule = [sorted((offset + rng.uniform(-jitter_s, jitter_s), frame_id, data)
                                for offset, frame_id, data in frames)
                         for frames in per_cycle[:self.cycles]]
        self.clock = clock
        self.stop_event = threading.Event()
        # (frame_id, data) -> our clock when it went onto the bus: latency is measured from
        # there, not from when a loop got round to reading it (a loop draining its queue only
        # at its deadline would otherwise hide its wait)
        self.sent_at: dict[tuple[int, bytes], float] = {}
        self.sent = 0
        self.late_max_s = 0.0
        self.error: BaseException | None = None

    def on_bus_at(self, msg, default: float) -> float:
        """When ``msg`` was sent onto the bus (our clock), else ``default``."""
        return self.sent_at.get((msg.arbitration_id, bytes(msg.data)), default)

    def run(self) -> None:
        clock, bus, period = self.clock, self.bus, self.period_s
        try:
            for k in range(self.cycles):
                for offset, frame_id, data in self.schedule[k]:
                    due = self.t0 + k * period + offset
                    now = clock()
                    while now < due:
                        time.sleep(due - now)
                        now = clock()
                    if self.stop_event.is_set():
                        return
                    if self.outage is not None and self.outage[0] <= k < self.outage[1]:
                        if self.outage_began_at is None:
                            self.outage_began_at = now
                        continue
                    if self.outage_began_at is not None and self.outage_ended_at is None:
                        self.outage_ended_at = now
                    self.late_max_s = max(self.late_max_s, now - due)
                    self.sent_at[(frame_id, data)] = now
                    bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
                    self.sent += 1
                # The controller's frames reach this bus too: keep its queue short.
                while bus.recv(timeout=0.0) is not None:
                    pass
        except BaseException as exc:  # noqa: BLE001 - reported by the loop that owns the thread
            self.error = exc


class _CycleProbe:
    """Stands in for the core in ClockTrigger: records when each cycle starts and ends."""

    def __init__(self, core, cycles: int, clock):
        self.core, self.clock = core, clock
        self.start = [0.0] * cycles
        self.end = [0.0] * cycles
        self.lateness = [0.0] * cycles
        self.i = 0

    def cycle(self, t_s, lateness_s=0.0, overrun=False, missed_cycles=None):
        i = self.i
        self.start[i] = self.clock()
        self.lateness[i] = lateness_s
        frames = self.core.cycle(t_s, lateness_s=lateness_s, overrun=overrun, missed_cycles=missed_cycles)
        self.end[i] = self.clock()
        self.i = i + 1
        return frames


def _drift_ppm(starts: list[float], period_s: float) -> float:
    """Achieved versus nominal rate: least-squares period of the start times over the index."""
    t = np.asarray(starts, float)
    if t.size < 3:
        return 0.0
    index = np.arange(t.size, dtype=float)
    slope = np.polyfit(index, t - t[0], 1)[0]
    return float((period_s / slope - 1.0) * 1e6)


def _start_jitter_us(starts: list[float]) -> dict:
    """|cycle start - its place on the least-squares line of the starts over the index|: the
    jitter against the loop's own achieved rate (a sensor-locked loop runs at the sensors')."""
    t = np.asarray(starts, float)
    if t.size < 3:
        return _percentiles([], 1e6)
    index = np.arange(t.size, dtype=float)
    slope, intercept = np.polyfit(index, t - t[0], 1)
    return _percentiles(np.abs(t - t[0] - (intercept + slope * index)), 1e6)


def _loop_figures(lateness_s, starts, period_s: float, overruns: int, rx_last, tx_done,
                  cycle_start, fallbacks: int | None = None) -> dict:
    late = _percentiles(lateness_s, 1e3)
    latency = [tx - rx for rx, tx in zip(rx_last, tx_done) if rx is not None]
    wait = [cs - rx for rx, cs in zip(rx_last, cycle_start) if rx is not None]
    to_send = [tx - cs for rx, cs, tx in zip(rx_last, cycle_start, tx_done) if rx is not None]
    return {
        "cycles": len(starts),
        "lateness_p50_ms": late["p50"], "lateness_p99_ms": late["p99"], "lateness_max_ms": late["max"],
        "overruns": int(overruns),
        "drift_ppm": _drift_ppm(starts, period_s),
        "start_jitter_us": _start_jitter_us(starts),
        "fallbacks": fallbacks,
        "latency_us": {**{k: v for k, v in _percentiles(latency, 1e6).items()},
                       "wait_for_deadline_us_p50": _percentiles(wait, 1e6)["p50"],
                       "cycle_start_to_send_us_p50": _percentiles(to_send, 1e6)["p50"],
                       "cycle_start_to_send_us_p99": _percentiles(to_send, 1e6)["p99"]},
    }


def _open_pair():
    channel = f"bench-{os.getpid()}-{next(_channel_numbers)}"
    return (can.Bus(interface="virtual", channel=channel),
            can.Bus(interface="virtual", channel=channel))


def _stop_source(feeder, ctrl_bus, feed_bus) -> None:
    """Ends a loop's sensor source and closes its pair of buses (every loop's ``finally``)."""
    feeder.stop_event.set()
    feeder.join(timeout=2.0)
    ctrl_bus.shutdown()
    feed_bus.shutdown()


def _raise_source_error(feeder) -> None:
    """A loop's figures mean nothing if its sensor source failed."""
    if feeder.error is not None:
        raise RuntimeError(f"feeder failed: {feeder.error!r}")


def _send_frames(bus, frames, clock):
    """Sends the cycle's frames; returns the clock after DAMPER_CMD (the first) was handed over."""
    t_cmd = None
    for frame_id, data in frames:
        bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
        if t_cmd is None:
            t_cmd = clock()
    return t_cmd


def _receive_into(core, msg, clock) -> float:
    """Hands one frame to the core as the runner does; returns its reception time."""
    stamp = clock()
    core.on_frame(msg.arbitration_id, bytes(msg.data), stamp, is_extended=msg.is_extended_id,
                  is_error_frame=msg.is_error_frame, is_remote=msg.is_remote_frame)
    return stamp


def bench_clock_loop(config, traffic: SensorTraffic, cycles: int, mode=None) -> dict:
    """The runtime's ClockTrigger running ControllerCore over the virtual bus."""
    from firmware_py.runtime import ControllerCore  # noqa: PLC0415
    from firmware_py.scheduler import ClockTrigger  # noqa: PLC0415

    clock = time.monotonic
    period = float(config.runtime.period_s)
    core = ControllerCore(config, mode)
    probe = _CycleProbe(core, cycles, clock)
    trigger = ClockTrigger(probe, period, clock=clock, gc_control=bool(config.runtime.gc_freeze))
    ctrl_bus, feed_bus = _open_pair()
    rx_last: list = [None] * cycles
    tx_done = [0.0] * cycles
    state = {"last_rx": None}
    sensor_ids = _sensor_ids()

    def idle(deadline: float) -> None:
        while True:
            remaining = deadline - clock()
            if remaining <= 0:
                return
            msg = ctrl_bus.recv(timeout=remaining)
            if msg is None:
                return
            stamp = _receive_into(core, msg, clock)
            if msg.arbitration_id in sensor_ids:
                state["last_rx"] = feeder.on_bus_at(msg, stamp)

    t0 = clock() + START_LEAD_S
    feeder = _Feeder(feed_bus, traffic.by_cycle(), period, t0, cycles, clock, **_SOURCE)
    try:
        trigger.start(t0)
        feeder.start()
        for i in range(cycles):
            _, frames = trigger.step(idle)
            rx_last[i], state["last_rx"] = state["last_rx"], None
            tx_done[i] = _send_frames(ctrl_bus, frames, clock)
    finally:
        trigger.stop()
        _stop_source(feeder, ctrl_bus, feed_bus)
    _raise_source_error(feeder)
    out = _loop_figures(probe.lateness, probe.start, period, trigger.overruns, rx_last, tx_done,
                        probe.start)
    compute = [e - s for s, e in zip(probe.start, probe.end)]
    out["cycle_call_us"] = _percentiles(compute, 1e6)
    out["idle_gc_collections"] = trigger.idle_collections
    out["feeder_late_max_ms"] = feeder.late_max_s * 1e3
    out["controller_states"] = {s.name: n for s, n in core.stats.state_cycles.items() if n}
    return out


def bench_naive_loop(config, traffic: SensorTraffic, cycles: int, mode=None) -> dict:
    """The baseline: the same receive/cycle/send, then ``time.sleep(period)``."""
    from firmware_py.runtime import ControllerCore  # noqa: PLC0415

    clock = time.monotonic
    period = float(config.runtime.period_s)
    core = ControllerCore(config, mode)
    ctrl_bus, feed_bus = _open_pair()
    starts = [0.0] * cycles
    lateness = [0.0] * cycles
    rx_last: list = [None] * cycles
    tx_done = [0.0] * cycles
    call_start = [0.0] * cycles
    sensor_ids = _sensor_ids()
    feed_cycles = int(cycles * (1.0 + NAIVE_FEED_MARGIN)) + 10
    t0 = clock() + START_LEAD_S
    feeder = _Feeder(feed_bus, traffic.by_cycle(), period, t0, feed_cycles, clock, **_SOURCE)
    try:
        feeder.start()
        time.sleep(max(0.0, t0 - clock()))
        for i in range(cycles):
            time.sleep(period)
            now = clock()
            starts[i] = now
            lateness[i] = now - (t0 + (i + 1) * period)
            last = None
            while True:
                msg = ctrl_bus.recv(timeout=0.0)
                if msg is None:
                    break
                stamp = _receive_into(core, msg, clock)
                if msg.arbitration_id in sensor_ids:
                    last = feeder.on_bus_at(msg, stamp)
            call_start[i] = t_call = clock()
            frames = core.cycle(t_call)
            rx_last[i] = last
            tx_done[i] = _send_frames(ctrl_bus, frames, clock)
    finally:
        _stop_source(feeder, ctrl_bus, feed_bus)
    _raise_source_error(feeder)
    # Deadlines without a cycle: grid slots passed minus cycles run (lateness is unbounded here).
    slots = int(math.floor((starts[-1] - t0) / period)) if cycles else 0
    overruns = max(0, slots - cycles)
    return _loop_figures(lateness, starts, period, overruns, rx_last, tx_done, call_start)


def bench_ratekeeper_loop(config, traffic: SensorTraffic, cycles: int, mode=None) -> dict:
    """The fair baseline a user would write, openpilot's ``Ratekeeper`` style: the work, then
    sleep to the next deadline (accumulated ``next += period``), never skipping one."""
    from firmware_py.runtime import ControllerCore  # noqa: PLC0415

    clock = time.monotonic
    period = float(config.runtime.period_s)
    core = ControllerCore(config, mode)
    ctrl_bus, feed_bus = _open_pair()
    starts = [0.0] * cycles
    lateness = [0.0] * cycles
    rx_last: list = [None] * cycles
    tx_done = [0.0] * cycles
    sensor_ids = _sensor_ids()
    t0 = clock() + START_LEAD_S
    feeder = _Feeder(feed_bus, traffic.by_cycle(), period, t0, cycles + 10, clock, **_SOURCE)
    next_frame_time = t0
    overruns = 0
    try:
        feeder.start()
        for i in range(cycles):
            next_frame_time += period
            remaining = next_frame_time - clock()
            if remaining > 0:
                time.sleep(remaining)
            starts[i] = now = clock()
            lateness[i] = now - next_frame_time
            overruns += lateness[i] >= period
            last = None
            while (msg := ctrl_bus.recv(timeout=0.0)) is not None:
                stamp = _receive_into(core, msg, clock)
                if msg.arbitration_id in sensor_ids:
                    last = feeder.on_bus_at(msg, stamp)
            frames = core.cycle(next_frame_time, lateness_s=lateness[i])
            rx_last[i] = last
            tx_done[i] = _send_frames(ctrl_bus, frames, clock)
    finally:
        _stop_source(feeder, ctrl_bus, feed_bus)
    _raise_source_error(feeder)
    return _loop_figures(lateness, starts, period, overruns, rx_last, tx_done, starts)


def bench_sensor_loop(config, traffic: SensorTraffic, cycles: int, mode=None,
                      outage: tuple[int, int] | None = None) -> dict:
    """The runtime's SensorTrigger as ``firmware_py run --trigger sensor`` runs it: the receive
    wait bounded by the trigger's deadline, a cycle on the complete set or at the fallback.
    ``outage``: (first, end) sensor periods in which the source sends nothing (``lock``
    reports when the lock was lost and regained around it)."""
    from firmware_py.runtime import ControllerCore  # noqa: PLC0415
    from firmware_py.sensor_trigger import SensorTrigger  # noqa: PLC0415

    clock = time.monotonic
    period = float(config.runtime.period_s)
    core = ControllerCore(config, mode)
    trigger = SensorTrigger(period, config.runtime.sensor_tolerance_ms * 1e-3)
    ctrl_bus, feed_bus = _open_pair()
    starts: list[float] = []
    lateness: list[float] = []
    fallback_lateness: list[float] = []
    past_deadline: list[float] = []
    rx_last: list = []
    tx_done: list[float] = []
    lock_changes: list[tuple[float, bool]] = []
    overruns = 0
    state = {"last_rx": None, "t_cycle": -math.inf}

    def run_cycle(start, deadline: float) -> None:
        nonlocal overruns
        now = clock()
        late = max(0.0, now - start.t_s)
        overrun = late >= period or start.skipped > 0
        overruns += max(start.skipped, 1) if overrun else 0
        starts.append(now)
        lateness.append(late)
        # against the slot's fallback deadline (a set completed just before it may start after it)
        past_deadline.append(now - deadline)
        if start.fallback:
            fallback_lateness.append(late)
        # never backwards, whatever the schedule tracker re-seeded (as the runner does)
        state["t_cycle"] = max(start.t_s, state["t_cycle"])
        frames = core.cycle(state["t_cycle"], lateness_s=late, overrun=overrun)
        rx_last.append(state["last_rx"])
        state["last_rx"] = None
        tx_done.append(_send_frames(ctrl_bus, frames, clock))

    t0 = clock() + START_LEAD_S
    feeder = _Feeder(feed_bus, traffic.by_cycle(), period, t0, cycles + 10, clock, **_SOURCE,
                     outage=outage)
    sensor_ids = _sensor_ids()
    gc_control = bool(config.runtime.gc_freeze)
    locked = trigger.locked
    try:
        with _gc_mode(gc_control):
            trigger.start(t0)
            feeder.start()
            while len(starts) < cycles:
                msg = ctrl_bus.recv(timeout=max(trigger.deadline - clock(), 0.0))
                if msg is None:
                    start = trigger.poll(clock())
                    deadline = start.t_s if start is not None else None
                else:
                    stamp = clock()
                    due = trigger.poll(stamp)
                    if due is not None:
                        run_cycle(due, due.t_s)
                    core.on_frame(msg.arbitration_id, bytes(msg.data), stamp, msg.is_extended_id,
                                  msg.is_error_frame, msg.is_remote_frame)
                    if msg.arbitration_id in sensor_ids:
                        state["last_rx"] = feeder.on_bus_at(msg, stamp)
                    deadline = trigger.deadline     # the open slot's, before the frame closes it
                    start = trigger.on_frame(msg.arbitration_id, stamp)
                if start is not None and len(starts) < cycles:
                    run_cycle(start, deadline)
                if trigger.locked != locked:
                    locked = trigger.locked
                    lock_changes.append((clock(), locked))
                if gc_control and trigger.deadline - clock() > period / 2:
                    gc.collect(0)
    finally:
        _stop_source(feeder, ctrl_bus, feed_bus)
    _raise_source_error(feeder)
    out = _loop_figures(lateness, starts, period, overruns, rx_last, tx_done, starts,
                        fallbacks=trigger.fallbacks)
    out["fallback_lateness_ms"] = _percentiles(fallback_lateness, 1e3)
    out["past_fallback_deadline_ms"] = _percentiles(past_deadline, 1e3)
    out["locked_at_end"] = trigger.locked
    out["locks_lost"] = trigger.locks_lost
    out["phase_error_max_locked_us"] = trigger.phase_error_max_s * 1e6
    out["tracked_period_ppm"] = (trigger.period_s / period - 1.0) * 1e6
    out["late_frames"] = trigger.late_frames
    out["feeder_late_max_ms"] = feeder.late_max_s * 1e3
    if outage is not None:
        out["lock"] = _outage_lock(lock_changes, feeder, outage, period)
    return out


def _outage_lock(lock_changes, feeder, outage: tuple[int, int], period_s: float) -> dict:
    """When the lock was lost after the outage began and regained after it ended (our clock,
    relative to the outage's ends as the feeder saw them); None: it did not happen."""
    began, ended = feeder.outage_began_at, feeder.outage_ended_at
    lost = next((t for t, locked in lock_changes if not locked and began is not None and t >= began), None)
    regained = next((t for t, locked in lock_changes if locked and ended is not None and t >= ended), None)
    locked_before = any(locked for t, locked in lock_changes if began is None or t < began)
    if locked_before and lost is None and ended is not None:
        regained = ended      # never lost: nothing to regain
    return {"outage_ms": (outage[1] - outage[0]) * period_s * 1e3,
            "locked_before": locked_before,
            "lost_after_outage_began_ms": None if lost is None else (lost - began) * 1e3,
            "regained_after_outage_ended_s": None if regained is None else regained - ended}


def bench_sensor_outage(config, traffic: SensorTraffic, mode=None) -> dict:
    """The sensor loop over OUTAGE_RUN_CYCLES with the source silent for OUTAGE_CYCLES periods
    after OUTAGE_AT_CYCLE (the target: lock regained within 1 s)."""
    out = bench_sensor_loop(config, traffic, OUTAGE_RUN_CYCLES, mode,
                            outage=(OUTAGE_AT_CYCLE, OUTAGE_AT_CYCLE + OUTAGE_CYCLES))
    out.pop("latency_us")
    return out


_SOURCE = {"drift_ppm": SOURCE_DRIFT_PPM, "jitter_s": SOURCE_JITTER_S}


def _sensor_ids() -> frozenset:
    from firmware_py.codec import IMU_ACCEL, IMU_RATE, STRUT_POS  # noqa: PLC0415
    return frozenset((STRUT_POS, IMU_ACCEL, IMU_RATE))


# ------------------------------------------------------------------------------------------
# Cycle compute and its stages
# ------------------------------------------------------------------------------------------
@contextlib.contextmanager
def _gc_mode(gc_freeze: bool):
    was_enabled = gc.isenabled()
    if gc_freeze:
        gc.collect()
        gc.freeze()
        gc.disable()
    try:
        yield
    finally:
        if gc_freeze:
            gc.unfreeze()
            if was_enabled:
                gc.enable()


def bench_cycle_compute(config, traffic: SensorTraffic, cycles: int, mode=None) -> list[float]:
    """Seconds per full cycle: the period's on_frame calls, then cycle()."""
    from firmware_py.runtime import ControllerCore  # noqa: PLC0415

    per_cycle = traffic.by_cycle()[:cycles]
    period = float(config.runtime.period_s)
    core = ControllerCore(config, mode)
    pc = time.perf_counter_ns
    gc_freeze = bool(config.runtime.gc_freeze)
    out = [0.0] * len(per_cycle)
    with _gc_mode(gc_freeze):
        for k, frames in enumerate(per_cycle):
            t_base = k * period
            t_start = pc()
            for offset, frame_id, data in frames:
                core.on_frame(frame_id, data, t_base + offset)
            core.cycle(t_base + period)
            out[k] = (pc() - t_start) * 1e-9
            if gc_freeze:
                gc.collect(0)   # the clock trigger does this in idle time
    return out


class _StageTimer:
    """Per-call timing of wrapped callables, accumulated per cycle (ns)."""

    def __init__(self):
        self.acc: dict[str, int] = defaultdict(int)
        self.calls: dict[str, int] = defaultdict(int)
        self._restore: list = []

    def wrap(self, name: str, fn):
        acc, calls, pc = self.acc, self.calls, time.perf_counter_ns

        def timed(*args, **kwargs):
            t = pc()
            try:
                return fn(*args, **kwargs)
            finally:
                acc[name] += pc() - t
                calls[name] += 1
        return timed

    def patch(self, obj, attr: str, name: str) -> None:
        """Wraps ``obj.attr`` (an instance or module attribute); undone by ``restore``."""
        if any(o is obj and a == attr for o, a, _, _ in self._restore):
            raise ValueError(f"{attr} of {obj!r} is wrapped already: it would be timed twice")
        had = attr in vars(obj)
        self._restore.append((obj, attr, had, vars(obj).get(attr)))
        setattr(obj, attr, self.wrap(name, getattr(obj, attr)))

    def restore(self) -> None:
        for obj, attr, had, value in reversed(self._restore):
            if had:
                setattr(obj, attr, value)
            else:
                delattr(obj, attr)
        self._restore.clear()


# Stages in report order; every stage is exclusive (a parent's time minus the timed calls inside
# it), so the stages add up to the instrumented cycle. The hooks are what ControllerCore calls on
# its hot path: the codecs generated from the DBC (codec.MessageCodec), E2E, the law's parts.
STAGES = (
    ("receive_e2e_check", "E2EReceiver.check: autosar-e2e CRC, alive-counter sequence"),
    ("receive_decode_generated", "MessageCodec.decode_raw (generated from the DBC) in the supervisor"),
    ("receive_plausibility", "on_frame minus the two above: plausibility, stuck detection, stats"),
    ("supervise", "cycle() minus the control law and FrameEncoder.encode_values: deadlines, "
                  "validity, mode, state machine, faults, inputs, status values"),
    ("estimate", "ControlLaw._estimate minus the map: strut velocities, body state"),
    ("map", "RollCentreMap.lookup"),
    ("roll_axis", "roll_axis_frame + velocities_at_ra"),
    ("allocate", "ForceAllocator.allocate*"),
    ("skyhook_realise", "ControlLaw.step/observe minus the above: demands, realisation, slew"),
    ("encode_generated", "MessageCodec.encode_values (generated from the DBC) for DAMPER_CMD + "
                         "SUSP_STATUS"),
    ("encode_e2e", "FrameEncoder.encode_values minus the generated encoder: alive counter, "
                   "autosar-e2e P01 protect (CRC), copies"),
)


def _stage_values(a) -> dict[str, int]:
    """ns per stage from the accumulated ns per hook (see instrument_core for the hooks)."""
    law = a["step"] + a["observe"]
    return {
        "receive_e2e_check": a["e2e_check"],
        "receive_decode_generated": a["decode_raw"],
        "receive_plausibility": a["on_frame"] - a["e2e_check"] - a["decode_raw"],
        "supervise": a["cycle"] - law - a["encode_values"],
        "estimate": a["estimate"] - a["map"],
        "map": a["map"],
        "roll_axis": a["roll_axis"],
        "allocate": a["allocate"],
        "skyhook_realise": law - a["estimate"] - a["roll_axis"] - a["allocate"],
        "encode_generated": a["encode_generated"],
        "encode_e2e": a["encode_values"] - a["encode_generated"],
    }


def instrument_core(core, timer: _StageTimer) -> None:
    """Wraps the hooks the stages are computed from on ``core``'s own objects (and the law
    module's two roll-axis functions); ``timer.restore()`` undoes every wrapper. Give the core
    its own database: the generated codecs are shared by every core of one database."""
    from firmware_py.codec import received_frame_ids, sent_frame_ids  # noqa: PLC0415
    from firmware_py.control import law as law_module  # noqa: PLC0415

    sup, encoder = core.supervisor, core.encoder
    timer.patch(core, "on_frame", "on_frame")
    timer.patch(core, "cycle", "cycle")
    timer.patch(sup.e2e, "check", "e2e_check")
    # The supervisor holds SUSP_MODE_REQ's codec twice (codecs and _mode_codec): one object.
    for frame_id in sorted(received_frame_ids(core.db)):
        timer.patch(sup.codecs[frame_id], "decode_raw", "decode_raw")
    timer.patch(encoder, "encode_values", "encode_values")
    for frame_id in sorted(sent_frame_ids(core.db)):
        timer.patch(encoder.codecs[frame_id], "encode_values", "encode_generated")
    law = core.control_law
    if law is not None:
        timer.patch(law, "step", "step")
        if core._law_observe is not None:  # noqa: SLF001 - the core binds observe once
            timer.patch(core, "_law_observe", "observe")
        timer.patch(law, "_estimate", "estimate")
        timer.patch(law.rc_map, "lookup", "map")
        for attr in ("allocate", "allocate_degraded", "allocate_design"):
            timer.patch(law.allocator, attr, "allocate")
        timer.patch(law_module, "roll_axis_frame", "roll_axis")
        timer.patch(law_module, "velocities_at_ra", "roll_axis")


def bench_stages(config, traffic: SensorTraffic, cycles: int, mode=None) -> dict:
    """Per-stage times (µs per cycle) from an instrumented core on its own DBC objects."""
    import cantools  # noqa: PLC0415
    from dbc import dbc_path  # noqa: PLC0415
    from firmware_py.runtime import ControllerCore  # noqa: PLC0415

    db = cantools.database.load_file(str(dbc_path()), strict=True)
    core = ControllerCore(config, mode, db=db)
    timer = _StageTimer()
    per_cycle = traffic.by_cycle()[:cycles]
    period = float(config.runtime.period_s)
    pc = time.perf_counter_ns
    rows = defaultdict(list)
    totals = []
    gc_freeze = bool(config.runtime.gc_freeze)
    try:
        instrument_core(core, timer)
        with _gc_mode(gc_freeze):
            for k, frames in enumerate(per_cycle):
                timer.acc.clear()
                t_base = k * period
                t_start = pc()
                for offset, frame_id, data in frames:
                    core.on_frame(frame_id, data, t_base + offset)
                core.cycle(t_base + period)
                totals.append(pc() - t_start)
                for name, value in _stage_values(timer.acc).items():
                    rows[name].append(value)
                if gc_freeze:
                    gc.collect(0)
    finally:
        timer.restore()
    mean_total = statistics.fmean(totals) if totals else 0.0
    stages = {}
    for name, what in STAGES:
        values = np.asarray(rows[name], float) * 1e-3
        stages[name] = {"p50": float(np.percentile(values, 50)), "p99": float(np.percentile(values, 99)),
                        "mean": float(values.mean()),
                        "share_of_mean": float(values.mean() * 1e3 / mean_total) if mean_total else None,
                        "what": what}
    return {"stages_us": stages,
            # a stage that reads 0 was never reached (or its hook went stale): say so
            "stages_not_timed": [name for name, s in stages.items() if not s["mean"] > 0.0],
            "instrumented_total_us": _percentiles(np.asarray(totals, float) * 1e-3),
            "timed_calls_per_cycle": {k: v / max(1, len(per_cycle)) for k, v in sorted(timer.calls.items())},
            "controller_states": {s.name: n for s, n in core.stats.state_cycles.items() if n}}


# ------------------------------------------------------------------------------------------
# Plant
# ------------------------------------------------------------------------------------------
def bench_plant(config, sim_seconds: float, seed: int = 1, repeats: int = DEFAULT_REPEATS) -> dict:
    """Simulated seconds per wall second of VehiclePlant.advance, one command per period."""
    from plant_sim.tracks import make_track  # noqa: PLC0415
    from plant_sim.vehicle import VehiclePlant  # noqa: PLC0415

    period = float(config.runtime.period_s)
    fail_safe = float(config.damper.fail_safe_current_A)
    currents = [fail_safe] * 4
    track = make_track(PLANT_TRACK, seed)
    sim_seconds = min(sim_seconds, track.default_duration_s())
    steps = int(round(sim_seconds / period))
    factors = []
    for _ in range(max(1, repeats)):
        plant = VehiclePlant("nominal", track, track.speed_kmh, seed, damper="semi-active", start_at_rest=False)
        plant.apply_currents(currents, 0.0)
        plant.advance(period)   # compiled kernels loaded before the clock starts
        t = time.perf_counter()
        for k in range(1, steps):
            plant.apply_currents(currents, k * period)
            plant.advance((k + 1) * period)
        wall = time.perf_counter() - t
        factors.append((steps - 1) * period / wall)
    return {"realtime_factor": float(statistics.median(factors)),
            "runs": [float(f) for f in factors], "simulated_s_per_run": (steps - 1) * period,
            "track": PLANT_TRACK, "speed_kmh": track.speed_kmh,
            "step_hz": float(config.plant.step_hz), "damper": "semi-active"}


# ------------------------------------------------------------------------------------------
# Replay
# ------------------------------------------------------------------------------------------
def baseline_decode(path: Path, db) -> tuple[int, float]:
    """(frames, seconds): python-can LogReader + cantools decode, no controller."""
    decode = db.decode_message
    known = {m.frame_id for m in db.messages}
    n = 0
    t = time.perf_counter()
    with can.LogReader(str(path)) as reader:
        for msg in reader:
            if msg.arbitration_id in known:
                decode(msg.arbitration_id, msg.data)
            n += 1
    return n, time.perf_counter() - t


def bench_replay(config, log_path: Path, out_path: Path, log_duration_s: float,
                 repeats: int = DEFAULT_REPEATS, progress: bool = False) -> dict:
    from firmware_py.codec import load_database  # noqa: PLC0415
    from firmware_py.replay import replay  # noqa: PLC0415

    db = load_database()
    replay_fps, baseline_fps, ratios, walls = [], [], [], []
    frames = cycles = 0
    for r in range(max(1, repeats)):
        n_before, s_before = baseline_decode(log_path, db)
        result = replay(log_path, out_path, config)
        n_after, s_after = baseline_decode(log_path, db)
        frames = result.frames_total
        cycles = result.cycles
        fps = frames / result.wall_time_s
        base = (n_before + n_after) / (s_before + s_after)
        replay_fps.append(fps)
        baseline_fps.append(base)
        ratios.append(fps / base)
        walls.append(result.wall_time_s)
        _say(progress, f"replay run {r + 1}: {fps:,.0f} frames/s, baseline {base:,.0f} frames/s")
    wall = statistics.median(walls)
    return {
        "frames": frames, "cycles": cycles, "log_duration_s": log_duration_s,
        "frames_per_s": float(statistics.median(replay_fps)),
        "baseline_decode_frames_per_s": float(statistics.median(baseline_fps)),
        "ratio_to_baseline": float(statistics.median(ratios)),
        "x_realtime": float(log_duration_s / wall),
        "us_per_frame": float(1e6 / statistics.median(replay_fps)),
        "baseline_us_per_frame": float(1e6 / statistics.median(baseline_fps)),
        "runs": {"frames_per_s": replay_fps, "baseline_decode_frames_per_s": baseline_fps},
        "final_state": result.core.state.name,
    }


# ------------------------------------------------------------------------------------------
# The whole benchmark
# ------------------------------------------------------------------------------------------
def _target(value, limit, passed) -> dict:
    return {"value": value, "limit": limit, "pass": bool(passed) if value is not None else False}


def evaluate_targets(result: dict) -> dict:
    loop, replay_ = result["loop"]["clock"], result["replay"]
    lat, drift = loop["lateness_p99_ms"], loop["drift_ppm"]
    sensor_latency = result["latency_us"]["sensor"]
    s50, s99 = sensor_latency["p50"], sensor_latency["p99"]
    fb99 = result["loop"]["sensor"]["fallback_lateness_ms"]["p99"]
    past99 = result["loop"]["sensor"]["past_fallback_deadline_ms"]["p99"]
    relock = result["sensor_outage"]["lock"]["regained_after_outage_ended_s"]
    cyc = result["cycle_compute_us"]["p99"]
    rf = result["plant_realtime_factor"]
    ratio, x_rt = replay_["ratio_to_baseline"], replay_["x_realtime"]
    return {
        "lateness_p99_ms": _target(lat, f"<= {TARGETS['lateness_p99_ms']}", lat <= TARGETS["lateness_p99_ms"]),
        "sensor_latency_p50_us": _target(s50, f"<= {TARGETS['sensor_latency_p50_us']}",
                                         s50 is not None and s50 <= TARGETS["sensor_latency_p50_us"]),
        "sensor_latency_p99_us": _target(s99, f"<= {TARGETS['sensor_latency_p99_us']}",
                                         s99 is not None and s99 <= TARGETS["sensor_latency_p99_us"]),
        # no fallback cycle at all: nothing was late, the target holds
        "sensor_fallback_lateness_p99_ms": _target(
            0.0 if fb99 is None else fb99, f"<= {TARGETS['sensor_fallback_lateness_p99_ms']}",
            fb99 is None or fb99 <= TARGETS["sensor_fallback_lateness_p99_ms"]),
        "sensor_past_fallback_deadline_p99_ms": _target(
            past99, f"<= {TARGETS['sensor_past_fallback_deadline_p99_ms']}",
            past99 is not None and past99 <= TARGETS["sensor_past_fallback_deadline_p99_ms"]),
        # never regained: no value, a failed target
        "sensor_relock_after_outage_s": _target(
            relock, f"<= {TARGETS['sensor_relock_after_outage_s']}",
            relock is not None and relock <= TARGETS["sensor_relock_after_outage_s"]),
        "abs_drift_ppm": _target(abs(drift), f"<= {TARGETS['abs_drift_ppm']}", abs(drift) <= TARGETS["abs_drift_ppm"]),
        "cycle_compute_p99_us": _target(cyc, f"<= {TARGETS['cycle_compute_p99_us']}",
                                        cyc <= TARGETS["cycle_compute_p99_us"]),
        "plant_realtime_factor": _target(rf, f">= {TARGETS['plant_realtime_factor']}",
                                         rf >= TARGETS["plant_realtime_factor"]),
        "replay_ratio_to_baseline": _target(ratio, f">= {TARGETS['replay_ratio_to_baseline']}",
                                            ratio >= TARGETS["replay_ratio_to_baseline"]),
        "replay_x_realtime": _target(x_rt, f">= {TARGETS['replay_x_realtime']}",
                                     x_rt >= TARGETS["replay_x_realtime"]),
    }


def run_benchmark(config, *, cycles: int = DEFAULT_CYCLES, replay_minutes: float = DEFAULT_REPLAY_MINUTES,
                  plant_seconds: float = PLANT_SECONDS, repeats: int = DEFAULT_REPEATS, seed: int = 1,
                  apply_settings: bool = True, work_dir: str | os.PathLike | None = None,
                  progress: bool = False) -> dict:
    """Runs every section; returns the JSON-ready result (see the module docstring)."""
    if cycles < 3:
        raise ValueError("cycles must be at least 3")
    with _captured_logs() as log_events:
        result = _run_sections(config, cycles, replay_minutes, plant_seconds, repeats, seed,
                               apply_settings, work_dir, progress)
    result["log_events"] = dict(sorted(log_events.items()))
    return result


def _run_sections(config, cycles, replay_minutes, plant_seconds, repeats, seed, apply_settings,
                  work_dir, progress) -> dict:
    from firmware_py.types import ControlMode  # noqa: PLC0415

    mode = ControlMode.from_cli(config.controller.default_mode)
    period = float(config.runtime.period_s)
    t_bench = time.perf_counter()

    # One recording serves all sections: the loop needs the N cycles (plus the naive loop's
    # margin), the replay the whole duration.
    needed_s = (max(cycles, OUTAGE_RUN_CYCLES) * (1.0 + NAIVE_FEED_MARGIN) + 20) * period
    record_s = max(replay_minutes * 60.0, needed_s)
    _say(progress, f"recording {record_s:.0f} s of closed-loop sensor traffic")
    traffic = record_sensor_traffic(config, record_s, seed, mode, progress)
    replay_cycles = int(round(replay_minutes * 60.0 / period))
    replay_traffic = SensorTraffic(period, replay_cycles,
                                   [f for f in traffic.frames if f[0] < replay_cycles * period],
                                   traffic.source)

    with realtime_scope(config, apply_settings) as realtime:
        _say(progress, f"cycle compute over {cycles} cycles")
        compute = bench_cycle_compute(config, traffic, cycles, mode)
        stages = bench_stages(config, traffic, cycles, mode)
        _say(progress, f"clock-trigger loop, {cycles} cycles ({cycles * period:.0f} s)")
        loop = bench_clock_loop(config, traffic, cycles, mode)
        _say(progress, f"sensor-trigger loop, {cycles} cycles")
        sensor = bench_sensor_loop(config, traffic, cycles, mode)
        _say(progress, f"sensor-trigger loop with a {OUTAGE_CYCLES * period * 1e3:.0f} ms sensor outage, "
                       f"{OUTAGE_RUN_CYCLES} cycles")
        outage = bench_sensor_outage(config, traffic, mode)
        _say(progress, f"Ratekeeper-style loop, {cycles} cycles")
        ratekeeper = bench_ratekeeper_loop(config, traffic, cycles, mode)
        _say(progress, f"naive sleep loop, {cycles} cycles")
        naive = bench_naive_loop(config, traffic, cycles, mode)
    realtime["applies_to"] = ("cycle_compute_us, loop, latency_us; plant and replay run with "
                              "the process's original scheduling")

    _say(progress, f"plant on {PLANT_TRACK}")
    plant = bench_plant(config, plant_seconds, seed, repeats)

    with tempfile.TemporaryDirectory(prefix="hil-bench-", dir=work_dir) as tmp:
        log_path = Path(tmp) / "sensors.log"
        write_candump(replay_traffic, log_path)
        size = log_path.stat().st_size
        _say(progress, f"replay of {replay_minutes:g} min ({len(replay_traffic.frames)} frames, "
                       f"{size / 1e6:.1f} MB)")
        replay_ = bench_replay(config, log_path, Path(tmp) / "out.log", replay_traffic.duration_s,
                               repeats, progress)
        replay_["log_bytes"] = size
        replay_["log_frames"] = len(replay_traffic.frames)

    loops = {"clock": loop, "sensor": sensor, "baseline_ratekeeper": ratekeeper,
             "baseline_naive": naive}
    latency = {name: section.pop("latency_us") for name, section in loops.items()}
    result = {
        "loop": loops,
        "cycle_compute_us": {**_percentiles(compute, 1e6), "cycles": len(compute), **stages},
        "latency_us": latency,
        "sensor_outage": outage,
        "plant_realtime_factor": plant["realtime_factor"],
        "plant": plant,
        "replay": replay_,
        "traffic": {"source": traffic.source, "recorded_s": traffic.duration_s,
                    "frames": len(traffic.frames), "sensor_drift_ppm": SOURCE_DRIFT_PPM,
                    "sensor_jitter_ms": SOURCE_JITTER_S * 1e3},
        "realtime": realtime,
        "machine": machine_info(),
        "parameters": {"cycles": cycles, "replay_minutes": replay_minutes, "plant_seconds": plant_seconds,
                       "repeats": repeats, "seed": seed, "period_s": period, "mode": mode.cli_name},
    }
    result["targets"] = evaluate_targets(result)
    result["targets_passed"] = all(t["pass"] for t in result["targets"].values())
    result["bench_wall_s"] = time.perf_counter() - t_bench
    return result


def format_text(r: dict) -> str:
    loops, cyc, rep = r["loop"], r["cycle_compute_us"], r["replay"]
    names = ("clock", "sensor", "baseline_ratekeeper", "baseline_naive")
    lines = [
        f"machine: {r['machine']['cpu_model']}, {r['machine']['cores_logical']} cores, {r['machine']['python']}",
        f"realtime: {r['realtime']['policy']} prio {r['realtime']['priority']}, CPUs {r['realtime']['cpu_affinity']}, "
        f"gc {r['realtime']['gc_mode']}",
        "",
        f"sensors: {r['traffic']['sensor_drift_ppm']:g} ppm drift, +-{r['traffic']['sensor_jitter_ms']:g} ms jitter",
        f"{'loop (' + str(loops['clock']['cycles']) + ' cycles)':<28}{'clock':>12}{'sensor':>12}"
        f"{'ratekeeper':>12}{'naive':>12}",
    ]

    def row(key, values, fmt):
        lines.append(f"  {key:<26}" + "".join(f"{'-' if v is None else format(v, fmt):>12}" for v in values))

    for key in ("lateness_p50_ms", "lateness_p99_ms", "lateness_max_ms", "drift_ppm"):
        row(key, [loops[n][key] for n in names], ".3f")
    row("overruns", [loops[n]["overruns"] for n in names], "d")
    row("fallbacks", [loops[n]["fallbacks"] for n in names], "d")
    for q in ("p50", "p99"):
        row(f"start_jitter_{q}_us", [loops[n]["start_jitter_us"][q] for n in names], ".0f")
    for q in ("p50", "p99"):
        row(f"latency rx->cmd {q} us", [r["latency_us"][n][q] for n in names], ".0f")
    past = loops["sensor"]["past_fallback_deadline_ms"]
    lock = r["sensor_outage"]["lock"]
    regained = lock["regained_after_outage_ended_s"]
    lines += [
        f"sensor cycle start past its fallback deadline: p50 {past['p50']:.3f} ms, p99 {past['p99']:.3f} ms",
        f"sensor lock after a {lock['outage_ms']:.0f} ms outage: "
        + ("not regained" if regained is None else f"regained {regained * 1e3:.0f} ms after it ended"),
        f"cycle compute: p50 {cyc['p50']:.0f} us, p99 {cyc['p99']:.0f} us, max {cyc['max']:.0f} us",
    ]
    for name, s in cyc["stages_us"].items():
        lines.append(f"  {name:<24} p50 {s['p50']:8.1f} us  p99 {s['p99']:8.1f} us  "
                     f"{(s['share_of_mean'] or 0) * 100:5.1f} %")
    if cyc["stages_not_timed"]:
        lines.append(f"  stages that read 0 (never reached): {', '.join(cyc['stages_not_timed'])}")
    lines += [
        f"plant realtime factor ({PLANT_TRACK}): {r['plant_realtime_factor']:.0f}x",
        f"replay: {rep['frames_per_s']:,.0f} frames/s ({rep['x_realtime']:.0f}x real time); baseline "
        f"LogReader+decode {rep['baseline_decode_frames_per_s']:,.0f} frames/s; ratio {rep['ratio_to_baseline']:.3f}",
        "",
        "targets:",
    ]
    for name, t in r["targets"].items():
        lines.append(f"  {'PASS' if t['pass'] else 'FAIL'}  {name:<26} {t['value']:.4g} ({t['limit']})")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m hil bench",
                                description="Timing benchmark of the controller against its baselines.")
    p.add_argument("--quick", action="store_true",
                   help=f"{QUICK_CYCLES} cycles, {QUICK_REPLAY_MINUTES:g}-minute replay log, short plant run")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--cycles", type=int, default=None, help=f"loop cycles (default {DEFAULT_CYCLES})")
    p.add_argument("--replay-minutes", type=float, default=None,
                   help=f"length of the generated replay log (default {DEFAULT_REPLAY_MINUTES:g})")
    p.add_argument("--plant-seconds", type=float, default=None,
                   help=f"simulated seconds per plant run (default {PLANT_SECONDS:g}, --quick {QUICK_PLANT_SECONDS:g})")
    p.add_argument("--repeats", type=int, default=DEFAULT_REPEATS,
                   help="replay/baseline pairs and plant runs (medians are reported)")
    p.add_argument("--seed", type=int, default=1, help="seed of the benchmark inputs")
    p.add_argument("--config", default=None, help="TOML merged over the defaults "
                   "(runtime.realtime_priority, runtime.cpu_affinity, runtime.gc_freeze apply)")
    p.add_argument("--priority", type=int, default=None,
                   help="SCHED_FIFO priority for the timing sections (overrides runtime.realtime_priority)")
    p.add_argument("--cpus", default=None,
                   help="CPU affinity for the timing sections, e.g. 1 or 0,1 (overrides runtime.cpu_affinity)")
    p.add_argument("--out", type=Path, default=None, help="also write the JSON to this file")
    p.add_argument("--strict", action="store_true", help="exit 1 when a target fails")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--fleet", action="store_true",
                   help="only the fleet section (hil.bench_fleet): replay-batch throughput at 1 and "
                        "2 workers, scheduler overhead per log; JSON key 'fleet'")
    return p


def main(argv: list[str] | None = None) -> int:
    from firmware_py.config import ConfigError, load_config  # noqa: PLC0415

    args = build_parser().parse_args(argv)
    try:
        runtime = {}
        if args.priority is not None:
            runtime["realtime_priority"] = args.priority
        if args.cpus is not None:
            runtime["cpu_affinity"] = [int(c) for c in args.cpus.split(",") if c.strip()]
        config = load_config(args.config, overrides={"runtime": runtime} if runtime else None)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.fleet:
        return _fleet_main(config, args)
    cycles = args.cycles or (QUICK_CYCLES if args.quick else DEFAULT_CYCLES)
    minutes = args.replay_minutes or (QUICK_REPLAY_MINUTES if args.quick else DEFAULT_REPLAY_MINUTES)
    result = run_benchmark(config, cycles=cycles, replay_minutes=minutes,
                           plant_seconds=args.plant_seconds or (QUICK_PLANT_SECONDS if args.quick else PLANT_SECONDS),
                           repeats=args.repeats, seed=args.seed, progress=not args.quiet)
    text = json.dumps(result, indent=1)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n", "utf-8")
    print(text if args.json else format_text(result))
    return 1 if args.strict and not result["targets_passed"] else 0


def _fleet_main(config, args) -> int:
    from hil import bench_fleet  # noqa: PLC0415

    fleet = bench_fleet.bench_fleet(
        config, seed=args.seed, progress=not args.quiet, repeats=args.repeats,
        logs=bench_fleet.QUICK_LOGS if args.quick else bench_fleet.DEFAULT_LOGS,
        log_minutes=(args.replay_minutes or (bench_fleet.QUICK_LOG_MINUTES if args.quick
                                             else bench_fleet.DEFAULT_LOG_MINUTES)))
    result = {"fleet": fleet, "targets": {"fleet_scaling_2_workers": fleet["target"]},
              "targets_passed": fleet["target"]["pass"], "machine": machine_info()}
    text = json.dumps(result, indent=1)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n", "utf-8")
    if args.json:
        print(text)
    else:
        runs = fleet["runs"]
        print("\n".join(
            [f"fleet: {fleet['logs']} logs of {fleet['log_minutes']:g} min"]
            + [f"  {name:<16} {r['logs_per_s']:7.2f} logs/s  {r['log_hours_per_wall_hour']:7.0f} h/h  "
               f"noop {r['noop_task_round_trip_us']:8.0f} us  startup {r['startup_s']:.1f} s  "
               f"cores {r['cores_obtained']:.2f}"
               for name, r in runs.items()]
            + [f"  scaling 2/1: {fleet['scaling_2_over_1']}",
               f"  overhead per log [ms]: {fleet['overhead_per_log_ms']}"]))
    return 1 if args.strict and not result["targets_passed"] else 0


if __name__ == "__main__":
    sys.exit(main())

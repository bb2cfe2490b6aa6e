"""Closed loop over a CAN bus: the plant simulator and the controller exchanging real frames.

``run_closed_loop(config, controller, track, speed_kmh, duration_s, seed, bus=..., out_dir=...)``
is the library function behind ``python -m hil run``; it returns the metrics dict and writes
``metrics.json``, ``can.log`` (candump format, every frame in both directions) and ``report.png``
into ``out_dir``, and on the virtual bus ``truth.npz``: the plant's physical truth at the control
rate (``hil.truth``).

Buses:

- ``virtual`` (default): plant and controller in this process, each with its own python-can
  ``virtual`` bus object on one private channel (``preserve_timestamps=True``: a frame's timestamp
  is the simulation time its sender stamped). Lockstep per control period P (10 ms), k = 0, 1, ...:

      plant.sensor_frames(k P) (advances the plant to k P + sensor phase) -> sent on the plant's bus
      controller bus: receive, tap, FrameTrigger.feed(frame)   (runs every cycle T <= frame time)
      FrameTrigger.advance_to((k + 1) P) -> cycle at (k + 1) P -> DAMPER_CMD, SUSP_STATUS sent on
      the controller's bus with timestamp (k + 1) P
      plant bus: receive, tap, plant.on_frame(msg)   (the plant applies the command at its time)

  Nothing is called directly across the two sides: every value travels as an E2E-protected,
  DBC-encoded frame. Deterministic: the same seed gives bit-identical metrics.json and can.log.
- ``udp_multicast`` / ``socketcan``: plant and controller as separate processes
  (``python -m plant_sim run ... --lockstep`` and ``python -m firmware_py run --trigger
  lockstep``, or ``--trigger clock`` with ``--realtime``), this process only listens and logs
  (see ``hil.processes``). Lockstep: ``can.log`` is in simulation time (the sets counted as the
  controller counts them), so it compares with a virtual run's; ``--realtime``: receive times.

Passive controllers (``passive``, ``passive-ride``, ``passive-handling``) run the plant's passive
damper and no controller: the plant's sensor frames are still on the bus (and in the log).
``fixed:CURRENT_A`` (e.g. ``fixed:1.25``) is the plant's own semi-active damper with its drivers
holding that current at every corner, also without a controller: the "best fixed setting"
baseline is the best of a sweep of these (``hil.compare``). Virtual bus only.

Fault injection: ``tap`` (see ``hil.tap``) filters every frame on its way to the receiver, in both
directions, in the virtual harness.

Joining a driving vehicle: ``join_at_s`` starts the controller at that simulation time (before
it none runs; the damper drivers stay de-energised). ``kill-restart`` faults end the controller
without a fail-safe frame and start a fresh one: a SIGKILLed process on the separate-process
buses, a dropped in-process ControllerCore on the virtual bus (``hil.join`` scores both against
the truth).
"""
from __future__ import annotations

import heapq
import itertools
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from firmware_py.types import ControlMode
from hil import metrics as metrics_mod
from hil.record import RunRecord, first_sensor_time, read_bus_trace
from hil.tap import TO_CONTROLLER, TO_PLANT, Tap, TapCounter

PASSIVE_CONTROLLERS = ("passive", "passive-ride", "passive-handling")
ACTIVE_CONTROLLERS = ("sky-cg", "sky-ra", "comfort-ra")
CONTROLLERS = PASSIVE_CONTROLLERS + ACTIVE_CONTROLLERS
FIXED_PREFIX = "fixed:"
# The vehicle starts at rest on flat ground and drives onto the track over its ramp; the metrics
# window opens when both axles are past the ramp and this settling time more has passed: 2 s is
# more than 3 time constants of the slowest (0.9 Hz, zeta >= 0.2) body mode and of the ISO 2631
# 0.4 Hz band limit. The controller runs from t = 0 (at rest): its start is in the run, and in
# can.log and the report, only not in the scores.
DEFAULT_SETTLE_S = 2.0
# Plant signals for the metrics: 500 Hz resolves everything up to the ISO 2631 weightings'
# 80 Hz and wheel hop (9 Hz) many times over; the weighting filter upsamples internally.
RECORD_HZ = 500.0
LOG_CHANNEL = "vcan0"   # channel name written into can.log (candump convention)
_channel_ids = itertools.count()

TIMING_BASIS_LOCKSTEP = (
    "lockstep (virtual bus): cycles run at their nominal simulation times, so lateness and "
    "overruns are zero by construction and the latency is the simulated sensor-to-command age; "
    "wall-clock computation times are in timing_wallclock.json (not reproducible, kept out of "
    "this file)")
TIMING_BASIS_PROCESSES = (
    "separate processes: lateness/overruns from SUSP_STATUS (CycleLatenessMax over "
    "runtime.lateness_window_s, OverrunCount); latency from the receive timestamps in can.log")
TIMING_BASIS_PROCESSES_LOCKSTEP = (
    "lockstep (separate processes): cycles counted from the plant's sensor sets run at their "
    "simulation times, so lateness and overruns are zero by construction and the latency is "
    "the simulated sensor-to-command age (can.log is in simulation time); the wall-clock round "
    "trip per cycle is in timing_wallclock.json")


@dataclass
class _Delivery:
    """Frames in flight to one receiver, in delivery-time order (the tap may delay)."""
    queue: list = field(default_factory=list)
    seq: itertools.count = field(default_factory=itertools.count)

    def push(self, msg: can.Message) -> None:
        heapq.heappush(self.queue, (msg.timestamp, next(self.seq), msg))

    def pop_due(self, t_s: float) -> list[can.Message]:
        out = []
        while self.queue and self.queue[0][0] <= t_s + 1e-12:
            out.append(heapq.heappop(self.queue)[2])
        return out


def _receive_all(bus: can.BusABC) -> list[can.Message]:
    out = []
    while True:
        msg = bus.recv(timeout=0.0)
        if msg is None:
            return out
        out.append(msg)


def _message(frame_id: int, data: bytes, t_s: float) -> can.Message:
    return can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, timestamp=t_s,
                       channel=LOG_CHANNEL)


def _log_copy(msg: can.Message, *, is_rx: bool) -> can.Message:
    return can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data),
                       is_extended_id=msg.is_extended_id, is_error_frame=msg.is_error_frame,
                       is_remote_frame=msg.is_remote_frame, dlc=msg.dlc, timestamp=msg.timestamp,
                       channel=LOG_CHANNEL, is_rx=is_rx)


def fixed_current_of(controller: str) -> float | None:
    """The current of a ``fixed:CURRENT_A`` spec (None for any other controller); ValueError
    with the fix for a malformed one."""
    if not controller.startswith(FIXED_PREFIX):
        return None
    text = controller[len(FIXED_PREFIX):]
    try:
        current = float(text)
    except ValueError:
        raise ValueError(f"controller {controller!r}: fixed:CURRENT_A needs a current in A, e.g. fixed:1.2") from None
    if not (current >= 0.0 and current == current and current != float("inf")):
        raise ValueError(f"controller {controller!r}: the fixed current must be a finite number >= 0 A")
    return current


def fixed_controller(current_A: float) -> str:
    """The spec of a fixed setting, written the same way for the same current."""
    return f"{FIXED_PREFIX}{current_A:g}"


def check_controller(controller: str) -> str:
    """``controller`` if it is a known controller or a valid fixed:CURRENT_A spec, else ValueError
    (also usable as an argparse ``type``)."""
    current = fixed_current_of(controller)
    if controller not in CONTROLLERS and current is None:
        raise ValueError(f"unknown controller {controller!r} (known: {', '.join(CONTROLLERS)}, "
                         f"{FIXED_PREFIX}CURRENT_A)")
    if current is not None:
        from plant_sim.damper import load_plant_damper  # noqa: PLC0415
        damper = load_plant_damper()
        if not damper.current_min_A <= current <= damper.current_max_A:
            raise ValueError(f"controller {controller!r}: the plant's drivers hold "
                             f"{damper.current_min_A:g} ... {damper.current_max_A:g} A")
    return controller


def _plant_driver_hold_s() -> float:
    """How long the plant's damper drivers hold the last command (they, not the controller's
    configuration, decide when the valves de-energise)."""
    from plant_sim.damper import load_plant_damper  # noqa: PLC0415
    return float(load_plant_damper().command_hold_s)


def plant_damper_for(controller: str) -> str:
    if controller in ACTIVE_CONTROLLERS or controller.startswith(FIXED_PREFIX):
        return "semi-active"
    return controller


def resolve_run(track: str, speed_kmh: float | None, duration_s: float | None, seed: int):
    """(track object, speed, duration on the track) with the track's defaults filled in."""
    from plant_sim.tracks import TRACKS, make_track  # noqa: PLC0415
    if track not in TRACKS:
        raise ValueError(f"unknown track {track!r} (known: {', '.join(TRACKS)})")
    speed = float(TRACKS[track].default_speed_kmh if speed_kmh is None else speed_kmh)
    track_obj = make_track(track, seed, speed)
    duration = float(track_obj.default_duration_s(speed) if duration_s is None else duration_s)
    return track_obj, speed, duration


def metrics_window(drive, duration_on_track_s: float, settle_s: float, *, ramp_is_flat: bool = False) -> dict:
    """What the metrics score: from both axles past the ramp plus ``settle_s`` to the end of the
    run; a run too short for that scores the second half of its time on the track, and says so.

    ``ramp_is_flat``: the track is flat over its ramp (a single obstacle after a flat approach),
    so the ramp disturbs nothing and the vehicle only has to settle from the drive-off: the window
    then opens ``settle_s`` after the acceleration ends, before the obstacle, which is what such
    a track is for."""
    end = drive.track_reached_s + duration_on_track_s
    if ramp_is_flat:
        start = drive.standstill_s + drive.accelerating_s + settle_s
        reason = (f"after the vehicle has driven off and settled on flat ground: at rest from t = 0, "
                  f"driving off at {drive.standstill_s:g} s, at speed from "
                  f"{drive.standstill_s + drive.accelerating_s:.3f} s, then {settle_s:g} s of settling "
                  f"(the track is flat over its {drive.ramp_m:g} m ramp; front axle on the track at "
                  f"{drive.track_reached_s:.3f} s)")
    else:
        start = drive.on_track_s + settle_s
        reason = (f"after the vehicle reaches the track and settles: at rest on flat ground from t = 0, "
                  f"driving off at {drive.standstill_s:g} s, front axle "
                  f"on the track at {drive.track_reached_s:.3f} s, both axles past the {drive.ramp_m:g} m ramp "
                  f"at {drive.on_track_s:.3f} s, then {settle_s:g} s of settling")
    if start > end - 0.5 * duration_on_track_s:
        start = drive.track_reached_s + 0.5 * duration_on_track_s
        reason = (f"shortened (the run ends before the vehicle is on the track and settled): the second "
                  f"half of the {duration_on_track_s:g} s on the track, front axle on the track at "
                  f"{drive.track_reached_s:.3f} s")
    return {"start_s": start, "end_s": end, "reason": reason, "track_reached_s": drive.track_reached_s,
            "on_track_s": drive.on_track_s, "settle_s": settle_s}


def track_is_flat_over(track_obj, length_m: float) -> bool:
    """Both tracks of the road exactly flat over its first ``length_m``: sampled at 1 cm."""
    x = np.linspace(0.0, length_m, max(2, int(round(length_m / 0.01)) + 1))
    left, right = track_obj.road_profile(x)
    return not (np.any(left != 0.0) or np.any(right != 0.0))


def run_closed_loop(config, controller: str, track: str, speed_kmh: float | None = None,
                    duration_s: float | None = None, seed: int = 1, *, bus: str = "virtual",
                    channel: str | None = None, realtime: bool = False, settle_s: float | None = None,
                    out_dir: Path | str, tap: Tap | None = None, process_faults=(),
                    write_report: bool = True, vehicle: str = "nominal", start_at_rest: bool = True,
                    join_at_s: float | None = None, trigger: str = "clock",
                    bus_options: dict | None = None) -> dict:
    """One run; returns the metrics (also written to ``out_dir/metrics.json``). ``tap``: frame
    faults in the virtual harness; ``process_faults``: ``kill-restart`` FaultSpecs for separate
    processes (``hil.faults.process_faults``). ``config`` is the controller's; the plant is the
    vehicle as built, ``vehicle`` (a ``plant_sim.params`` preset or TOML file). The vehicle starts
    at rest before the track (``start_at_rest=False``: at speed on the track's start from t = 0,
    for studies of a vehicle already driving); ``duration_s`` is the time from when it reaches
    the track. ``join_at_s``: the controller starts only at that simulation time, while the
    vehicle already drives. ``process_faults`` (``kill-restart``) on the virtual bus drop the
    in-process controller at the onset (no fail-safe frame, as a crash) and start a fresh one at
    the end. Virtual bus: the plant's truth is written to ``out_dir/truth.npz`` (``hil.truth``).
    ``trigger``: the controller process's trigger in a ``realtime`` run (``clock`` or ``sensor``);
    lockstep and virtual runs always follow the frames."""
    from plant_sim.params import load_vehicle  # noqa: PLC0415
    from plant_sim.vehicle import drive_profile  # noqa: PLC0415
    check_controller(controller)
    if fixed_current_of(controller) is not None and bus != "virtual":
        raise ValueError(f"{controller}: a fixed setting runs on the virtual bus (--interface virtual)")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    track_obj, speed, on_track = resolve_run(track, speed_kmh, duration_s, seed)
    vehicle_params = load_vehicle(vehicle)
    drive = drive_profile(vehicle_params, speed, start_at_rest)
    settle = DEFAULT_SETTLE_S if settle_s is None else float(settle_s)
    window = metrics_window(drive, on_track, settle,
                            ramp_is_flat=track_is_flat_over(track_obj, drive.ramp_m))
    # whole control periods, so that every pacing (virtual, lockstep processes) runs the same cycles
    period = float(config.runtime.period_s)
    duration = round(window["end_s"] / period) * period
    window["end_s"] = duration
    log_path = out_dir / "can.log"

    if bus == "virtual":
        if realtime:
            raise ValueError("--realtime needs separate processes (--interface udp_multicast, socketcan, ...)")
        from hil.truth import TruthRecorder  # noqa: PLC0415
        if process_faults and controller not in ACTIVE_CONTROLLERS:
            raise ValueError(f"{process_faults[0].text or process_faults[0].kind}: a passive run has no controller")
        restarts = [(f.start_s, f.end_s) for f in process_faults]
        truth = TruthRecorder(float(config.runtime.period_s))
        record, lockstep = _run_virtual(config, controller, track_obj, speed, duration, seed,
                                        channel, log_path, tap, vehicle_params, start_at_rest,
                                        lifetimes=controller_lifetimes(join_at_s, restarts), truth=truth)
        truth.save(out_dir / "truth.npz")
        restart_events = _restart_events(process_faults, lockstep["controller_events"])
        driver_timeouts = lockstep["driver_timeouts"]
        timing_kwargs = {"timing_basis": TIMING_BASIS_LOCKSTEP,
                         "cycle_lateness_s": lockstep["lateness_s"], "overruns": lockstep["overruns"]}
        (out_dir / "timing_wallclock.json").write_text(json.dumps(lockstep["wallclock"], indent=1), "utf-8")
    else:
        from hil.processes import run_separate_processes  # noqa: PLC0415
        if tap is not None:
            raise ValueError("the fault-injection tap works on the virtual bus only")
        record, processes = run_separate_processes(config, controller, track, speed, duration, seed,
                                                   bus=bus, channel=channel, realtime=realtime,
                                                   log_path=log_path, out_dir=out_dir,
                                                   faults=process_faults, vehicle=str(vehicle),
                                                   start_at_rest=start_at_rest, join_at_s=join_at_s,
                                                   trigger=trigger, bus_options=bus_options)
        timing_kwargs = {"timing_basis": TIMING_BASIS_PROCESSES if realtime else TIMING_BASIS_PROCESSES_LOCKSTEP}
        (out_dir / "timing_wallclock.json").write_text(json.dumps(processes.pop("wallclock"), indent=1), "utf-8")
        lockstep = {"processes": processes}
        restart_events = processes.get("kill_restart", [])
        driver_timeouts = processes["plant"].get("driver_timeouts", [])

    origin = 0.0
    if bus != "virtual" and realtime:
        # A wall-clock capture: its first STRUT_POS is cycle 0's sensor frame (at the sensor phase).
        first = first_sensor_time(log_path)
        origin = 0.0 if first is None else first - float(config.plant.sensor_phase_s)
    trace = read_bus_trace(log_path, origin)
    result = metrics_mod.run_metrics(record, trace, controller=controller, track=track,
                                     speed_kmh=speed, duration_s=on_track, seed=seed,
                                     settle_s=settle, window=window, **timing_kwargs)
    result["vehicle"] = vehicle_params.name
    result["simulated_s"] = round(duration, 9)
    result["bus"] = bus
    if tap is not None and hasattr(tap, "faults"):
        from hil.faults import fault_report  # noqa: PLC0415
        result["faults"] = fault_report(tap.faults, tap.status, run_end_s=duration)
    if process_faults:
        from hil.faults import kill_restart_report  # noqa: PLC0415
        result["faults"] = kill_restart_report(restart_events, trace.cmd_t, trace.status_t, trace.status_state,
                                               driver_timeouts, _plant_driver_hold_s())
    if lockstep.get("tap") is not None:
        result["tap"] = lockstep["tap"]
    if lockstep.get("processes") is not None:
        result["processes"] = lockstep["processes"]
    if join_at_s is not None:
        result["join_at_s"] = float(join_at_s)
    (out_dir / "metrics.json").write_text(json.dumps(result, indent=1, sort_keys=False) + "\n", "utf-8")
    if write_report:
        from hil.report import run_report  # noqa: PLC0415
        run_report(record, trace, result, out_dir / "report.png")
    return result


def _restart_events(faults, controller_events) -> list[dict]:
    """``hil.faults.kill_restart_report``'s events for kill-restarts carried out in-process:
    the cycle times at which the controller was dropped and a new one started."""
    kills = [t for what, t in controller_events if what == "killed"]
    starts = [t for what, t in controller_events if what == "started"]
    out = []
    for fault in sorted(faults, key=lambda f: f.start_s):
        event = {"fault": fault.text or fault.kind, "start_s": fault.start_s, "duration_s": fault.duration_s}
        killed = next((t for t in kills if t >= fault.start_s - 1e-9), None)
        if killed is not None:
            event["killed_at_s"] = round(killed, 6)
            restarted = next((t for t in starts if t >= fault.end_s - 1e-9), None)
            if restarted is not None:
                event["restarted_at_s"] = round(restarted, 6)
        out.append(event)
    return out


def controller_lifetimes(join_at_s: float | None = None, restarts=()) -> list[tuple[float, float]]:
    """[(start, end), ...]: when a controller instance runs (simulation s). ``join_at_s``: the
    first one starts while the vehicle already drives; ``restarts``: (killed, restarted) pairs,
    each ending one instance (no fail-safe frame, as a crash) and starting a fresh one."""
    start = 0.0 if join_at_s is None else float(join_at_s)
    if not (start >= 0.0 and math.isfinite(start)):
        raise ValueError(f"join time {join_at_s} must be a finite time >= 0 s")
    out = []
    for killed, restarted in sorted((float(k), float(r)) for k, r in restarts):
        if not (start < killed <= restarted):
            raise ValueError(f"a kill at {killed:g} s with its restart at {restarted:g} s must come after the "
                             f"controller's start at {start:g} s (--join-at, or the previous restart)")
        out.append((start, killed))
        start = restarted
    out.append((start, math.inf))
    return out


def _run_virtual(config, controller: str, track_obj, speed: float, duration: float, seed: int,
                 channel: str | None, log_path: Path, tap: Tap | None, vehicle, start_at_rest: bool = True, *,
                 lifetimes=((0.0, math.inf),), truth=None, on_cycle=None, learnt_state=None):
    """``lifetimes``: see ``controller_lifetimes`` (frames reach no controller outside them);
    ``learnt_state``: a ``firmware_py.learnt_state.LearntStateKeeper`` (synchronous) every
    controller instance starts from and writes to as the runtime does (a killed one leaves what
    its last periodic write left; the end of the drive is a clean stop with its final write);
    ``truth``: a ``hil.truth.TruthRecorder`` sampled every control period; ``on_cycle(t, core)``
    after every controller cycle (in-process probes of the controller, e.g. its estimates)."""
    from firmware_py.runtime import ControllerCore  # noqa: PLC0415
    from firmware_py.scheduler import FrameTrigger  # noqa: PLC0415
    from plant_sim.vehicle import VehiclePlant  # noqa: PLC0415

    period = float(config.runtime.period_s)
    active = controller in ACTIVE_CONTROLLERS
    # The vehicle's mode switch requests the controller under test (SUSP_MODE_REQ every 100 ms).
    mode = ControlMode.from_cli(controller) if active else ControlMode.SAFE
    plant = VehiclePlant(vehicle, track_obj, speed, seed, damper=plant_damper_for(controller),
                         record_hz=RECORD_HZ, mode_request=int(mode), fixed_current_A=fixed_current_of(controller),
                         start_at_rest=start_at_rest)
    core = trigger = None
    pending_lifetimes = list(lifetimes) if active else []
    alive_until = -math.inf
    controller_events: list[tuple[str, float]] = []
    counter = TapCounter(tap) if tap is not None else None

    channel = channel or f"hil-{os.getpid()}-{next(_channel_ids)}"
    plant_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    ctrl_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True) if active else None
    if ctrl_bus is not None and hasattr(tap, "controller_bus"):
        ctrl_bus = tap.controller_bus(ctrl_bus)  # a fault tap may make the controller's sends fail
    writer = can.Logger(str(log_path))
    to_ctrl, to_plant = _Delivery(), _Delivery()
    lateness: list[float] = []
    compute_s: list[float] = []
    n_steps = int(round(duration / period))

    def deliver_to_controller(t_now: float) -> None:
        if ctrl_bus is None:
            return
        for msg in _receive_all(ctrl_bus):
            for out in (counter(TO_CONTROLLER, msg, msg.timestamp) if counter else [msg]):
                to_ctrl.push(out)
        for msg in to_ctrl.pop_due(t_now):
            writer.on_message_received(_log_copy(msg, is_rx=True))
            if trigger is None:
                continue      # on the wire, but no controller runs to receive it
            t0 = time.perf_counter()
            cycles = trigger.feed_message(msg)
            if cycles:
                compute_s.append(time.perf_counter() - t0)
            send_cycles(cycles)

    def send_cycles(cycles) -> None:
        for t_cycle, frames in cycles:
            if on_cycle is not None:
                on_cycle(t_cycle, core)
            if learnt_state is not None:
                learnt_state.poll(t_cycle, core.control_law)
            lateness.append(0.0)
            for frame_id, data in frames:
                msg = _message(frame_id, data, t_cycle)
                try:
                    ctrl_bus.send(msg)
                except can.CanError as exc:  # as the runner does: a failed send is a bus fault
                    core.report_bus_error(t_cycle, f"send failed: {exc}")

    def deliver_to_plant(t_now: float) -> None:
        for msg in _receive_all(plant_bus):
            for out in (counter(TO_PLANT, msg, msg.timestamp) if counter else [msg]):
                to_plant.push(out)
        for msg in to_plant.pop_due(t_now):
            # Logged as delivered: a command the tap dropped or corrupted is on the log as the
            # plant saw it (the log is the wire after injection).
            writer.on_message_received(_log_copy(msg, is_rx=False))
            plant.on_frame(msg)

    try:
        for k in range(n_steps):
            t_cycle = k * period
            t_next = (k + 1) * period
            # sensor_frames advances the plant to this cycle's sampling instant itself
            if trigger is not None and t_cycle >= alive_until - 1e-9:
                core = trigger = None     # killed: no fail-safe frame, the drivers time out
                controller_events.append(("killed", t_cycle))
            if trigger is None and pending_lifetimes and t_cycle >= pending_lifetimes[0][0] - 1e-9:
                alive_until = pending_lifetimes.pop(0)[1]
                core = ControllerCore(config, mode=mode)
                if learnt_state is not None:
                    learnt_state.restore(core.control_law)
                trigger = FrameTrigger(core, period)
                controller_events.append(("started", t_cycle))
            for msg in plant.sensor_frames(t_cycle):
                msg.channel = LOG_CHANNEL
                plant_bus.send(msg)
                if not active:
                    writer.on_message_received(_log_copy(msg, is_rx=True))
            if truth is not None:
                truth.sample(plant)
            if active:
                deliver_to_controller(t_next)
                if trigger is not None:
                    t0 = time.perf_counter()
                    cycles = trigger.advance_to(t_next)
                    if cycles:
                        compute_s.append(time.perf_counter() - t0)
                    send_cycles(cycles)
                deliver_to_plant(t_next)
        plant.advance(n_steps * period)
        if learnt_state is not None and core is not None:
            learnt_state.close(core.control_law)
    finally:
        writer.stop()
        plant_bus.shutdown()
        if ctrl_bus is not None:
            ctrl_bus.shutdown()

    wall = {"note": "wall-clock time of the controller's cycle() in this process (lockstep: no "
                    "real-time schedule, these are computation figures only)",
            "cycles": len(compute_s)}
    if compute_s:
        arr = np.asarray(compute_s) * 1e3
        wall.update({"compute_ms_p50": float(np.percentile(arr, 50)), "compute_ms_p99": float(np.percentile(arr, 99)),
                     "compute_ms_max": float(arr.max())})
    return record_from_plant(plant, config), {
        "lateness_s": lateness, "overruns": 0, "wallclock": wall,
        "tap": counter.summary() if counter else None, "controller_events": controller_events,
        "driver_timeouts": list(plant.stats["driver_timeouts"])}


def record_from_plant(plant, config) -> RunRecord:
    """The plant's recorder in the harness's normalised form."""
    return record_from_recorder(plant.recorder, config)


def record_from_recorder(rec, config) -> RunRecord:
    """From ``plant_sim.vehicle.PlantRecorder`` (or anything with the same attributes)."""
    return RunRecord(
        t=np.asarray(rec.t, float), fs_hz=float(rec.sample_rate_hz),
        heave_acc=np.asarray(rec.heave_acc, float), pitch_acc=np.asarray(rec.pitch_acc, float),
        roll_acc=np.asarray(rec.roll_acc, float),
        sf_cg=np.asarray(rec.sf_cg, float), sf_seat=np.asarray(rec.sf_seat, float),
        tire_force_N=np.asarray(rec.tire_force, float), tire_static_N=np.asarray(rec.static_tire_load, float),
        strut_defl_m=np.asarray(rec.strut_defl, float),
        free_bump_m=np.asarray(rec.free_stroke_bump, float), free_rebound_m=np.asarray(rec.free_stroke_rebound, float),
        end_stop_contact=np.asarray(rec.end_stop_hit, bool), lift_off=np.asarray(rec.lift_off, bool),
        current_delivered_A=np.asarray(rec.current_delivered, float),
        seat_position_m=tuple(float(v) for v in config.vehicle.seat_position_m))

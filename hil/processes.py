"""Plant and controller as separate processes on a real bus (udp_multicast, socketcan or any
python-can interface both processes can open).

    python -m firmware_py run -i INTERFACE -c CHANNEL [-b ...] [--bus-kwargs ...] --mode M
        --trigger lockstep|clock|sensor --log DIR/controller.log
    python -m plant_sim run -i INTERFACE -c CHANNEL [-b ...] [--bus-kwargs ...] --track T ...
        --lockstep|--realtime --metrics-out DIR/plant.npz

Both get the same bus arguments (``firmware_py.bus.bus_argv``: the command line's over the
configuration's ``[bus]``), and so does this process's listener.

Across processes a frame's timestamp is the *receiver's* wall-clock time, so the two sides need
another common time base:

- lockstep (default): the cycle index. The plant sends each cycle's sensor set in a fixed order
  and waits for the DAMPER_CMD; the controller's lockstep trigger counts the sets and stamps
  frames and cycles with the simulation times the plant uses (contract and rules in
  ``firmware_py.lockstep``). The controller makes the same ControllerCore calls as in the
  in-process virtual harness, so for the same track and seed the DAMPER_CMD sequence is the same
  (tests/test_hil_processes.py). This process's listener counts the sets the same way and writes
  ``can.log`` in simulation time (comparable to a virtual run); the wall-clock round trip from
  each set's first frame to its DAMPER_CMD goes to ``timing_wallclock.json``.
- ``--realtime``: the wall clock. Plant paced by it, controller on its clock trigger (or, with
  ``trigger="sensor"``, on the complete sensor set with the clock deadline as fallback); ``can.log``
  holds this process's receive times; lateness and overruns come from SUSP_STATUS, the plant's
  own send lateness from its run statistics.

Start-up order (a ready handshake, so nothing is compiled or imported on the clock):

1. this process opens its listener (receive buffer enlarged like the controller's);
2. the controller starts with ``$NOTIFY_SOCKET`` pointing at a datagram socket here and says
   ``READY=1`` (sd_notify) once its bus, log and loop are set up; with ``--realtime`` this process
   also waits for the controller's first SUSP_STATUS on the bus (the frames really flow);
3. the plant starts, builds its tables, warms its numba kernels and caches on a throw-away copy,
   drains its bus and only then sends cycle 0 (lockstep) or starts its clock (real time).

Passive runs start no controller. The plant's recorder comes back as ``plant.npz`` with its run
statistics (command timeouts, send lateness, warm-up time).
"""
from __future__ import annotations

import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np

from firmware_py.codec import DAMPER_CMD, SUSP_STATUS, sent_frame_ids
from firmware_py.lockstep import SET_ORDER, SensorSetClock
from hil.record import RunRecord

DEFAULT_CHANNELS = {"udp_multicast": "239.74.163.2", "socketcan": "vcan0"}
PLANT_DAMPER = {"sky-cg": "semi-active", "sky-ra": "semi-active", "comfort-ra": "semi-active",
                "passive": "passive", "passive-ride": "passive-ride", "passive-handling": "passive-handling"}
MODE_REQ = {"sky-cg": "SKYHOOK_CG", "sky-ra": "SKYHOOK_RA", "comfort-ra": "COMFORT_RA"}
# What a real-time run's controller process may pace on (a lockstep run always follows the sets).
REALTIME_TRIGGERS = ("clock", "sensor")
# Generous: under qemu emulation (hil.vcan_vm) importing python-can and the controller takes tens
# of seconds; on an ordinary host it is about one.
READY_TIMEOUT_S = 180.0
SHUTDOWN_S = 30.0
# Wall seconds the lockstep plant waits for each DAMPER_CMD: above the controller's set timeout
# (firmware_py.lockstep.DEFAULT_SET_TIMEOUT_S) with room for an emulated guest.
LOCKSTEP_TIMEOUT_S = 5.0


class _Listener(can.Listener):
    """Logs every frame on the channel; the controller's frames are marked as transmissions.

    Lockstep: frames are restamped with their simulation time by the same set counting the
    controller does (``SensorSetClock``). The plant waits only for DAMPER_CMD, so the
    controller's SUSP_STATUS of cycle k may arrive after frames of set k + 1. A DAMPER_CMD gets
    the time of the cycle answering the last set closed (it first closes a set still open: the
    controller ran it on silence); the controller's other frames get its latest DAMPER_CMD's. The capture is
    written sorted by simulation time when the run ends. The wall-clock time from a set's first
    frame to its DAMPER_CMD is kept as the round trip.
    """

    def __init__(self, path: Path, controller_ids: frozenset[int], set_clock=None, *,
                 sensor_phase_s: float = 0.0):
        self.writer = can.Logger(str(path))
        self.controller_ids = controller_ids
        self.set_clock = set_clock
        self.count = 0
        self.lock = threading.Lock()
        self.first_status = threading.Event()
        self.round_trips_s: list[float] = []
        self._held: list[can.Message] = []
        self._set_started_wall: float | None = None
        self._cycle_time = 0.0          # of the controller's latest DAMPER_CMD
        self._first_sensor_wall: float | None = None
        self._sensor_phase_s = float(sensor_phase_s)

    def sim_time_s(self) -> float | None:
        """The plant's simulation time as this listener sees it (None before its first frame):
        lockstep, the sets counted; real time, the wall time since the first sensor frame."""
        with self.lock:
            if self.set_clock is not None:
                return self.set_clock.now_s if self.count else None
            if self._first_sensor_wall is None:
                return None
            return time.monotonic() - self._first_sensor_wall + self._sensor_phase_s

    def on_message_received(self, msg: can.Message) -> None:
        wall = time.monotonic()
        from_controller = msg.arbitration_id in self.controller_ids
        msg.is_rx = not from_controller
        with self.lock:
            if self.set_clock is None:
                if self._first_sensor_wall is None and msg.arbitration_id in SET_ORDER:
                    self._first_sensor_wall = wall
                self.writer.on_message_received(msg)
            else:
                self._restamp(msg, from_controller, wall)
                self._held.append(msg)
            self.count += 1
        if msg.arbitration_id == SUSP_STATUS:
            self.first_status.set()

    def _restamp(self, msg: can.Message, from_controller: bool, wall: float) -> None:
        clock = self.set_clock
        if from_controller:
            if msg.arbitration_id == DAMPER_CMD:
                clock.close_pending()
                self._cycle_time = clock.k * clock.period_s
                if self._set_started_wall is not None:
                    self.round_trips_s.append(wall - self._set_started_wall)
                    self._set_started_wall = None
            msg.timestamp = self._cycle_time
            return
        if msg.arbitration_id not in SET_ORDER:
            msg.timestamp = clock.now_s
            return
        if not clock.pending and self._set_started_wall is None:
            self._set_started_wall = wall
        msg.timestamp, _, _ = clock.accept(msg.arbitration_id)

    def stop(self) -> None:
        with self.lock:
            for msg in sorted(self._held, key=lambda m: m.timestamp):   # stable: send order kept
                self.writer.on_message_received(msg)
            self._held.clear()
            self.writer.stop()


def open_listener_bus(options: dict, receive_buffer_bytes: int) -> can.BusABC:
    """A receive-only view of the bus ``options`` (``firmware_py.bus.bus_options`` shape) with
    the same enlarged socket buffer as the controller."""
    from firmware_py.bus import BusSpec, open_bus, set_receive_buffer  # noqa: PLC0415
    kwargs = {k: v for k, v in options.items() if k not in ("interface", "channel", "bus_kwargs")}
    kwargs.update(options.get("bus_kwargs") or {})
    if options["interface"] == "udp_multicast":
        kwargs["receive_own_messages"] = False
    bus = open_bus(BusSpec(options["interface"], options.get("channel") or "", "hil run", kwargs))
    set_receive_buffer(bus, receive_buffer_bytes)
    return bus


class _ReadySocket:
    """A private sd_notify socket (abstract namespace): the controller's ``READY=1`` lands here."""

    def __init__(self):
        self.name = f"@susp-hil-{os.getpid()}-{secrets.token_hex(4)}"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self.sock.bind("\0" + self.name[1:])

    def wait_ready(self, process: subprocess.Popen, timeout_s: float) -> float:
        started = time.monotonic()
        while True:
            if process.poll() is not None:
                raise RuntimeError(f"controller process exited early ({process.returncode})")
            remaining = started + timeout_s - time.monotonic()
            if remaining <= 0:
                raise RuntimeError(f"controller not ready after {timeout_s:.0f} s")
            self.sock.settimeout(min(remaining, 0.5))
            try:
                payload = self.sock.recv(4096)
            except socket.timeout:
                continue
            if "READY=1" in payload.decode("utf-8", "replace").splitlines():
                return time.monotonic() - started

    def close(self) -> None:
        self.sock.close()


class _Controllers:
    """The controller process and, after a ``kill-restart`` fault, its successors. Each start is
    one ``python -m firmware_py run`` with its own log (``controller.log``, then
    ``controller.restart1.log``, ...) and waits for its ``READY=1``."""

    def __init__(self, command: list[str], out_dir: Path, plog, env: dict):
        self.command, self.out_dir, self.plog, self.env = command, out_dir, plog, env
        self.ready = _ReadySocket()
        self.process: subprocess.Popen | None = None
        self.starts = 0
        self.lock = threading.Lock()

    def start(self) -> float:
        """Starts the next controller; returns the wall seconds until it said READY=1."""
        log_name = "controller.log" if self.starts == 0 else f"controller.restart{self.starts}.log"
        cmd = [*self.command, "--log", str(self.out_dir / log_name)]
        with self.lock:
            self.plog.write("$ " + " ".join(cmd) + "\n")
            self.plog.flush()
            self.process = subprocess.Popen(cmd, stdout=self.plog, stderr=subprocess.STDOUT,
                                            env=dict(self.env, NOTIFY_SOCKET=self.ready.name))
            self.starts += 1
            process = self.process
        return self.ready.wait_ready(process, READY_TIMEOUT_S)

    def kill(self) -> None:
        """SIGKILL: no fail-safe frame, no clean-up, as a crash or the OOM killer would."""
        with self.lock:
            process = self.process
        if process is not None and process.poll() is None:
            process.kill()
            process.wait()

    def stop(self) -> int | None:
        """SIGTERM to the running controller (it sends its fail-safe frame and exits)."""
        with self.lock:
            process = self.process
        if process is None:
            return None
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=SHUTDOWN_S)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        return process.returncode

    def close(self) -> None:
        self.ready.close()


class _KillRestart(threading.Thread):
    """Carries out ``kill-restart`` faults on the plant's simulation time as the listener sees
    it: SIGKILL at the onset, a new controller process at the end (none without a duration).
    ``events`` holds what was done and when (simulation and wall time) for the fault report."""

    POLL_S = 0.002

    def __init__(self, faults, listener: _Listener, controllers: _Controllers, join_at_s: float | None = None):
        super().__init__(name="kill-restart", daemon=True)
        self.faults, self.listener, self.controllers = list(faults), listener, controllers
        self.join_at_s = join_at_s
        self.join_event: dict | None = None
        self.events: list[dict] = []
        self.error: str | None = None
        self._stop_event = threading.Event()

    def _wait_sim(self, t_s: float) -> float | None:
        while not self._stop_event.is_set():
            now = self.listener.sim_time_s()
            if now is not None and now >= t_s:
                return now
            self._stop_event.wait(self.POLL_S)
        return None

    def run(self) -> None:
        try:
            if self.join_at_s is not None:
                # The first controller joins a vehicle already driving (none ran before).
                started = self._wait_sim(self.join_at_s)
                if started is None:
                    return
                self.join_event = {"join_at_s": self.join_at_s, "started_at_s": round(started, 6)}
                self.join_event["ready_wall_s"] = round(self.controllers.start(), 3)
            for fault in sorted(self.faults, key=lambda f: f.start_s):
                event = {"fault": fault.text or fault.kind, "start_s": fault.start_s,
                         "duration_s": fault.duration_s}
                self.events.append(event)
                killed = self._wait_sim(fault.start_s)
                if killed is None:
                    return
                self.controllers.kill()
                event["killed_at_s"] = round(killed, 6)
                if fault.duration_s is None:
                    continue
                restarted = self._wait_sim(fault.end_s)
                if restarted is None:
                    return
                event["restarted_at_s"] = round(restarted, 6)
                event["restart_ready_wall_s"] = round(self.controllers.start(), 3)
        except Exception as exc:   # noqa: BLE001 - reported with the run, never a hung plant
            self.error = f"{type(exc).__name__}: {exc}"

    def stop(self) -> None:
        self._stop_event.set()
        self.join(timeout=READY_TIMEOUT_S)


def run_separate_processes(config, controller: str, track: str, speed_kmh: float, duration_s: float,
                           seed: int, *, bus: str, channel: str | None, realtime: bool,
                           log_path: Path, out_dir: Path, faults=(), vehicle: str = "nominal",
                           bus_options: dict | None = None,
                           start_at_rest: bool = True, join_at_s: float | None = None,
                           trigger: str = "clock") -> tuple[RunRecord, dict]:
    """One run; returns the plant's record and what the processes reported (``info``; its
    ``wallclock`` part holds the figures that differ from run to run). ``faults``: FaultSpecs of
    the kinds that act on processes (``kill-restart``); their events are ``info["kill_restart"]``.
    ``join_at_s``: the controller process is started only once the plant's simulation time has
    reached it (``info["join"]``: when it was started; its READY takes some wall time, during
    which the plant paces on without it). ``trigger``: the controller's in a ``realtime`` run
    (``clock`` or ``sensor``); a lockstep run always uses the lockstep trigger. ``bus_options``:
    the command line's other bus arguments (bitrate, fd, data_bitrate, timing, bus_kwargs),
    merged over the configuration's ``[bus]`` and given alike to the plant, the controller and
    this process's listener."""
    if trigger not in REALTIME_TRIGGERS:
        raise ValueError(f"trigger {trigger!r}: give one of {', '.join(REALTIME_TRIGGERS)}")
    from firmware_py.bus import bus_argv, forwarded_bus_options  # noqa: PLC0415
    channel = channel or DEFAULT_CHANNELS.get(bus)
    options = forwarded_bus_options(config, dict(bus_options or {}, interface=bus, channel=channel))
    bus_words = bus_argv(options)
    npz_path = out_dir / "plant.npz"
    config_args = ["--config", config.source] if config.source != "<defaults>" else []
    active = controller in MODE_REQ
    faults = list(faults)
    if faults and not active:
        raise ValueError(f"{faults[0].text or faults[0].kind}: a passive run has no controller process")
    if join_at_s is not None and not active:
        raise ValueError("--join-at: a passive run has no controller to start")
    if join_at_s is not None and any(f.start_s <= join_at_s for f in faults):
        raise ValueError("a kill-restart must come after the controller's join time")
    plant_cmd = [sys.executable, "-m", "plant_sim", "run", *bus_words,
                 "--track", track, "--speed-kmh", repr(speed_kmh), "--duration", repr(duration_s),
                 "--seed", str(seed), "--damper", PLANT_DAMPER[controller],
                 "--realtime" if realtime else "--lockstep", "--lockstep-timeout", repr(LOCKSTEP_TIMEOUT_S),
                 "--metrics-out", str(npz_path), "--vehicle", str(vehicle),
                 *([] if start_at_rest else ["--at-speed"])]
    if active:
        plant_cmd += ["--mode-req", MODE_REQ[controller]]
    ctrl_cmd = [sys.executable, "-m", "firmware_py", "run", *bus_words,
                "--mode", controller, "--trigger", trigger if realtime else "lockstep", "-q", *config_args]

    set_clock = None if realtime else SensorSetClock(config.runtime.period_s, config.plant.sensor_phase_s)
    listener_bus = open_listener_bus(options, config.bus.receive_buffer_bytes)
    listener = _Listener(log_path, sent_frame_ids(), set_clock, sensor_phase_s=config.plant.sensor_phase_s)
    notifier = can.Notifier(listener_bus, [listener], timeout=0.05)
    controllers = None
    kill_restart = None
    info: dict = {"bus": bus, "channel": channel, "pacing": "realtime" if realtime else "lockstep",
                  "trigger": trigger if realtime else "lockstep"}
    wall: dict = {"note": "wall-clock figures of this run (not reproducible; kept out of metrics.json)"}
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    plant_timeout = READY_TIMEOUT_S * (1 + len(faults) + (join_at_s is not None)) + (duration_s * 50.0 if not realtime else duration_s + 10.0)
    try:
        with open(out_dir / "processes.log", "w", encoding="utf-8") as plog:
            if active:
                controllers = _Controllers(ctrl_cmd, out_dir, plog, env)
                if join_at_s is None:
                    wall["controller_ready_s"] = round(controllers.start(), 3)
                    if realtime and not listener.first_status.wait(READY_TIMEOUT_S):
                        raise RuntimeError("no SUSP_STATUS from the controller on the bus")
            plog.write("$ " + " ".join(plant_cmd) + "\n")
            plog.flush()
            if faults or join_at_s is not None:
                kill_restart = _KillRestart(faults, listener, controllers, join_at_s)
                kill_restart.start()
            plant = subprocess.run(plant_cmd, stdout=plog, stderr=subprocess.STDOUT, env=env,
                                   timeout=plant_timeout, check=False)
            if plant.returncode != 0:
                raise RuntimeError(f"plant process failed ({plant.returncode}); see {out_dir / 'processes.log'}")
    finally:
        if kill_restart is not None:
            kill_restart.stop()
        if controllers is not None:
            info["controller_returncode"] = controllers.stop()
            info["controller_starts"] = controllers.starts
            controllers.close()
        time.sleep(0.2)   # the last frames reach the listener
        notifier.stop()
        listener.stop()
        listener_bus.shutdown()
    if kill_restart is not None:
        if kill_restart.error:
            raise RuntimeError(f"kill-restart failed: {kill_restart.error}")
        if faults:
            info["kill_restart"] = kill_restart.events
        if join_at_s is not None:
            if kill_restart.join_event is None:
                raise RuntimeError(f"the run ended before the controller's join at {join_at_s:g} s")
            info["join"] = kill_restart.join_event
    info["frames_logged"] = listener.count
    if set_clock is not None:
        info["lockstep_sets"] = {"complete": set_clock.sets_complete, "incomplete": set_clock.sets_incomplete,
                                 "resyncs": set_clock.resyncs}
        if listener.round_trips_s:
            rt = np.asarray(listener.round_trips_s) * 1e3
            wall["set_to_command_round_trip_ms"] = {"p50": float(np.percentile(rt, 50)), "p99": float(np.percentile(rt, 99)),
                                     "max": float(rt.max()), "sets": int(rt.size)}
    record, plant_stats = record_from_npz(npz_path, config)
    wall["plant_warm_up_s"] = plant_stats.pop("warm_up_s", None)
    info["plant"] = plant_stats
    info["wallclock"] = wall
    return record, info


def record_from_npz(path: Path, config) -> tuple[RunRecord, dict]:
    """The plant's recorder saved by ``plant_sim run --metrics-out`` (PlantRecorder.to_npz) and
    the run statistics stored with it."""
    from plant_sim import dynamics  # noqa: PLC0415
    from plant_sim.vehicle import PlantRecorder  # noqa: PLC0415
    from hil.harness import record_from_recorder  # noqa: PLC0415
    with np.load(path) as data:
        fs = float(data["sample_rate_hz"])
        rec = PlantRecorder(1, fs, data["static_tire_load"], data["free_stroke_bump"], data["free_stroke_rebound"])
        columns = np.column_stack([data[name] for name in dynamics.REC_NAMES])
        stats = json.loads(str(data["run_stats"])) if "run_stats" in data.files else {}
    buffer = rec.reserve(columns.shape[0])
    buffer[: columns.shape[0]] = columns
    rec.rows = columns.shape[0]
    return record_from_recorder(rec, config), stats

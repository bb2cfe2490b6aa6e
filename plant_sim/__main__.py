"""``python -m plant_sim tracks | modes | calibrate | run | damper-dyno``.

The plant is the vehicle as built: ``--vehicle nominal | mismatch | FILE.toml`` (plant_sim/data,
plant_sim/params.py); it reads nothing of the controller. Exit codes: 0 done, 2 bad input (one
line on stderr naming the fix)."""
from __future__ import annotations

import argparse
import json
import math
import socket
import sys
import time
from pathlib import Path

from plant_sim import codec
from plant_sim.params import DEFAULT_VEHICLE, PRESETS, load_vehicle

CYCLE_S = 0.01
DISTRIBUTION = "susp-controller"
SIM_MODULES = ("numba", "llvmlite", "scipy", "matplotlib", "tqdm")
DAMPER_CMD = codec.frame_id("DAMPER_CMD")
# The socket buffer the plant asks for: the controller's commands must not be dropped while it
# integrates (4 MiB, as the controller's own bus).
RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024


def _cmd_tracks(args) -> int:
    from plant_sim.tracks import TRACKS, make_track  # noqa: PLC0415
    rows = []
    for name, spec in TRACKS.items():
        track = make_track(name, 0)
        rows.append({"name": name, "default_speed_kmh": round(spec.default_speed_kmh, 3),
                     "length_m": spec.length_m,
                     "default_duration_s": round(track.default_duration_s(), 2), "description": spec.description})
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        for r in rows:
            print(f"{r['name']:<16} {r['default_speed_kmh']:>7.2f} km/h {r['default_duration_s']:>7.1f} s  {r['description']}")
    return 0


def _cmd_modes(args) -> int:
    from plant_sim.modes import natural_frequencies  # noqa: PLC0415
    freqs = natural_frequencies(load_vehicle(args.vehicle))
    if args.json:
        print(json.dumps(freqs, indent=2))
    else:
        for key in ("heave_hz", "pitch_hz", "roll_hz"):
            print(f"{key[:-3]:<10} {freqs[key]:.4f} Hz")
        print("wheel hop  " + ", ".join(f"{f:.3f}" for f in freqs["wheel_hop_hz"]) + " Hz")
    return 0


def _cmd_calibrate(args) -> int:
    from plant_sim.calibrate import calibrate  # noqa: PLC0415
    print(json.dumps(calibrate(load_vehicle(args.vehicle)), indent=2))
    return 0


def _cmd_damper_dyno(args) -> int:
    from plant_sim.damper import load_plant_damper  # noqa: PLC0415
    from plant_sim.dyno import run_dyno  # noqa: PLC0415
    written = run_dyno(load_plant_damper(args.damper), args.out)
    print(f"wrote {written['csv']} ({written['strokes']} strokes, {written['rows']} rows) and {written['plot']}")
    return 0


# linux/socket.h and linux/in.h (not every Python exposes them)
SO_RCVBUFFORCE = 33
IP_MULTICAST_ALL = 49


def _bus_socket(bus):
    sock = getattr(bus, "socket", None)
    if isinstance(sock, socket.socket):
        return sock
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    return sock if isinstance(sock, socket.socket) else None


def set_receive_buffer(bus, size_bytes: int) -> None:
    """On the bus's socket when it has one (socketcan, udp_multicast): SO_RCVBUFFORCE, else
    SO_RCVBUF (capped by the system); a multicast socket hears its own group only (two HIL runs
    on different groups of one host must not hear each other)."""
    sock = _bus_socket(bus)
    if sock is None:
        return
    if sock.family == socket.AF_INET:
        try:
            sock.setsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL, 0)
        except OSError:
            print("plant: cannot restrict the multicast socket to its own group", file=sys.stderr)
    for option in (SO_RCVBUFFORCE, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, size_bytes)
            return
        except OSError:
            continue


class BusUnavailable(RuntimeError):
    """The bus cannot be opened as given (exit 3, one line)."""


def _open_bus(args, receive_buffer_bytes: int):
    """The bus from python-can's own arguments (``can.cli``); without ``--interface``, python-can's
    configuration (can.rc, CAN_INTERFACE, ~/.canrc) names it."""
    import argparse  # noqa: PLC0415
    import can.cli  # noqa: PLC0415
    extra = {"receive_own_messages": False} if getattr(args, "interface", None) == "udp_multicast" else {}
    try:
        bus = can.cli.create_bus_from_namespace(args, **extra)
    except argparse.ArgumentError as wrapped:
        exc = wrapped.__cause__ or wrapped
        where = f"{getattr(args, 'interface', '(python-can configuration)')}:{getattr(args, 'channel', '(default channel)')}"
        raise BusUnavailable(f"cannot open CAN bus {where}: {' '.join(str(exc).split())}: check "
                             "-i/--interface, -c/--channel and --bus-kwargs (is the interface up?)") from exc
    set_receive_buffer(bus, receive_buffer_bytes)
    return bus


def _warm_up(plant) -> float:
    """Compiles (or loads from numba's cache) every kernel the run uses and fills the encoder's
    and decoder's caches, on a throw-away copy, so none of it happens after the clock starts.
    Returns the wall seconds it took."""
    import copy  # noqa: PLC0415
    import can  # noqa: PLC0415
    started = time.monotonic()
    scratch = copy.deepcopy(plant)
    for k in range(3):
        scratch.sensor_frames(k * CYCLE_S)
    frame_id, data = codec.VehicleEncoder().encode("DAMPER_CMD", {f"Current_{c}": 1.0 for c in ("FL", "FR", "RL", "RR")})
    scratch.on_frame(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False), t_s=3 * CYCLE_S)
    scratch.advance(5 * CYCLE_S)
    return time.monotonic() - started


def _drain(bus) -> int:
    drained = 0
    while bus.recv(timeout=0.0) is not None:
        drained += 1
    return drained


def _cmd_run(args) -> int:
    from plant_sim.tracks import make_track  # noqa: PLC0415
    from plant_sim.vehicle import VehiclePlant  # noqa: PLC0415
    vehicle = load_vehicle(args.vehicle)
    track = make_track(args.track, args.seed, args.speed_kmh)
    plant = VehiclePlant(vehicle, track, track.speed_kmh, args.seed, damper=args.damper,
                         mode_request=codec.mode_request_value(args.mode_req),
                         start_at_rest=not args.at_speed)
    duration = args.duration if args.duration is not None else (
        plant.drive.track_reached_s + track.default_duration_s())
    n_cycles = int(math.floor(duration / CYCLE_S + 1e-9))
    warm_s = _warm_up(plant)
    bus = _open_bus(args, RECEIVE_BUFFER_BYTES)
    try:
        stale = _drain(bus)   # e.g. a clock-driven controller's commands sent before we started
        if args.realtime:
            stats = _run_realtime(plant, bus, n_cycles)
        else:
            stats = _run_lockstep(plant, bus, n_cycles, args.lockstep_timeout)
        plant.advance(n_cycles * CYCLE_S)
    finally:
        bus.shutdown()
    stats.update(cycles=n_cycles, warm_up_s=round(warm_s, 3), stale_frames_drained=stale,
                 damper_cmd_accepted=plant.stats["damper_cmd_accepted"],
                 damper_cmd_discarded=plant.stats["damper_cmd_discarded"],
                 sensor_frames_sent=plant.stats["frames_sent"],
                 driver_timeouts=plant.stats["driver_timeouts"])
    print("plant: " + json.dumps(stats), flush=True)
    if args.metrics_out:
        plant.recorder.to_npz(args.metrics_out, damper_cmd_accepted=plant.stats["damper_cmd_accepted"],
                              damper_cmd_discarded=plant.stats["damper_cmd_discarded"],
                              run_stats=json.dumps(stats))
    return 0


def _run_lockstep(plant, bus, n_cycles: int, timeout_s: float) -> dict:
    """The lockstep contract of ``firmware_py.lockstep``: per cycle k, send the sensor set (in
    ``sensor_frames`` order), then wait (up to timeout_s of wall time) for the controller's
    DAMPER_CMD. It acts from the simulation time ``(k + 1) P``, the cycle time the controller's
    lockstep trigger gives it (as in the in-process virtual harness). A cycle without an answer
    keeps the previous command (the drivers' hold, then de-energise) and is counted.

    After one unanswered cycle the controller is taken as gone (killed, restarting): the plant
    then waits only one period per cycle, so it runs on at about real time, as a vehicle would,
    until commands come back. A command that arrives after its cycle's wait is applied when it is
    found, before the next set is sent, so a late answer cannot shift every later one by a cycle."""
    timeouts = late = 0
    silent = False
    silent_cycles = 0
    for k in range(n_cycles):
        while (msg := bus.recv(timeout=0.0)) is not None:
            if msg.arbitration_id == DAMPER_CMD:
                plant.on_frame(msg, t_s=k * CYCLE_S)
                late += 1
                silent = False
        for msg in plant.sensor_frames(k * CYCLE_S):
            bus.send(msg)
        silent_cycles += silent
        deadline = time.monotonic() + (CYCLE_S if silent else timeout_s)
        while True:
            remaining = deadline - time.monotonic()
            msg = bus.recv(timeout=remaining) if remaining > 0.0 else None
            if msg is None:
                timeouts += 1
                silent = True
                break
            if msg.arbitration_id == DAMPER_CMD:
                plant.on_frame(msg, t_s=(k + 1) * CYCLE_S)
                silent = False
                break
    return {"pacing": "lockstep", "command_timeouts": timeouts, "late_commands": late,
            "cycles_paced_without_controller": silent_cycles}


def _run_realtime(plant, bus, n_cycles: int) -> dict:
    """Paced by the wall clock: simulation time = wall time since start; commands act from the
    simulation time they were received at. Returns how late the sensor sets left."""
    phase = plant.vehicle.sensors.sensor_phase_s
    lateness = []
    start = time.monotonic()
    for k in range(n_cycles):
        due = start + k * CYCLE_S + phase
        while True:
            now = time.monotonic()
            if now >= due:
                break
            msg = bus.recv(timeout=due - now)
            if msg is not None and msg.arbitration_id == DAMPER_CMD:
                plant.on_frame(msg, t_s=max(time.monotonic() - start, plant.time_s))
        lateness.append(time.monotonic() - due)
        for msg in plant.sensor_frames(k * CYCLE_S):
            bus.send(msg)
    late = sorted(lateness)
    return {"pacing": "realtime",
            "send_lateness_ms_p50": round(late[len(late) // 2] * 1e3, 3) if late else 0.0,
            "send_lateness_ms_p99": round(late[int(0.99 * (len(late) - 1))] * 1e3, 3) if late else 0.0,
            "send_lateness_ms_max": round(late[-1] * 1e3, 3) if late else 0.0,
            "cycles_late_over_one_period": sum(1 for x in lateness if x >= CYCLE_S)}


def _add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    import can.cli  # noqa: PLC0415
    can.cli.add_bus_arguments(parser, group_title="CAN bus (python-can's arguments; default: python-can's configuration)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m plant_sim", description=__doc__)
    sub = parser.add_subparsers(dest="verb", required=True)
    p = sub.add_parser("tracks", help="list the test tracks")
    p.add_argument("--json", action="store_true", help="print JSON")
    vehicle_help = f"the vehicle as built: {' | '.join(PRESETS)} or a TOML file (default {DEFAULT_VEHICLE})"
    p = sub.add_parser("modes", help="undamped natural frequencies of the linearised plant")
    p.add_argument("--vehicle", default=DEFAULT_VEHICLE, help=vehicle_help)
    p.add_argument("--json", action="store_true", help="print JSON")
    p = sub.add_parser("calibrate", help="fit spring, tire and inertias to the reference frequencies")
    p.add_argument("--vehicle", default=DEFAULT_VEHICLE, help=vehicle_help)
    p = sub.add_parser("run", help="the plant as its own process on a CAN bus")
    p.add_argument("--vehicle", default=DEFAULT_VEHICLE, help=vehicle_help)
    _add_bus_arguments(p)
    p.add_argument("--track", required=True, help="track name (python -m plant_sim tracks)")
    p.add_argument("--speed-kmh", type=float, help="default: the track's speed")
    p.add_argument("--duration", type=float, help="simulated seconds from rest (default: the run-up "
                   "plus the track's duration)")
    p.add_argument("--at-speed", action="store_true",
                   help="start at speed on the track's start instead of at rest before it")
    p.add_argument("--seed", type=int, default=0, help="random seed of the track and the sensor noise")
    p.add_argument("--damper", default="semi-active",
                   choices=("semi-active", "passive", "passive-ride", "passive-handling"),
                   help="semi-active: driven by DAMPER_CMD (default); passive*: fixed characteristics")
    p.add_argument("--mode-req", default="SKYHOOK_RA", choices=codec.mode_request_names(),
                   help="the mode the plant's SUSP_MODE_REQ asks for (default SKYHOOK_RA)")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--lockstep", action="store_true", help="one step per DAMPER_CMD (default)")
    pace.add_argument("--realtime", action="store_true", help="paced by the wall clock")
    p.add_argument("--lockstep-timeout", type=float, default=2.0,
                   help="wall seconds to wait for each DAMPER_CMD (longer than the controller's "
                        "set timeout, firmware_py.lockstep.DEFAULT_SET_TIMEOUT_S)")
    p.add_argument("--metrics-out", help="write the recorder as .npz")
    p = sub.add_parser("damper-dyno", help="measure the plant's damper like a test bench: CSV + plot")
    p.add_argument("--out", required=True, type=Path, help="directory for damper_dyno.csv and .png")
    p.add_argument("--damper", default=None, help="plant damper TOML (default: plant_sim/data/damper.toml)")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--version"]:
        # the plant imports nothing of the controller: the version comes from the distribution
        from importlib.metadata import version  # noqa: PLC0415
        print(f"susp-plant {version(DISTRIBUTION)}")
        return 0
    args = build_parser().parse_args(argv)
    handlers = {"tracks": _cmd_tracks, "modes": _cmd_modes, "calibrate": _cmd_calibrate, "run": _cmd_run,
                "damper-dyno": _cmd_damper_dyno}
    try:
        return handlers[args.verb](args)
    except ImportError as exc:     # the plant's integrator needs the [sim] extra
        if (exc.name or "").split(".")[0] not in SIM_MODULES:
            raise
        print(f"error: 'plant_sim {args.verb}' needs the [sim] extra: pip install '{DISTRIBUTION}[sim]'",
              file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except BusUnavailable as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())

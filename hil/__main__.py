"""``python -m hil VERB ...``: each verb is a thin layer over a library function.

    run       one closed-loop (or passive) run -> metrics.json, can.log, report.png
              (hil.harness.run_closed_loop)
    compare   the reference's 12 cases for every controller, side by side with [T] tables 5-11
              (hil.compare.run_comparison)
    demo      the short comparison of the README (hil.compare.run_demo)
    bound     the clairvoyant semi-active optimum on one case -> metrics.json, bound.json
              (hil.bound.run_bound)
    vcan-vm   the qemu VM with a real Linux vcan stack (hil.vcan_vm)
    bench     timing benchmark of the controller cycle (hil.bench)
    sweep     a parameter grid x tracks x speeds x seeds -> sweep.csv, sweep.md, plots
              (hil.sweep.run_sweep)
    join      controllers joining a driving vehicle against one that ran all along, scored
              against the plant's truth (hil.join)
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

CONTROLLERS = ("passive", "passive-ride", "passive-handling", "sky-cg", "sky-ra", "comfort-ra")
BUSES = ("virtual", "udp_multicast", "socketcan")

# Verbs implemented in modules other helpers own: imported only when asked for, so a missing
# module is a clear message and not a traceback at every start.
DELEGATED = {
    "vcan-vm": ("hil.vcan_vm", "start/stop/run inside the vcan qemu VM"),
    "bench": ("hil.bench", "benchmark the controller cycle"),
    "sweep": ("hil.sweep", "a parameter grid x tracks x speeds x seeds on a process pool or Dask"),
    "join": ("hil.join", "join while driving: joined/restarted controllers vs the uninterrupted one"),
}


def _controller_spec(text: str) -> str:
    from hil.harness import check_controller  # noqa: PLC0415
    try:
        return check_controller(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _current_list(text: str) -> tuple[float, ...]:
    if text.strip().lower() == "none":
        return ()
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give currents in A separated by commas, e.g. 0,1,2, "
                                         "or none") from None


def _run_parser(sub) -> None:
    p = sub.add_parser("run", help="one run: metrics.json, can.log, report.png")
    p.add_argument("--controller", required=True, type=_controller_spec, metavar="CONTROLLER",
                   help=f"{', '.join(CONTROLLERS)}, or fixed:CURRENT_A (the plant's damper held at "
                        "that current, e.g. fixed:1.2)")
    p.add_argument("--track", required=True, help="track name (python -m plant_sim tracks)")
    p.add_argument("--speed-kmh", type=float, default=None, help="default: the track's speed")
    p.add_argument("--duration", type=float, default=None,
                   help="seconds on the track, after the run-up from rest; default: the track's")
    p.add_argument("--vehicle", default="nominal",
                   help="the plant's vehicle as built: nominal | mismatch | a TOML file (plant_sim/params.py)")
    p.add_argument("--seed", type=int, default=1, help="random seed of the track and the sensor noise (same seed, same run)")
    from firmware_py.bus import add_bus_arguments  # noqa: PLC0415
    add_bus_arguments(p, defaults_from="virtual: plant and controller in this process, lockstep; "
                      "any other interface: plant and controller as separate processes, both given "
                      "these arguments over the configuration's [bus]; channel default: a private "
                      "virtual channel, the udp_multicast default group, vcan0 for socketcan")
    p.add_argument("--bus", choices=BUSES, default=None, dest="deprecated_bus",
                   help="deprecated spelling of --interface")
    p.add_argument("--realtime", action="store_true",
                   help="separate processes only: controller on a wall-clock trigger (--trigger), "
                        "plant in real time (default: lockstep on frames)")
    p.add_argument("--trigger", choices=("clock", "sensor"), default=None,
                   help="with --realtime: the controller process's cycle trigger, clock (its own "
                        "100 Hz grid, the default) or sensor (on the complete sensor set, the clock "
                        "deadline as fallback)")
    p.add_argument("--settle", type=float, default=None, help="settling time excluded from the metrics [s]")
    p.add_argument("--fault", action="append", default=[], metavar="KIND@T[+DURATION]",
                   help="inject a fault (repeatable): between plant and controller on the virtual "
                        "bus; kill-restart@T+D kills the controller at T and starts a new one at "
                        "T+D (the process on udp_multicast/socketcan, the in-process controller "
                        "on the virtual bus); an unknown KIND lists the known ones")
    p.add_argument("--join-at", type=float, default=None, metavar="T",
                   help="start the controller only at T s of simulation time, while the vehicle "
                        "already drives (before it no controller runs)")
    p.add_argument("--config", default=None, help="TOML merged over the defaults")
    p.add_argument("--out", required=True, type=Path, help="output directory")


def _case_list(text: str) -> list[str]:
    from hil.compare import CASE_BY_KEY  # noqa: PLC0415
    keys = [k.strip() for k in text.split(",") if k.strip()]
    unknown = [k for k in keys if k not in CASE_BY_KEY]
    if unknown or not keys:
        named = ", ".join(unknown) if unknown else repr(text)
        raise argparse.ArgumentTypeError(f"unknown case {named}: one of {', '.join(CASE_BY_KEY)}")
    return keys


def _compare_parser(sub) -> None:
    p = sub.add_parser("compare", help="the reference's 12 cases, every controller, vs [T] tables 5-11")
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument("--quick", action="store_true", help="shorter runs (a smoke test, not the comparison)")
    p.add_argument("--fixed-currents", type=_current_list, default=None, metavar="A,A,...|none",
                   help="the fixed settings swept for the best-fixed baseline (default 0, 0.25, ... 2 A; "
                        "none: no sweep)")
    p.add_argument("--no-robustness", action="store_true",
                   help="skip the robustness column (every controller again on the mismatch vehicle)")
    p.add_argument("--bound", action="store_true",
                   help="add the clairvoyant bound of every case (hil bound; needs casadi, minutes per case) "
                        "and the gap every controller closes")
    p.add_argument("--duration", type=float, default=None,
                   help="seconds on the track for every run (default: each track's full length)")
    p.add_argument("--cases", type=_case_list, default=None, metavar="CASE,CASE,...",
                   help="a subset of the cases, e.g. iso-rough@10,bump-sym@8 (default: all twelve)")
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: CPU count)")
    p.add_argument("--scheduler", default=None,
                   help="'local' (a Dask LocalCluster) or tcp://HOST:PORT (a Dask scheduler; the "
                        "workers write --out, so give an absolute path they share); default: a process pool")
    p.add_argument("--seed", type=int, default=1, help="random seed of the track and the sensor noise (same seed, same run)")
    p.add_argument("--config", default=None, help="TOML merged over the defaults")


def _demo_parser(sub) -> None:
    p = sub.add_parser("demo", help="passive, sky-cg, sky-ra, comfort-ra and the best fixed setting on iso-rough 10 km/h and washboard-asym")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output directory (default out/demo)")
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: CPU count)")
    p.add_argument("--seed", type=int, default=1, help="random seed of the track and the sensor noise (same seed, same run)")
    p.add_argument("--config", default=None, help="TOML merged over the defaults")


def _bound_parser(sub) -> None:
    p = sub.add_parser("bound", help="the clairvoyant semi-active optimum (CasADi/IPOPT) replayed in the plant")
    p.add_argument("--track", required=True, help="track name (python -m plant_sim tracks)")
    p.add_argument("--speed-kmh", type=float, default=None, help="default: the track's speed")
    p.add_argument("--duration", type=float, default=None, help="seconds; default: the track's")
    p.add_argument("--seed", type=int, default=1, help="random seed of the track and the sensor noise (same seed, same run)")
    p.add_argument("--window", type=float, default=None, help="receding-horizon window [s] (default 2)")
    p.add_argument("--commit", type=float, default=None, help="part of each window kept [s] (default 1.5)")
    p.add_argument("--initial-current", type=float, default=None, help="solver start guess [A] (default mid-range)")
    p.add_argument("--settle", type=float, default=None, help="settling time excluded from the metrics [s]")
    p.add_argument("--vehicle", default="nominal", help="plant_sim vehicle preset or TOML (default nominal)")
    p.add_argument("--config", default=None, help="TOML merged over the defaults")
    p.add_argument("--out", required=True, type=Path, help="output directory")


def build_parser() -> argparse.ArgumentParser:
    from firmware_py.bus import BusArgumentParser  # noqa: PLC0415
    parser = BusArgumentParser(prog="python -m hil", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    _run_parser(sub)
    _compare_parser(sub)
    _demo_parser(sub)
    _bound_parser(sub)
    for verb, (_, text) in DELEGATED.items():
        sub.add_parser(verb, help=text, add_help=False)
    return parser


def _delegate(verb: str, argv: list[str]) -> int:
    module_name = DELEGATED[verb][0]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name != module_name:
            raise
        print(f"error: 'hil {verb}' needs {module_name}, which is not installed in this checkout",
              file=sys.stderr)
        return 2
    return int(module.main(argv) or 0)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    from firmware_py.extras import report_missing_extra, version_line  # noqa: PLC0415
    if argv[:1] == ["--version"]:
        print(version_line("susp-hil"))
        return 0
    try:
        return _dispatch(argv)
    except ImportError as exc:     # the plant and the harness need the [sim] extra
        return report_missing_extra(f"'hil {argv[0]}'" if argv else "'hil'", exc)


def _dispatch(argv: list[str]) -> int:
    if argv and argv[0] in DELEGATED:
        return _delegate(argv[0], argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.verb is None:
        parser.print_help()
        return 2

    from firmware_py.config import ConfigError, load_config  # noqa: PLC0415  (keeps --help fast)
    try:
        config = load_config(args.config)
        if getattr(args, "vehicle", None) is not None:
            from plant_sim.params import load_vehicle  # noqa: PLC0415
            load_vehicle(args.vehicle)     # a bad vehicle is refused before any run starts
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    if args.verb == "run":
        from firmware_py.bus import BusOpenError, bus_options  # noqa: PLC0415
        from hil.harness import run_closed_loop  # noqa: PLC0415
        if args.deprecated_bus is not None:
            print("warning: --bus is deprecated: give --interface (-i) instead", file=sys.stderr)
            if args.interface is None:
                args.interface = args.deprecated_bus
        args.interface = args.interface or "virtual"
        options = bus_options(args)
        interface, channel = options.pop("interface"), options.pop("channel", None)
        if interface == "virtual" and options:
            print(f"warning: {', '.join('--' + k.replace('_', '-') for k in options)}: the in-process "
                  "virtual run has no adapter to give them to (ignored)", file=sys.stderr)
        from plant_sim.tracks import TRACKS  # noqa: PLC0415
        if args.track not in TRACKS:
            print(f"error: unknown track {args.track!r}: give --track one of {', '.join(TRACKS)} "
                  "(python -m plant_sim tracks lists them)", file=sys.stderr)
            return 2
        tap, process_faults = None, []
        if args.trigger is not None and not args.realtime:
            print(f"error: --trigger {args.trigger} paces the controller on the wall clock: add "
                  "--realtime (a lockstep run follows the plant's frames)", file=sys.stderr)
            return 2
        if args.join_at is not None and not (args.join_at > 0.0 and args.join_at < float("inf")):
            print(f"error: --join-at {args.join_at:g}: give a simulation time > 0 s", file=sys.stderr)
            return 2
        if args.fault:
            from hil.faults import (FaultInjector, FaultSpecError, parse_fault,  # noqa: PLC0415
                                    process_faults as for_processes)
            try:
                if interface == "virtual":
                    specs = [parse_fault(text) for text in args.fault]
                    process_faults = [f for f in specs if f.kind == "kill-restart"]
                    frame_faults = [f for f in specs if f.kind != "kill-restart"]
                    tap = FaultInjector(frame_faults, seed=args.seed) if frame_faults else None
                else:
                    process_faults = for_processes(args.fault)
            except FaultSpecError as exc:
                print(f"error: {exc}", file=sys.stderr)
                return 2
        if args.join_at is not None or process_faults:
            from hil.harness import ACTIVE_CONTROLLERS, controller_lifetimes  # noqa: PLC0415
            try:
                if args.controller not in ACTIVE_CONTROLLERS:
                    raise ValueError(f"--controller {args.controller} runs no controller to join or restart")
                controller_lifetimes(args.join_at, [(f.start_s, f.end_s) for f in process_faults])
            except ValueError as exc:
                print(f"error: {exc}", file=sys.stderr)
                return 2
        try:
            metrics = run_closed_loop(config, args.controller, args.track, args.speed_kmh, args.duration,
                                      args.seed, bus=interface, channel=channel,
                                      realtime=args.realtime, settle_s=args.settle, out_dir=args.out,
                                      tap=tap, process_faults=process_faults, vehicle=args.vehicle,
                                      join_at_s=args.join_at, trigger=args.trigger or "clock",
                                      bus_options=options)
        except BusOpenError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 3
        except OSError as exc:
            return _bus_or_io_error(exc, interface, channel)
        print(json.dumps(_headline(metrics), indent=1))
        truth = ", truth.npz" if interface == "virtual" else ""
        print(f"wrote {args.out}/metrics.json, can.log, report.png{truth}")
        return 0
    if args.verb == "compare":
        from hil.compare import run_comparison  # noqa: PLC0415
        from hil.compare import FIXED_SWEEP_A  # noqa: PLC0415
        fixed = FIXED_SWEEP_A if args.fixed_currents is None else args.fixed_currents
        for current in fixed:
            try:
                _controller_spec(f"fixed:{current:g}")
            except argparse.ArgumentTypeError as exc:
                print(f"error: --fixed-currents: {exc}", file=sys.stderr)
                return 2
        if args.bound:
            try:
                import casadi  # noqa: F401, PLC0415
            except ModuleNotFoundError:
                print("error: 'hil compare --bound' needs casadi: pip install 'susp-controller[sim]'", file=sys.stderr)
                return 2
            if not fixed:
                print("error: --bound needs the fixed sweep (the gap is to the best fixed setting): "
                      "drop --fixed-currents none", file=sys.stderr)
                return 2
        from firmware_py.executor import SchedulerAddressError, check_scheduler  # noqa: PLC0415
        try:
            check_scheduler(args.scheduler)
        except SchedulerAddressError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        result = run_comparison(config, args.out, quick=args.quick, jobs=args.jobs,
                                seed=args.seed, fixed_currents=fixed,
                                robustness=not args.no_robustness, scheduler=args.scheduler,
                                cases=args.cases, bound=args.bound, duration_s=args.duration)
        print((args.out / "compare.md").read_text("utf-8"))
        return 0 if result["complete"] else 1
    if args.verb == "demo":
        from hil.compare import run_demo  # noqa: PLC0415
        result = run_demo(config, args.out, jobs=args.jobs, seed=args.seed)
        print(result["table"])
        return 0
    if args.verb == "bound":
        return _bound(config, args)
    parser.error(f"unknown verb {args.verb}")
    return 2


def _bus_or_io_error(exc: OSError, interface: str, channel: str | None) -> int:
    """One line for what the run could not open: its output directory or its bus (exit 3)."""
    if exc.filename is not None:
        print(f"error: {exc.filename}: {exc.strerror or exc}: give --out a writable directory",
              file=sys.stderr)
    else:
        print(f"error: cannot open CAN bus {interface}:{channel or '(default channel)'}: {exc}: "
              "check -i/--interface and -c/--channel (is the interface up?)", file=sys.stderr)
    return 3


def _bound(config, args) -> int:
    try:
        import casadi  # noqa: F401, PLC0415
    except ModuleNotFoundError:
        print("error: 'hil bound' needs casadi: pip install 'susp-controller[sim]'", file=sys.stderr)
        return 2
    from hil.bound import DEFAULT_COMMIT_S, DEFAULT_WINDOW_S, BoundError, run_bound  # noqa: PLC0415
    try:
        bound = run_bound(config, args.track, args.speed_kmh, args.seed, args.out, duration_s=args.duration,
                          window_s=DEFAULT_WINDOW_S if args.window is None else args.window,
                          commit_s=DEFAULT_COMMIT_S if args.commit is None else args.commit,
                          initial_current_A=args.initial_current, settle_s=args.settle, vehicle=args.vehicle,
                          progress=lambda w: print(f"window at {w['start_s']:g} s: {w['status']}, "
                                                   f"{w['iterations']} iterations", file=sys.stderr))
    except (BoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({k: bound[k] for k in ("cost", "plant", "model_error")}, indent=1))
    print(f"wrote {args.out}/metrics.json, bound.json, commands.csv")
    return 0


def _headline(m: dict) -> dict:
    keys = ("controller", "track", "speed_kmh", "heave_rms", "pitch_rms", "roll_rms", "aw_seat",
            "dtl_rms_max_kN", "lift_off", "rattlespace_max_pct", "end_stop_hits")
    return {k: m[k] for k in keys if k in m}


if __name__ == "__main__":
    sys.exit(main())

"""``python -m firmware_py service print|install``: the controller as a systemd service.

The unit template ships with the package (``firmware_py/data/susp-controller.service``). Rendering
fills it from the validated configuration: the configuration path, the Python interpreter that
has this package installed, the CAN log path, ``WatchdogSec``, ``LimitRTPRIO`` (from
``runtime.realtime_priority``), ``CPUAffinity`` (from ``runtime.cpu_affinity``) and, for
socketcan, a dependency on the CAN network device. The service always rotates its log
(``--log-rotate-bytes`` when the configuration sets no rotation) and locks its memory
(``--lock-memory`` with ``LimitMEMLOCK=infinity``), and keeps its health in
``/run/susp-controller/status.json`` (``monitor --status-file``).

Real-time defaults of the service: when the configuration asks for no priority
(``runtime.realtime_priority = 0``) the unit still runs the controller under SCHED_FIFO
``SERVICE_REALTIME_PRIORITY`` (49: just below the threaded interrupt handlers, FIFO 50 on a
PREEMPT_RT kernel, that deliver the CAN frames the loop waits for), set by systemd
(``CPUSchedulingPolicy=fifo``); when it pins no core (``runtime.cpu_affinity = []``) the unit
pins it to the last CPU of the machine that renders the unit (render on the target), away from
core 0 and its housekeeping. Values in the configuration win over these defaults.

The service's cycle trigger is ``SERVICE_TRIGGER``, ``clock`` (the fixed 10 ms grid);
``service print|install --trigger sensor`` renders a unit whose cycle starts on the complete
sensor set instead (the tracked clock deadline as its fallback). The sensor trigger cuts the
age of the command tenfold (``hil bench``), but that is a trade, not a gain in every respect
(docs/results/trigger.md): a few per cent less heave on a rough road, a few per cent more
dynamic tire load at wheel hop. So it is not the default.

A service on a ``virtual`` or ``udp_multicast`` bus talks to no vehicle: ``install`` refuses it
(exit 2, naming ``[bus]``), ``print`` warns. ``install`` writes the unit into a unit
directory (keeping the previous one as ``<unit>.previous`` for a roll-back); enabling and starting
stay explicit ``systemctl`` steps, printed at the end.
"""
from __future__ import annotations

import argparse
import os
import re
import shlex
import sys
from importlib import resources
from pathlib import Path
from typing import Sequence

from firmware_py.config import ConfigError, load_config

UNIT_NAME = "susp-controller.service"
DEFAULT_UNIT_DIR = "/etc/systemd/system"
DEFAULT_CONFIG_PATH = "/etc/susp-controller/config.toml"
DEFAULT_LOG_PATH = "/var/log/susp-controller/can.log"
# RuntimeDirectory= of the unit: a tmpfs, writable when the log disk is full.
STATUS_FILE_PATH = "/run/susp-controller/status.json"
# StateDirectory= of the unit: survives restarts and reboots (the learnt state, estimator.state_file).
LEARNT_STATE_PATH = "/var/lib/susp-controller/learnt-state.json"
# 1 s: a hundred 10 ms cycles; the loop watchdog withholds pings after ten missed cycles, so a
# stalled loop is restarted within about a second while scheduling noise never trips it.
DEFAULT_WATCHDOG_S = 1.0
# The service always logs, so it always rotates: when the configuration sets no rotation
# (logging.rotate_max_bytes = 0), the unit rotates at 64 MiB. With rotate_count files kept
# (default 10, gzip ~5:1 on candump text) the log directory stays below ~200 MiB.
DEFAULT_SERVICE_ROTATE_BYTES = 64 << 20
# SCHED_FIFO priority of the service when runtime.realtime_priority is 0 (see the docstring)
SERVICE_REALTIME_PRIORITY = 49
# --trigger of the service (see the docstring); what `service print|install --trigger` may set
SERVICE_TRIGGER = "clock"
SERVICE_TRIGGERS = ("clock", "sensor")
# buses that reach no vehicle: a service on them is a configuration mistake
NON_VEHICLE_INTERFACES = ("virtual", "udp_multicast")
PLACEHOLDER = re.compile(r"@[A-Z_]+@")


def unit_template() -> str:
    return resources.files("firmware_py.data").joinpath(UNIT_NAME).read_text("utf-8")


def _systemd_quote(word: str) -> str:
    # systemd splits ExecStart like a shell (quotes, backslashes); shlex quoting is compatible
    # for paths. A '%' is a systemd specifier and must be doubled; '$' would expand variables.
    return shlex.quote(word).replace("%", "%%").replace("$", "$$")


def _device_unit(channel: str) -> str:
    # systemd names network devices sys-subsystem-net-devices-<ifname>.device ('-' escaped)
    escaped = channel.replace("-", "\\x2d")
    return f"sys-subsystem-net-devices-{escaped}.device"


def default_service_cpu() -> int:
    """The core the service is pinned to when the configuration pins none: the last usable CPU."""
    return max(os.sched_getaffinity(0))


def service_bus(config):
    """The bus the service will open: the configuration's ``[bus]``, or python-can's
    configuration on this machine when ``[bus] interface = ""`` (render on the target). None when
    neither names an interface."""
    from firmware_py.bus import resolve_bus_spec  # noqa: PLC0415
    try:
        return resolve_bus_spec(config)
    except ConfigError:
        return None


def bus_warning(config) -> str | None:
    """Why the configured bus cannot serve a vehicle, or None when it can."""
    spec = service_bus(config)
    fix = 'set [bus] interface = "socketcan" and channel = "can0" (or your adapter) in the configuration'
    if spec is None:
        return f"[bus] names no CAN interface and python-can's configuration gives none: {fix}"
    if spec.interface not in NON_VEHICLE_INTERFACES:
        return None
    return (f"[bus] interface = {spec.interface!r} (channel {spec.channel!r}, from {spec.source}) "
            f"reaches no vehicle: {fix}")


def _realtime_lines(config, service_cpu: int | None) -> tuple[str, str]:
    """(LimitRTPRIO value and scheduling lines, CPUAffinity line) for the unit."""
    priority = config.runtime.realtime_priority
    if priority > 0:
        rt = (f"LimitRTPRIO={priority}\n# runtime.realtime_priority = {priority}: the runner asks for "
              f"SCHED_FIFO {priority} itself")
    else:
        priority = SERVICE_REALTIME_PRIORITY
        rt = (f"LimitRTPRIO={priority}\n# runtime.realtime_priority = 0: the service default, "
              f"SCHED_FIFO {priority}, set by systemd\nCPUSchedulingPolicy=fifo\n"
              f"CPUSchedulingPriority={priority}")
    cpus = config.runtime.cpu_affinity
    if cpus:
        cpu_line = f"CPUAffinity={' '.join(str(c) for c in cpus)}"
    else:
        core = default_service_cpu() if service_cpu is None else service_cpu
        cpu_line = (f"# runtime.cpu_affinity = []: the service default, the last CPU of this machine\n"
                    f"CPUAffinity={core}")
    return rt, cpu_line


def render_unit(config, *, config_path: str | os.PathLike, log_path: str | os.PathLike = DEFAULT_LOG_PATH,
                python: str | None = None, watchdog_s: float = DEFAULT_WATCHDOG_S,
                user: str | None = None, listen_only: bool = False,
                extra_args: Sequence[str] = (), service_cpu: int | None = None,
                trigger: str = SERVICE_TRIGGER) -> str:
    """The unit text for ``config`` (a validated ``Config``) loaded from ``config_path``;
    ``trigger``: the runner's ``--trigger`` (one of SERVICE_TRIGGERS)."""
    if trigger not in SERVICE_TRIGGERS:
        raise ValueError(f"trigger {trigger!r}: give one of {', '.join(SERVICE_TRIGGERS)}")
    if watchdog_s < 20 * config.runtime.period_s:
        raise ConfigError("--watchdog-sec", watchdog_s,
                          f"must be at least 20 control periods ({20 * config.runtime.period_s:g} s)")
    bus = service_bus(config)
    interface, channel = (bus.interface, bus.channel) if bus is not None else ("(none)", "")
    if interface == "socketcan" and channel:
        device = _device_unit(channel)
        bus_lines = f"After={device}\nBindsTo={device}"
    else:
        bus_lines = f"# bus {interface}:{channel} has no device unit to wait for"
    realtime_lines, cpu_line = _realtime_lines(config, service_cpu)
    user_lines = (f"User={user}" if user else
                  "# No fixed account: a transient system user owns the log directory\nDynamicUser=yes")
    args = ["--trigger", trigger, *extra_args] + (["--listen-only"] if listen_only else [])
    from firmware_py.bus import PYTHON_CAN_CONFIGURATION  # noqa: PLC0415 - as service_bus
    if bus is not None and bus.source == PYTHON_CAN_CONFIGURATION:
        # the service may not see the can.rc the unit was rendered from (a DynamicUser has no
        # home directory): the unit names the bus it was checked against
        args = ["--interface", bus.interface, "--channel", bus.channel, *args]
    if config.logging.rotate_max_bytes == 0:
        args += ["--log-rotate-bytes", str(DEFAULT_SERVICE_ROTATE_BYTES)]
    # LimitMEMLOCK=infinity in the unit lets the runner lock its memory (mlockall).
    args += ["--lock-memory", "--status-file", STATUS_FILE_PATH]
    if not config.estimator.state_file:
        args += ["--state-file", LEARNT_STATE_PATH]
    fields = {
        "CHANNEL": f"{interface}:{channel}",
        "BUS_DEPENDENCY_LINES": bus_lines,
        "PYTHON": _systemd_quote(python or sys.executable),
        "CONFIG": _systemd_quote(str(Path(config_path).absolute())),
        "LOG": _systemd_quote(str(Path(log_path).absolute())),
        "EXTRA_ARGS": "".join(" " + _systemd_quote(a) for a in args),
        "WATCHDOG_SEC": f"{watchdog_s:g}s",
        "REALTIME_LINES": realtime_lines,
        "CPU_AFFINITY_LINE": cpu_line,
        "USER_LINES": user_lines,
    }
    text = PLACEHOLDER.sub(lambda m: fields[m.group(0)[1:-1]], unit_template())
    return text


def install_unit(text: str, unit_dir: str | os.PathLike = DEFAULT_UNIT_DIR,
                 name: str = UNIT_NAME) -> tuple[Path, Path | None]:
    """Write the unit atomically; a different existing unit is kept as ``<name>.previous``.
    Returns (unit path, previous path or None)."""
    directory = Path(unit_dir)
    directory.mkdir(parents=True, exist_ok=True)
    target = directory / name
    previous = None
    if target.exists() and target.read_text("utf-8") != text:
        previous = directory / (name + ".previous")
        previous.write_text(target.read_text("utf-8"), "utf-8")
    partial = directory / (name + ".part")
    partial.write_text(text, "utf-8")
    os.chmod(partial, 0o644)
    os.replace(partial, target)
    return target, previous


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m firmware_py service",
                                     description="Print or install the controller's systemd unit.")
    parser.add_argument("action", choices=("print", "install"))
    parser.add_argument("--config", default=None,
                        help=f"configuration file the service will load (default {DEFAULT_CONFIG_PATH})")
    parser.add_argument("--unit-dir", default=DEFAULT_UNIT_DIR,
                        help=f"where install writes the unit (default {DEFAULT_UNIT_DIR})")
    parser.add_argument("--log", default=DEFAULT_LOG_PATH, help=f"CAN log of the service (default {DEFAULT_LOG_PATH})")
    parser.add_argument("--watchdog-sec", type=float, default=DEFAULT_WATCHDOG_S,
                        help=f"systemd WatchdogSec (default {DEFAULT_WATCHDOG_S:g})")
    parser.add_argument("--user", default=None, help="run as this account (default: DynamicUser)")
    parser.add_argument("--python", default=None, help="interpreter (default: this one)")
    parser.add_argument("--trigger", choices=SERVICE_TRIGGERS, default=SERVICE_TRIGGER,
                        help=f"the controller's cycle trigger (default {SERVICE_TRIGGER}: the fixed 10 ms "
                             "grid; sensor: on the complete sensor set, the clock deadline as fallback)")
    parser.add_argument("--listen-only", action="store_true",
                        help="shadow deployment: the service receives and computes but never sends")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(list(sys.argv[1:] if argv is None else argv))
    config_path = Path(args.config or DEFAULT_CONFIG_PATH)
    if config_path.is_file():
        config = load_config(config_path)
    elif args.action == "install":
        raise ConfigError(str(config_path), "<file>",
                          "does not exist: install refuses a unit that points to no configuration")
    else:
        print(f"# note: {config_path} does not exist; rendered from the shipped defaults",
              file=sys.stderr)
        config = load_config(None)
    warning = bus_warning(config)
    if warning is not None and args.action == "install":
        print(f"error: install refuses a service that drives no vehicle: {warning}", file=sys.stderr)
        return 2
    if warning is not None:
        print(f"# warning: {warning}", file=sys.stderr)
    text = render_unit(config, config_path=config_path, log_path=args.log, python=args.python,
                       watchdog_s=args.watchdog_sec, user=args.user, listen_only=args.listen_only,
                       trigger=args.trigger)
    if args.action == "print":
        sys.stdout.write(text)
        return 0
    target, previous = install_unit(text, args.unit_dir)
    print(f"installed {target}")
    if previous is not None:
        print(f"previous unit kept as {previous}")
    print("next: systemctl daemon-reload && systemctl enable --now " + UNIT_NAME)
    return 0

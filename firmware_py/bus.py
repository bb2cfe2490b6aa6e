"""Opening the CAN bus, sizing its socket receive buffer, reading the kernel's drop counters.

The bus arguments are python-can's own (``can.cli.add_bus_arguments``): ``-i/--interface`` (any
``can.VALID_INTERFACES``: socketcan, pcan, kvaser, vector, slcan, gs_usb, virtual,
udp_multicast, ...), ``-c/--channel``, ``-b/--bitrate``, ``--fd``, ``--data-bitrate``,
``--timing`` and ``--bus-kwargs NAME=VALUE ...``; the bus is opened by
``can.cli.create_bus_from_namespace``. Where each value comes from:

1. the command line, key by key,
2. the TOML ``[bus]`` table (``interface``, ``channel``, ``bitrate``, ``fd``, ``data_bitrate`` and
   the ``[bus.kwargs]`` table passed to the bus class),
3. when neither names an interface (``interface = ""``, the shipped default): python-can's own
   configuration, ``can.util.load_config(context="susp-controller")`` (``can.rc``, the
   ``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_BITRATE`` environment, the ``[susp-controller]`` or
   ``[default]`` section of ``~/.canrc`` / ``/etc/can.conf``); its values then stand over the
   TOML's, the command line's over both.

Drops: python-can's socketcan reader expects exactly one control message (the timestamp) per
frame, so SO_RXQ_OVFL (the per-socket drop counter as ancillary data) cannot be enabled without
breaking its ``recv``. What can be read instead: the interface statistics in
``/sys/class/net/CH/statistics`` (rx_dropped, rx_over_errors, rx_fifo_errors: drops in the
driver/kernel queue) for socketcan, and the system-wide UDP ``RcvbufErrors`` of
``/proc/net/snmp`` for udp_multicast. Frames lost anywhere on the way (including a full socket
buffer) show up end to end as E2E counter gaps (``lost``) per frame ID.
"""
from __future__ import annotations

import argparse
import logging
import socket
from dataclasses import dataclass, field
from pathlib import Path

import can
import can.cli
import can.util

from firmware_py.schema import ConfigError

log = logging.getLogger("firmware_py.bus")

# linux/asm-generic/socket.h; not exported by Python's socket module
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
SOCKET_INTERFACES = ("socketcan", "udp_multicast")
SYSFS_DROP_COUNTERS = ("rx_dropped", "rx_over_errors", "rx_fifo_errors")
# the section of a can.rc / ~/.canrc that python-can's load_config reads for this program
PYTHON_CAN_CONTEXT = "susp-controller"
PYTHON_CAN_CONFIGURATION = "python-can configuration"   # a BusSpec source: can.rc or CAN_* variables
# the namespace attributes can.cli.add_bus_arguments defines (without --filter)
BUS_ARGUMENTS = ("interface", "channel", "bitrate", "fd", "data_bitrate", "timing", "bus_kwargs")
NO_INTERFACE_FIX = ('give -i/--interface (e.g. -i socketcan -c can0, -i pcan -c PCAN_USBBUS1), '
                    'set [bus] interface in the configuration, or configure python-can '
                    '(CAN_INTERFACE, or a [susp-controller] section in ~/.canrc)')


class BusOpenError(RuntimeError):
    """The bus cannot be opened as configured (one line, for the user)."""


@dataclass(frozen=True)
class BusSpec:
    interface: str
    channel: str
    source: str                         # where interface/channel came from
    kwargs: dict = field(default_factory=dict)

    def describe(self) -> str:
        return f"{self.interface}:{self.channel or '(default channel)'} (from {self.source})"


# ------------------------------------------------------------------------------------------------
# the command line
# ------------------------------------------------------------------------------------------------
class BusArgumentParser(argparse.ArgumentParser):
    """An ArgumentParser whose error about a bus argument also says how to give it (python-can's
    own message names only the word it could not parse)."""

    HINTS = {"--bus-kwargs": "give NAME=VALUE words, e.g. --bus-kwargs receive_own_messages=True serial=1234"}

    def error(self, message: str):
        for flag, hint in self.HINTS.items():
            if f"argument {flag}" in message:
                message = f"{message}: {hint}"
        super().error(message)


def add_bus_arguments(parser: argparse.ArgumentParser, *, defaults_from: str = "[bus] of the configuration") -> None:
    """python-can's bus arguments on ``parser``; every one of them reads as None when not given
    (python-can leaves them out of the namespace)."""
    can.cli.add_bus_arguments(parser, group_title=f"CAN bus (python-can's arguments; default: {defaults_from})")
    parser.set_defaults(**{name: None for name in BUS_ARGUMENTS})


def bus_options(args) -> dict:
    """The bus arguments the command line gave (namespace attributes that are not None)."""
    return {name: getattr(args, name) for name in BUS_ARGUMENTS if getattr(args, name, None) is not None}


def bus_argv(options: dict) -> list[str]:
    """The command-line words that give a child process the same bus (``bus_options`` keys)."""
    argv: list[str] = []
    if options.get("interface"):
        argv += ["--interface", str(options["interface"])]
    if options.get("channel") not in (None, ""):
        argv += ["--channel", str(options["channel"])]
    if options.get("bitrate"):
        argv += ["--bitrate", str(int(options["bitrate"]))]
    if options.get("fd"):
        argv.append("--fd")
    if options.get("data_bitrate"):
        argv += ["--data-bitrate", str(int(options["data_bitrate"]))]
    if options.get("timing") is not None:
        argv += ["--timing", *_timing_words(options["timing"])]
    if options.get("bus_kwargs"):
        argv += ["--bus-kwargs", *(f"{k}={v}" for k, v in options["bus_kwargs"].items())]
    return argv


def _timing_words(timing) -> list[str]:
    if isinstance(timing, can.BitTimingFd):
        names = ("f_clock", "nom_brp", "nom_tseg1", "nom_tseg2", "nom_sjw",
                 "data_brp", "data_tseg1", "data_tseg2", "data_sjw")
    else:
        names = ("f_clock", "brp", "tseg1", "tseg2", "sjw", "nof_samples")
    return [f"{name}={getattr(timing, name)}" for name in names]


# ------------------------------------------------------------------------------------------------
# where the bus comes from
# ------------------------------------------------------------------------------------------------
def resolve_bus_spec(config, interface: str | None = None, channel: str | None = None,
                     **options) -> BusSpec:
    """Where the bus comes from (see the module doc). ``options``: the command line's other bus
    arguments (``bitrate``, ``fd``, ``data_bitrate``, ``timing``, ``bus_kwargs``). An interface
    python-can does not know, or none at all, is a ConfigError (a usage error, exit 2), not a bus
    that fails to open."""
    spec = _resolve_bus_spec(config, interface, channel, options)
    if spec.interface not in can.VALID_INTERFACES:
        raise ConfigError("bus.interface", spec.interface,
                          f"unknown CAN interface (from {spec.source}): give one of "
                          f"{', '.join(sorted(can.VALID_INTERFACES))}")
    return spec


def bus_spec_from_args(config, args) -> BusSpec:
    """``resolve_bus_spec`` for a namespace parsed with ``add_bus_arguments``."""
    options = bus_options(args)
    return resolve_bus_spec(config, options.pop("interface", None), options.pop("channel", None), **options)


def toml_bus_options(bus_cfg) -> dict:
    """The TOML ``[bus]`` as bus arguments (unset values left out)."""
    out: dict = {"bitrate": bus_cfg.bitrate}
    if bus_cfg.fd:
        out["fd"] = True
    if bus_cfg.data_bitrate:
        out["data_bitrate"] = bus_cfg.data_bitrate
    out.update(bus_cfg.kwargs)
    return out


def forwarded_bus_options(config, options: dict) -> dict:
    """The bus arguments (``bus_options`` shape) that give another process the bus this one
    resolves from the TOML ``[bus]`` and the command line's ``options``: ``bus_argv`` of them
    opens the same bus in the plant and the controller processes of a HIL run."""
    bus_cfg = config.bus
    out: dict = {"bitrate": bus_cfg.bitrate}
    if bus_cfg.fd:
        out["fd"] = True
    if bus_cfg.data_bitrate:
        out["data_bitrate"] = bus_cfg.data_bitrate
    out.update({k: v for k, v in options.items() if k != "bus_kwargs" and v is not None})
    out["bus_kwargs"] = {**bus_cfg.kwargs, **(options.get("bus_kwargs") or {})}
    return out


def _command_line_options(options: dict) -> dict:
    out = {k: v for k, v in options.items() if k != "bus_kwargs" and v is not None}
    out.update(options.get("bus_kwargs") or {})
    return out


def _resolve_bus_spec(config, interface: str | None, channel: str | None, options: dict) -> BusSpec:
    bus_cfg = config.bus
    kwargs = toml_bus_options(bus_cfg)
    cli = _command_line_options(options)
    if interface is not None:
        return BusSpec(interface, channel or bus_cfg.channel, "command line", {**kwargs, **cli})
    if bus_cfg.interface:
        return BusSpec(bus_cfg.interface, channel or bus_cfg.channel, "configuration file", {**kwargs, **cli})
    try:
        pc = can.util.load_config(context=PYTHON_CAN_CONTEXT)
    except (can.CanError, ValueError, TypeError, OSError) as exc:
        # load_config rejects an interface it does not know with a CanError that quotes it,
        # 'Unknown interface type "None"' when nothing names one
        if str(exc).endswith('"None"'):
            raise ConfigError("bus.interface", "", f"no CAN interface given: {NO_INTERFACE_FIX}") from None
        raise ConfigError("bus.interface", "", f"python-can configuration (can.rc, CAN_* environment) is "
                          f"unusable: {exc}: fix it, or {NO_INTERFACE_FIX}") from None
    extra = {k: v for k, v in pc.items() if k not in ("interface", "channel") and v is not None}
    chan = channel or pc.get("channel") or bus_cfg.channel
    return BusSpec(str(pc["interface"]), str(chan), PYTHON_CAN_CONFIGURATION, {**kwargs, **extra, **cli})


STANDARD_ID_MASK = 0x7FF


def receive_filters(frame_ids) -> list[dict]:
    """python-can acceptance filters that pass exactly these standard data-frame IDs.

    Given to ``can.Bus`` as ``can_filters``: socketcan installs them in the kernel
    (CAN_RAW_FILTER), so unrelated frames of a busy vehicle bus never reach Python; adapters
    with hardware filters apply them there; python-can filters in software on the rest
    (virtual, udp_multicast). Error frames do not pass through socketcan's ID filters (they have
    their own error mask), so bus-error supervision sees them on socketcan.
    """
    return [{"can_id": frame_id, "can_mask": STANDARD_ID_MASK, "extended": False}
            for frame_id in sorted(frame_ids)]


def with_receive_filters(spec: BusSpec, filters: list[dict] | None) -> BusSpec:
    """The same bus with ``can_filters`` (None: every frame, python-can's default)."""
    kwargs = {k: v for k, v in spec.kwargs.items() if k != "can_filters"}
    if filters is not None:
        kwargs["can_filters"] = filters
    return BusSpec(spec.interface, spec.channel, spec.source, kwargs)


def open_bus(spec: BusSpec, **kwargs) -> can.BusABC:
    """Opens the bus through python-can's ``create_bus_from_namespace`` (as its own tools do) or
    raises BusOpenError with one readable line."""
    options = dict(spec.kwargs)
    options.update(kwargs)
    namespace = argparse.Namespace(interface=spec.interface, bus_kwargs=options)
    if spec.channel:
        namespace.channel = spec.channel
    try:
        return can.cli.create_bus_from_namespace(namespace)
    except argparse.ArgumentError as wrapped:   # python-can's wrapper around what the bus raised
        exc = wrapped.__cause__ or wrapped
        hint = "check -i/--interface, -c/--channel and --bus-kwargs (is the adapter connected, its driver installed?)"
        if spec.interface == "udp_multicast" and "msgpack" in str(exc):
            from firmware_py.extras import needs_extra  # noqa: PLC0415
            hint = needs_extra("udp_multicast", "udp")
        raise BusOpenError(f"cannot open CAN bus {spec.describe()}: {_one_line(exc)}: {hint}") from exc


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 300 else text[:297] + "..."


def bus_socket(bus: can.BusABC) -> socket.socket | None:
    """The OS socket behind a socketcan or udp_multicast bus, else None."""
    sock = getattr(bus, "socket", None)
    if isinstance(sock, socket.socket):
        return sock
    multicast = getattr(bus, "_multicast", None)
    sock = getattr(multicast, "_socket", None)
    return sock if isinstance(sock, socket.socket) else None


# linux/in.h: with the default IP_MULTICAST_ALL=1 a socket bound to the wildcard address (as
# python-can's udp_multicast is) receives every group joined on the host at that port, so two
# concurrent HIL runs on different groups would hear each other.
IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)


def _own_multicast_group_only(sock: socket.socket) -> None:
    try:
        if sock.family == socket.AF_INET:
            sock.setsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL, 0)
    except OSError as exc:
        log.warning("cannot restrict the multicast socket to its own group: %s", exc)


def set_receive_buffer(bus: can.BusABC, nbytes: int) -> tuple[int | None, str | None]:
    """Asks for ``nbytes`` of receive buffer: SO_RCVBUFFORCE (beyond rmem_max, needs
    CAP_NET_ADMIN), then SO_RCVBUF (capped by net.core.rmem_max). Returns (granted bytes as the
    kernel reports them, warning or None). A udp_multicast socket is also restricted to its own
    group."""
    sock = bus_socket(bus)
    if sock is None:
        return None, None
    if sock.family in (socket.AF_INET, socket.AF_INET6):
        _own_multicast_group_only(sock)
    if nbytes <= 0:
        return None, None
    warning = None
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, nbytes)
    except OSError:
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, nbytes)
        except OSError as exc:
            warning = f"receive buffer of {nbytes} bytes not set: {exc}"
    # Linux doubles the value for bookkeeping overhead and reports the doubled size.
    granted = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    if warning is None and granted < nbytes:
        warning = (f"receive buffer limited to {granted} bytes (asked {nbytes}): SO_RCVBUFFORCE "
                   f"not permitted; raise net.core.rmem_max or grant CAP_NET_ADMIN")
    if warning:
        log.warning(warning)
    return granted, warning


def read_drop_counters(interface: str, channel: str) -> dict[str, int] | None:
    """Kernel drop counters that apply to this bus, or None where none exist (virtual)."""
    if interface == "socketcan":
        base = Path("/sys/class/net") / channel / "statistics"
        counters = {}
        for name in SYSFS_DROP_COUNTERS:
            try:
                counters[name] = int((base / name).read_text().strip())
            except (OSError, ValueError):
                continue
        return counters or None
    if interface == "udp_multicast":
        try:
            lines = Path("/proc/net/snmp").read_text().splitlines()
        except OSError:
            return None
        udp = [line.split()[1:] for line in lines if line.startswith("Udp:")]
        if len(udp) >= 2 and "RcvbufErrors" in udp[0]:
            return {"udp_rcvbuf_errors_systemwide": int(udp[1][udp[0].index("RcvbufErrors")])}
    return None


def drop_delta(before: dict | None, after: dict | None) -> dict[str, int] | None:
    if before is None or after is None:
        return None
    return {k: after[k] - before.get(k, 0) for k in after}

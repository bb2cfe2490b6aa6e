"""Opening the CAN bus, sizing its socket receive buffer, reading the kernel's drop counters.

Where the bus comes from (per key, first that names it wins):
1. the command line (``--interface``, ``--channel``),
2. python-can's own configuration (``can.rc`` / ``~/.canrc``, ``CAN_INTERFACE``, ``CAN_CHANNEL``,
   ``CAN_CONFIG``), only when ``bus.use_python_can_config`` is true and ``--interface`` is not given,
3. our TOML (``bus.interface``, ``bus.channel``, ``bus.bitrate``).

Drops: python-can's socketcan reader expects exactly one control message (the timestamp) per
frame, so SO_RXQ_OVFL (the per-socket drop counter as ancillary data) cannot be enabled without
breaking its ``recv``. What can be read instead: the interface statistics in
``/sys/class/net/CH/statistics`` (rx_dropped, rx_over_errors, rx_fifo_errors: drops in the
driver/kernel queue) for socketcan, and the system-wide UDP ``RcvbufErrors`` of
``/proc/net/snmp`` for udp_multicast. Frames lost anywhere on the way (including a full socket
buffer) show up end to end as E2E counter gaps (``lost``) per frame ID.
"""
from __future__ import annotations

import logging
import socket
from dataclasses import dataclass, field
from pathlib import Path

import can

from firmware_py.schema import ConfigError

log = logging.getLogger("firmware_py.bus")

# linux/asm-generic/socket.h; not exported by Python's socket module
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
SOCKET_INTERFACES = ("socketcan", "udp_multicast")
SYSFS_DROP_COUNTERS = ("rx_dropped", "rx_over_errors", "rx_fifo_errors")


class BusOpenError(RuntimeError):
    """The bus cannot be opened as configured (one line, for the user)."""


@dataclass(frozen=True)
class BusSpec:
    interface: str
    channel: str
    source: str                         # where interface/channel came from
    kwargs: dict = field(default_factory=dict)

    def describe(self) -> str:
        return f"{self.interface}:{self.channel} (from {self.source})"


def resolve_bus_spec(config, interface: str | None = None, channel: str | None = None) -> BusSpec:
    """Where the bus comes from (see the module doc); an interface python-can does not know is
    a ConfigError (a usage error, exit 2), not a bus that fails to open."""
    spec = _resolve_bus_spec(config, interface, channel)
    if spec.interface not in can.VALID_INTERFACES:
        raise ConfigError("bus.interface", spec.interface,
                          f"unknown CAN interface (from {spec.source}): give one of "
                          f"{', '.join(sorted(can.VALID_INTERFACES))}")
    return spec


def _resolve_bus_spec(config, interface: str | None, channel: str | None) -> BusSpec:
    bus_cfg = config.bus
    if interface is not None:
        return BusSpec(interface, channel or bus_cfg.channel, "command line",
                       {"bitrate": bus_cfg.bitrate})
    if bus_cfg.use_python_can_config:
        try:
            pc = can.util.load_config()
        except (can.CanError, ValueError, OSError) as exc:
            raise ConfigError("bus.use_python_can_config", True,
                              f"python-can configuration (can.rc, CAN_* environment) is unusable: "
                              f"{exc}: fix it, or give --interface") from None
        extra = {k: v for k, v in pc.items() if k not in ("interface", "channel")}
        extra.setdefault("bitrate", bus_cfg.bitrate)
        chan = channel or pc.get("channel") or bus_cfg.channel
        return BusSpec(str(pc["interface"]), str(chan), "python-can configuration", extra)
    return BusSpec(bus_cfg.interface, channel or bus_cfg.channel, "configuration file",
                   {"bitrate": bus_cfg.bitrate})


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
    """Opens the bus or raises BusOpenError with one readable line."""
    options = dict(spec.kwargs)
    options.update(kwargs)
    try:
        return can.Bus(interface=spec.interface, channel=spec.channel, **options)
    except (can.CanError, OSError, ValueError, ImportError, TypeError) as exc:
        hint = ""
        if spec.interface == "udp_multicast" and "msgpack" in str(exc):
            from firmware_py.extras import needs_extra  # noqa: PLC0415
            hint = f"; {needs_extra('udp_multicast', 'udp')}"
        raise BusOpenError(f"cannot open CAN bus {spec.describe()}: {exc}{hint}") from None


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

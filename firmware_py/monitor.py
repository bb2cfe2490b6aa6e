"""``python -m firmware_py monitor``: a live terminal view of the controller on its CAN bus.

What a suspension engineer looks at on the vehicle, decoded with the project's DBC and checked
with the same E2E Profile 1 receiver as the controller: the inputs (strut deflections, body
specific force, rates, mode request), the controller's state, active mode and fault flags, the
damper currents it commands, its loop timing (SUSP_STATUS OverrunCount, CycleLatenessMax), and per
frame ID the rate against the DBC cycle time, the age of the last frame and the E2E verdicts.

Like ``cantools monitor`` and ``can.viewer`` it only listens (never sends) and redraws a few
times a second, plain text so it works over SSH. With ``--status-file PATH`` (the runner's
``--status-file``, on the same host) it also shows what the bus cannot carry: the controller
process's frame log (frames written, write failures such as a full disk, frames dropped). The model (``MonitorState``, updated by frames
and by ``tick(now)``) is separate from the view (``render(state)``, a pure function returning a
rich renderable), so the view can be tested without a terminal.
"""
from __future__ import annotations

import argparse
import collections
import sys
import time
from dataclasses import dataclass, field

import can
from rich.console import Console, Group
from rich.live import Live
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from firmware_py.codec import (DAMPER_CMD, IMU_ACCEL, IMU_RATE, STRUT_POS, SUSP_MODE_REQ,
                               SUSP_STATUS, E2EReceiver, E2EStatus, FrameDecoder, load_database)
from firmware_py.bus import BusArgumentParser, BusOpenError, add_bus_arguments, bus_spec_from_args, open_bus
from firmware_py.sdnotify import read_status_file
from firmware_py.types import CORNERS, ControllerState, ControlMode

RATE_WINDOW_S = 1.0
TRANSITIONS_SHOWN = 6
FAULT_SIGNALS = ("FaultStrutTimeout", "FaultImuTimeout", "FaultE2E", "FaultRange",
                 "FaultOverrun", "FaultBusError", "FaultKinematics")
# a frame is lost after 3 missed cycles (CAN matrix reception rule): show it stale from then on
STALE_CYCLES = 3
# The runner rewrites its status file every second: three missed rewrites mean it stopped.
STATUS_FILE_STALE_S = 3.0
STATE_STYLE = {ControllerState.INIT: "yellow", ControllerState.ACTIVE: "bold green",
               ControllerState.DEGRADED: "bold yellow", ControllerState.SAFE: "bold red"}


@dataclass
class FrameStats:
    frame_id: int
    name: str
    cycle_s: float | None
    count: int = 0
    accepted: int = 0
    last_t: float | None = None
    last_status: E2EStatus | None = None
    signals: dict[str, float] = field(default_factory=dict)  # last accepted frame, physical
    recent: collections.deque = field(default_factory=collections.deque)  # timestamps in window
    rejected: collections.Counter = field(default_factory=collections.Counter)


class MonitorState:
    """Everything the view shows, derived only from frames and from ``tick(now)``."""

    def __init__(self, db=None, title: str = ""):
        self.db = db or load_database()
        self.decoder = FrameDecoder(self.db)
        self.e2e = E2EReceiver()
        self.title = title
        self.frames: dict[int, FrameStats] = {}
        for msg in self.db.messages:
            cycle = msg.cycle_time / 1000.0 if msg.cycle_time else None
            self.frames[msg.frame_id] = FrameStats(msg.frame_id, msg.name, cycle)
        self.unknown: collections.Counter = collections.Counter()
        self.error_frames = 0
        self.remote_frames = 0
        self.total = 0
        self.first_t: float | None = None
        self.now: float = 0.0
        self.transitions: collections.deque = collections.deque(maxlen=TRANSITIONS_SHOWN)
        self.last_state: ControllerState | None = None
        self.worst_lateness_ms = 0.0
        self.process: dict | None = None        # the runner's --status-file, when given
        self.process_error: str | None = None

    def load_process_status(self, path) -> None:
        """The runner's status file as it is now (an unreadable one is shown, not raised)."""
        try:
            self.process = read_status_file(path)
            self.process_error = None
        except (OSError, ValueError) as exc:
            self.process_error = f"status file {path}: {exc}"

    def on_message(self, msg: can.Message) -> None:
        t = msg.timestamp
        self.total += 1
        if self.first_t is None:
            self.first_t = t
        self.now = max(self.now, t)
        if msg.is_error_frame:
            self.error_frames += 1
            return
        if msg.is_remote_frame:
            self.remote_frames += 1
            return
        stats = self.frames.get(msg.arbitration_id) if not msg.is_extended_id else None
        if stats is None:
            self.unknown[msg.arbitration_id] += 1
            return
        stats.count += 1
        stats.last_t = t
        stats.recent.append(t)
        while stats.recent and stats.recent[0] < t - RATE_WINDOW_S:
            stats.recent.popleft()
        data = bytes(msg.data)
        status = self.e2e.check(stats.frame_id, data)
        stats.last_status = status
        if not status.accepted:
            stats.rejected[status] += 1
            return
        stats.accepted += 1
        stats.signals = self.decoder.decode(stats.frame_id, data)
        if stats.frame_id == SUSP_STATUS:
            self._on_status(t, stats.signals)

    def _on_status(self, t: float, signals: dict[str, float]) -> None:
        try:
            state = ControllerState(int(signals["State"]))
        except ValueError:
            return
        if self.last_state is not None and state != self.last_state:
            faults = [name[5:] for name in FAULT_SIGNALS if signals.get(name)]
            self.transitions.append((t, self.last_state, state, faults))
        self.last_state = state
        self.worst_lateness_ms = max(self.worst_lateness_ms, float(signals["CycleLatenessMax"]))

    def tick(self, now: float) -> None:
        """Advance the clock (same time base as the frame timestamps) so rates and ages decay
        when frames stop arriving."""
        self.now = max(self.now, now)
        for stats in self.frames.values():
            while stats.recent and stats.recent[0] < self.now - RATE_WINDOW_S:
                stats.recent.popleft()

    # -- derived values used by the view -----------------------------------------------------
    def rate_hz(self, frame_id: int) -> float:
        stats = self.frames[frame_id]
        window = min(RATE_WINDOW_S, self.now - self.first_t) if self.first_t is not None else 0.0
        return len(stats.recent) / window if window > 0 else 0.0

    def age_s(self, frame_id: int) -> float | None:
        last = self.frames[frame_id].last_t
        return None if last is None else self.now - last

    def stale(self, frame_id: int) -> bool:
        stats = self.frames[frame_id]
        age = self.age_s(frame_id)
        if age is None:
            return True
        return stats.cycle_s is not None and age > STALE_CYCLES * stats.cycle_s

    def signals(self, frame_id: int) -> dict[str, float]:
        return self.frames[frame_id].signals


# ------------------------------------------------------------------------------------------
# View
# ------------------------------------------------------------------------------------------
def _value(state: MonitorState, frame_id: int, signal: str, fmt: str) -> Text:
    signals = state.signals(frame_id)
    if signal not in signals:
        return Text("—", style="dim")
    return Text(format(signals[signal], fmt), style="dim" if state.stale(frame_id) else "")


def _bar(value: float, full_scale: float, width: int = 16) -> Text:
    filled = 0 if full_scale <= 0 else max(0, min(width, round(width * value / full_scale)))
    return Text("█" * filled + "·" * (width - filled), style="cyan")


def _inputs_panel(state: MonitorState) -> Panel:
    table = Table.grid(padding=(0, 2))
    table.add_column(style="bold")
    for _ in CORNERS:
        table.add_column(justify="right")
    table.add_row("", *[c.upper() for c in CORNERS])
    table.add_row("strut defl [mm]", *[_value(state, STRUT_POS, f"StrutDefl_{c.upper()}", "+7.1f")
                                       for c in CORNERS])
    table.add_row("", "x", "y", "z", "")
    table.add_row("accel [m/s²]", *[_value(state, IMU_ACCEL, f"Accel{a}", "+7.3f") for a in "XYZ"], "")
    table.add_row("rate [rad/s]", *[_value(state, IMU_RATE, s, "+7.4f")
                                    for s in ("RollRate", "PitchRate", "YawRate")], "")
    mode = state.signals(SUSP_MODE_REQ).get("ModeReq")
    if mode is None:
        mode_text = Text("absent (default mode applies)", style="dim")
    else:
        try:
            mode_text = Text(ControlMode(int(mode)).cli_name)
        except ValueError:
            mode_text = Text(f"{int(mode)} INVALID", style="bold red")
        if state.stale(SUSP_MODE_REQ):
            mode_text.stylize("dim")
    table.add_row("mode request", mode_text, "", "", "")
    return Panel(table, title="inputs (vehicle → SUSP)", border_style="blue")


def _controller_panel(state: MonitorState) -> Panel:
    signals = state.signals(SUSP_STATUS)
    table = Table.grid(padding=(0, 2))
    table.add_column(style="bold")
    table.add_column()
    if not signals:
        table.add_row("state", Text("no SUSP_STATUS received", style="bold red"))
        return Panel(table, title="controller", border_style="magenta")
    try:
        ctl_state = ControllerState(int(signals["State"]))
        state_text = Text(ctl_state.name, style=STATE_STYLE[ctl_state])
    except ValueError:
        state_text = Text(f"{int(signals['State'])} ?", style="bold red")
    if state.stale(SUSP_STATUS):
        state_text.append("  (stale: controller silent?)", style="bold red")
    table.add_row("state", state_text)
    try:
        mode_text = Text(ControlMode(int(signals["ActiveMode"])).cli_name)
    except ValueError:
        mode_text = Text(str(int(signals["ActiveMode"])), style="red")
    table.add_row("active mode", mode_text)
    # active flags by name, not by colour only: the view must read right on a mono terminal
    active = [name[5:] for name in FAULT_SIGNALS if signals.get(name)]
    table.add_row("faults", Text(" ".join(active), style="bold white on red") if active
                  else Text("none", style="green"))
    overruns = int(signals["OverrunCount"])
    table.add_row("overruns", Text(str(overruns), style="bold red" if overruns else "green"))
    period_ms = 1000.0 * (state.frames[SUSP_STATUS].cycle_s or 0.01)
    lateness = float(signals["CycleLatenessMax"])
    style = "red" if lateness > 0.5 * period_ms else ("yellow" if lateness > 0.1 * period_ms else "green")
    table.add_row("cycle lateness", Text(f"{lateness:.2f} ms (last 1 s)   worst seen "
                                         f"{state.worst_lateness_ms:.2f} ms", style=style))
    for t, old, new, faults in state.transitions:
        cause = ", ".join(faults) if faults else "no fault flag"
        table.add_row("transition", Text(f"t={t - (state.first_t or 0):9.3f} s  {old.name} → "
                                         f"{new.name}  ({cause})"))
    return Panel(table, title="controller (SUSP_STATUS)", border_style="magenta")


def _damper_panel(state: MonitorState) -> Panel:
    signals = state.signals(DAMPER_CMD)
    message = state.frames[DAMPER_CMD]
    full_scale = max(s.maximum for s in state.db.get_message_by_frame_id(DAMPER_CMD).signals
                     if s.name.startswith("Current_"))
    table = Table.grid(padding=(0, 2))
    table.add_column(style="bold")
    table.add_column(justify="right")
    table.add_column()
    for corner in CORNERS:
        name = f"Current_{corner.upper()}"
        if name in signals:
            table.add_row(corner.upper(), _value(state, DAMPER_CMD, name, ".3f") + " A",
                          _bar(signals[name], full_scale))
        else:
            table.add_row(corner.upper(), Text("—", style="dim"), "")
    title = "damper commands (SUSP → dampers)"
    if message.count and state.stale(DAMPER_CMD):
        title += " STALE"
    return Panel(table, title=title, border_style="cyan")


def _frames_panel(state: MonitorState) -> Panel:
    table = Table(expand=True, box=None, header_style="bold")
    for heading, justify in (("ID", "left"), ("frame", "left"), ("count", "right"),
                             ("rate Hz", "right"), ("expected", "right"), ("age ms", "right"),
                             ("E2E", "left"), ("rejected (crc / seq / rep / len)", "right")):
        table.add_column(heading, justify=justify)
    for frame_id in sorted(state.frames):
        stats = state.frames[frame_id]
        expected = f"{1.0 / stats.cycle_s:.0f}" if stats.cycle_s else "—"
        age = state.age_s(frame_id)
        age_text = Text("—" if age is None else f"{1000 * age:.0f}",
                        style="red" if state.stale(frame_id) else "")
        status = stats.last_status
        status_text = Text("—" if status is None else status.value,
                           style="green" if status and status.accepted else "red")
        r = stats.rejected
        rejected = (f"{r[E2EStatus.WRONG_CRC]} / {r[E2EStatus.WRONG_SEQUENCE]} / "
                    f"{r[E2EStatus.REPEATED]} / {r[E2EStatus.WRONG_LENGTH]}")
        table.add_row(f"0x{frame_id:03X}", stats.name, str(stats.count),
                      f"{state.rate_hz(frame_id):.1f}", expected, age_text, status_text,
                      Text(rejected, style="red" if sum(r.values()) else "dim"))
    extra = Text(f"unknown IDs: {sum(state.unknown.values())} frames"
                 + (f" ({', '.join(f'0x{i:X}' for i, _ in state.unknown.most_common(5))})"
                    if state.unknown else "")
                 + f"   error frames: {state.error_frames}   remote: {state.remote_frames}",
                 style="red" if state.error_frames else "")
    return Panel(Group(table, extra), title="frames", border_style="white")


def _process_panel(state: MonitorState, now_unix: float) -> Panel:
    """The controller process's own health from its status file: above all its frame log."""
    table = Table.grid(padding=(0, 2))
    table.add_column(style="bold")
    table.add_column()
    if state.process_error:
        table.add_row("status", Text(state.process_error, style="bold red"))
    status = state.process or {}
    if status:
        age = now_unix - float(status.get("unix_time_s", now_unix))
        running = status.get("running") and age <= STATUS_FILE_STALE_S
        table.add_row("process", Text(
            f"pid {status.get('pid')}, " + ("running" if running else
                                            f"not running ({status.get('stop_reason') or f'silent {age:.0f} s'})"),
            style="green" if running else "bold red"))
        for entry in status.get("logs", []):
            failing = entry.get("write_failures") or entry.get("dropped")
            text = f"{entry.get('written', 0)} frames written"
            if entry.get("write_failures"):
                text += f", {entry['write_failures']} write failures ({entry.get('last_error')})"
            if entry.get("dropped"):
                text += f", {entry['dropped']} dropped (writer behind)"
            table.add_row(entry.get("name", "log"), Text(text, style="bold white on red" if failing else "green"))
        if not status.get("logs"):
            table.add_row("frame log", Text("none (run without --log)", style="yellow"))
        trigger = status.get("trigger")
        if trigger:
            table.add_row("sensor sync", Text(
                f"{'locked' if trigger.get('locked') else 'NOT LOCKED'}, phase error "
                f"{trigger.get('phase_error_ms', 0.0):+.3f} ms, {trigger.get('fallbacks', 0)} fallback cycles",
                style="green" if trigger.get("locked") else "yellow"))
        if status.get("startup_report_error"):
            table.add_row("start-up report", Text(f"not written: {status['startup_report_error']}",
                                                  style="bold red"))
    return Panel(table, title="controller process (status file)", border_style="blue")


def render(state: MonitorState, now_unix: float | None = None):
    """The whole view as a rich renderable; a pure function of ``state``."""
    elapsed = state.now - state.first_t if state.first_t is not None else 0.0
    header = Text(f"{state.title}  ", style="bold")
    header.append(f"{state.total} frames in {elapsed:.1f} s")
    top = Table.grid(expand=True, padding=(0, 1))
    top.add_column(ratio=1)
    top.add_column(ratio=1)
    right = _controller_panel(state)
    if state.process is not None or state.process_error is not None:
        right = Group(right, _process_panel(state, state.now if now_unix is None else now_unix))
    top.add_row(Group(_inputs_panel(state), _damper_panel(state)), right)
    return Group(header, top, _frames_panel(state))


# ------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------
EXIT_USAGE = 2       # bad arguments or configuration
EXIT_BUS_ERROR = 3   # the bus cannot be opened


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = BusArgumentParser(prog="python -m firmware_py monitor",
                                     description="Live view of the suspension controller's CAN traffic.")
    parser.add_argument("--config", help="configuration file (bus defaults come from [bus])")
    add_bus_arguments(parser)
    parser.add_argument("--refresh-hz", type=float, default=4.0, help="redraws per second (default 4)")
    parser.add_argument("--once", action="store_true",
                        help="listen for --duration seconds, print one snapshot and exit")
    parser.add_argument("--duration", type=float, default=1.0, help="listening time with --once (s)")
    parser.add_argument("--status-file", help="the runner's --status-file: show its frame log's health")
    parser.add_argument("-v", "--verbose", action="store_true", help="on an error, show the traceback too")
    return parser.parse_args(argv)


def _pump(bus: can.BusABC, state: MonitorState, until: float) -> None:
    while True:
        remaining = until - time.monotonic()
        if remaining <= 0:
            return
        msg = bus.recv(timeout=remaining)
        if msg is not None:
            state.on_message(msg)


def main(argv: list[str] | None = None) -> int:
    from firmware_py.config import load_config  # noqa: PLC0415 (keeps --help fast)

    args = parse_args(list(sys.argv[1:] if argv is None else argv))
    config = load_config(args.config)
    spec = bus_spec_from_args(config, args)   # a bad interface: ConfigError, exit 2
    try:
        bus = open_bus(spec)
    except BusOpenError as exc:
        if args.verbose:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BUS_ERROR
    state = MonitorState(title=f"susp-controller monitor — {spec.interface}:{spec.channel or '(default channel)'}")
    console = Console()
    with bus:
        if args.once:
            _pump(bus, state, time.monotonic() + args.duration)
            state.tick(time.time())
            if args.status_file:
                state.load_process_status(args.status_file)
            console.print(render(state))
            return 0
        period = 1.0 / max(args.refresh_hz, 0.1)
        with Live(render(state), console=console, auto_refresh=False, screen=False,
                  redirect_stderr=False) as live:
            while True:
                _pump(bus, state, time.monotonic() + period)
                # bus timestamps are wall-clock (socketcan, virtual), so ages use time.time()
                state.tick(time.time())
                if args.status_file:
                    state.load_process_status(args.status_file)
                live.update(render(state), refresh=True)

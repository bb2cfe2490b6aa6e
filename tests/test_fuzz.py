"""Property tests of the controller's receive path and of the configuration loader.

Whatever arrives on the bus (any ID, 11 or 29 bit, any length including CAN FD's 64, any payload,
any timestamp including NaN, inf, negative and going backwards, any counter sequence, error and
remote frames), fed to ``ControllerCore.on_frame`` + ``cycle`` directly or through
``FrameTrigger``: no exception escapes, every cycle returns an E2E-valid, decodable DAMPER_CMD and
SUSP_STATUS with currents inside the damper's range, and the state machine only takes the
documented transitions (runtime.py: INIT -> ACTIVE/DEGRADED/SAFE, ACTIVE <-> DEGRADED,
ACTIVE/DEGRADED -> SAFE, SAFE -> ACTIVE/DEGRADED no earlier than the recovery debounce, never
back to INIT). Every cycle is judged on its own frames (its State, ActiveMode and fault flags
against the previous cycle's State and the documented rules), so several cycles run for one
frame or one ``advance_to`` are each checked as they were sent, not against the core's final
state.

The normal run uses a few hundred examples per property; the ``slow`` variants use
``FUZZ_SLOW_EXAMPLES`` (default 10^5). Each example builds a fresh ControllerCore with a fresh
ControlLaw; only the roll-centre map, read-only tables that take longer to load than the example
takes to run, is loaded once and shared.
"""
from __future__ import annotations

import logging
import math
import os
import tomllib

import pytest
from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_protect
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from firmware_py.codec import (COUNTER_SIGNAL, CRC_SIGNAL, DAMPER_CMD, IMU_ACCEL, IMU_RATE,
                               STRUT_POS, SUSP_STATUS, E2EReceiver, FrameDecoder, load_database,
                               received_frame_ids, sent_frame_ids)
from firmware_py.config import ConfigError, default_config_text, load_config
from firmware_py.control.law import ControlLaw
from firmware_py.damper import DamperCharacteristic
from firmware_py.kinematics.rcmap import RollCentreMap
from firmware_py.runtime import ControllerCore
from firmware_py.scheduler import FrameTrigger
from firmware_py.types import ControllerState, ControlMode

CONFIG = load_config()
DB = load_database()
P = CONFIG.runtime.period_s
DEBOUNCE = CONFIG.supervision.recovery_debounce_s
DAMPER = DamperCharacteristic.from_config(CONFIG.damper)
RECEIVED = sorted(received_frame_ids(DB))
KNOWN = sorted(received_frame_ids(DB) | sent_frame_ids(DB))
MESSAGES = {m.frame_id: m for m in DB.messages}
DECODER = FrameDecoder(DB)
FAIL_SAFE_A = CONFIG.damper.fail_safe_current_A
RC_MAP = RollCentreMap.load_default(CONFIG)

S, A, D, I = ControllerState.SAFE, ControllerState.ACTIVE, ControllerState.DEGRADED, ControllerState.INIT
ALLOWED = {(I, A), (I, D), (I, S), (A, D), (D, A), (A, S), (D, S), (S, A), (S, D)}
STATES = {int(s): s for s in ControllerState}
MODES = {int(m) for m in ControlMode}

FAST = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SLOW = settings(max_examples=int(os.environ.get("FUZZ_SLOW_EXAMPLES", "100000")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def new_core() -> ControllerCore:
    """What ``ControllerCore(CONFIG)`` builds (the installed law on the shipped map), fresh for
    every example; the map holds no state (lookups write into the caller's result)."""
    return ControllerCore(CONFIG, control_law=ControlLaw(CONFIG, RC_MAP))


@pytest.fixture(autouse=True, scope="module")
def _quiet_logs():
    logging.disable(logging.WARNING)
    yield
    logging.disable(logging.NOTSET)


# ------------------------------------------------------------------------------------------------
# strategies
# ------------------------------------------------------------------------------------------------
timestamps = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-1.0, 5.0),
    st.sampled_from([0.0, -0.0, math.nan, math.inf, -math.inf, 1e-300, 1e300]))


# FrameTrigger runs every grid cycle up to a frame's timestamp (replay semantics); its property
# uses finite timestamps of a plausible run, the absurd ones have their own tests below.
trigger_timestamps = st.one_of(st.floats(-1.0, 5.0), st.sampled_from([0.0, -0.0, 1e-300]))


@st.composite
def valid_frames(draw, timestamps=timestamps):
    """A frame of a received ID, DBC-encoded with arbitrary in-range signals and E2E-protected with
    an arbitrary alive counter (so counter sequences repeat, skip and restart)."""
    fid = draw(st.sampled_from(RECEIVED))
    msg = MESSAGES[fid]
    values = {}
    for sig in msg.signals:
        if sig.name in (CRC_SIGNAL, COUNTER_SIGNAL):
            continue
        raw = draw(st.integers(round((sig.minimum - sig.offset) / sig.scale),
                               round((sig.maximum - sig.offset) / sig.scale)))
        values[sig.name] = raw
    values[CRC_SIGNAL] = 0
    values[COUNTER_SIGNAL] = draw(st.integers(0, 14))
    data = bytearray(msg.encode(values, scaling=False, padding=False, strict=True))
    e2e_p01_protect(data, fid, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=False)
    if draw(st.integers(0, 9)) == 0:
        data[draw(st.integers(0, 7))] ^= 1 << draw(st.integers(0, 7))   # one flipped bit
    return ("frame", fid, bytes(data), draw(timestamps), False, False, False)


@st.composite
def raw_frames(draw, timestamps=timestamps):
    extended = draw(st.booleans())
    fid = draw(st.one_of(st.sampled_from(KNOWN),
                         st.integers(0, 0x1FFFFFFF if extended else 0x7FF)))
    data = draw(st.one_of(st.binary(min_size=0, max_size=8), st.binary(min_size=64, max_size=64)))
    return ("frame", fid, data, draw(timestamps), extended,
            draw(st.integers(0, 15)) == 0, draw(st.integers(0, 15)) == 0)


def _healthy_frame(fid: int, counter: int) -> bytes:
    """A plausible sample (at rest: struts and rates 0, 1 g up) of an essential frame."""
    msg = MESSAGES[fid]
    values = {sig.name: 0 for sig in msg.signals}
    if "AccelZ" in values:
        values["AccelZ"] = 9.81
    values[COUNTER_SIGNAL] = counter
    data = bytearray(msg.encode(values, scaling=True, padding=False, strict=True))
    e2e_p01_protect(data, fid, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=False)
    return bytes(data)


ESSENTIAL = (STRUT_POS, IMU_ACCEL, IMU_RATE)
HEALTHY = {fid: [_healthy_frame(fid, c) for c in range(15)] for fid in ESSENTIAL}


class HealthySender:
    """The sensors working: every essential frame once per period with consecutive counters,
    so the fuzz also runs from ACTIVE (random frames alone almost never satisfy the deadlines
    and rate limits together, and the controller would rarely leave INIT)."""

    def __init__(self):
        self.counter = 0

    def period(self, t_s: float) -> list[tuple[int, bytes, float]]:
        c = self.counter
        self.counter = (c + 1) % 15
        return [(fid, HEALTHY[fid][c], t_s + i * P / 8) for i, fid in enumerate(ESSENTIAL)]


# A run of cycles long enough for a timeout (3) or a recovery debounce (50) now and then; healthy
# traffic for as long, so that ACTIVE, DEGRADED and leaving SAFE are reached too.
def _steps(stamps):
    return st.lists(st.one_of(valid_frames(stamps), raw_frames(stamps), st.just(("cycle",)),
                              st.sampled_from([4, 12, 55]).map(lambda n: ("cycles", n)),
                              st.sampled_from([2, 10, 60]).map(lambda n: ("healthy", n))),
                    min_size=1, max_size=25)


steps = _steps(timestamps)
trigger_steps = _steps(trigger_timestamps)


# ------------------------------------------------------------------------------------------------
# checks
# ------------------------------------------------------------------------------------------------
class OutputChecker:
    """Every cycle's frames, each on its own: IDs, length, E2E sequence, decodable, currents in
    range; and the SUSP_STATUS it sent against the rules (runtime.py, CAN_MATRIX.md "State"):

    - State changes from the previous cycle's State only along the transition table, SAFE is
      left no earlier than the recovery debounce after the cycle that entered it;
    - outside ACTIVE/DEGRADED, and with ActiveMode SAFE, all four currents are fail-safe;
    - a frame timeout is a SAFE cause (the state stays INIT if never left); a bus error may be
      an isolated error frame, reported while the controller runs (supervision.BusErrorMonitor);
    - kinematics outside the map is reported only by a running law: DEGRADED, or SAFE.
    """

    def __init__(self):
        self.e2e = E2EReceiver()
        self.state = I
        self.safe_since: float | None = None

    def check(self, t_s: float, frames) -> ControllerState:
        """Checks the frames sent by the cycle at ``t_s``; returns the State they report."""
        assert [fid for fid, _ in frames] == [DAMPER_CMD, SUSP_STATUS]
        for fid, data in frames:
            assert len(data) == 8
            assert self.e2e.check(fid, data).accepted
        cmd = DECODER.decode(DAMPER_CMD, frames[0][1])
        currents = [cmd["Current_FL"], cmd["Current_FR"], cmd["Current_RL"], cmd["Current_RR"]]
        for c in currents:
            assert DAMPER.current_min_A - 1e-9 <= c <= DAMPER.current_max_A + 1e-9, currents
        status = DECODER.decode(SUSP_STATUS, frames[1][1])
        state = STATES[status["State"]]
        mode = status["ActiveMode"]
        assert mode in MODES, status
        previous = self.state
        if state is not previous:
            assert (previous, state) in ALLOWED, (t_s, previous, state, status)
            if previous is S:
                assert t_s - self.safe_since >= DEBOUNCE - 1e-6, (t_s, self.safe_since, status)
            if state is S:
                self.safe_since = t_s
        self.state = state
        if (state is not A and state is not D) or mode == int(ControlMode.SAFE):
            for c in currents:
                assert abs(c - FAIL_SAFE_A) <= 1e-3, (state, mode, currents)
        if status["FaultStrutTimeout"] or status["FaultImuTimeout"]:
            assert state is S or state is I, status
        if status["FaultKinematics"]:
            assert state is D or state is S, status
        return state


def check_transitions(core: ControllerCore) -> None:
    entered_safe = None
    previous = I
    for tr in core.transitions:
        assert tr.from_state == previous, "transition records must chain"
        assert (tr.from_state, tr.to_state) in ALLOWED, (tr.from_state, tr.to_state, tr.cause)
        if tr.to_state == S:
            entered_safe = tr.t_s
        elif tr.from_state == S and math.isfinite(entered_safe):
            assert tr.t_s - entered_safe >= DEBOUNCE - 1e-6, tr
        previous = tr.to_state
    assert previous == core.state


def run_direct(sequence) -> ControllerCore:
    core = new_core()
    checker = OutputChecker()
    sender = HealthySender()
    k = 0
    for step in sequence:
        if step[0] == "frame":
            _, fid, data, t, ext, err, rtr = step
            core.on_frame(fid, data, t, is_extended=ext, is_error_frame=err, is_remote=rtr)
        elif step[0] == "healthy":
            for _ in range(step[1]):
                for fid, data, t in sender.period(k * P + P / 4):
                    core.on_frame(fid, data, t)
                k += 1
                assert checker.check(k * P, core.cycle(k * P)) == core.state
        else:
            for _ in range(1 if step[0] == "cycle" else step[1]):
                k += 1
                assert checker.check(k * P, core.cycle(k * P)) == core.state
    k += 1
    assert checker.check(k * P, core.cycle(k * P)) == core.state
    check_transitions(core)
    return core


def run_trigger(sequence) -> ControllerCore:
    core = new_core()
    trigger = FrameTrigger(core, P)
    checker = OutputChecker()
    sender = HealthySender()
    horizon = 0.0
    for step in sequence:
        if step[0] == "frame":
            _, fid, data, t, ext, err, rtr = step
            results = trigger.feed(fid, data, t, is_extended=ext, is_error_frame=err, is_remote=rtr)
        elif step[0] == "healthy":
            # on the trigger's grid wherever earlier frames have put it
            start = max(horizon, trigger.next_cycle_time or horizon)
            results = []
            for j in range(step[1]):
                for fid, data, t in sender.period(start + (j - 1) * P + P / 4):
                    results += trigger.feed(fid, data, t)
            horizon = start + step[1] * P
            results += trigger.advance_to(horizon)
        else:
            horizon += P * (1 if step[0] == "cycle" else step[1])
            results = trigger.advance_to(horizon)
        for t_cycle, frames in results:
            checker.check(t_cycle, frames)
        if results:
            # frames change no state: the batch's last cycle reported the state the core is in
            assert checker.state == core.state
    check_transitions(core)
    return core


# ------------------------------------------------------------------------------------------------
# receive path
# ------------------------------------------------------------------------------------------------
# Found by the 10^5-example run: frames stamped 0.0 arriving after ten healthy cycles put the
# controller in SAFE with their faults dated 0.0, and it left SAFE 0.39 s later (the debounce
# counted from the stamp, not from when the faults were seen).
BACKDATED_FAULTS = [
    ("frame", 272, b"@\x00\x00\x00\x00\x00\x00\x00", 0.0, False, False, False),
    ("frame", 288, b"c\x00\x00\x00\x00\x00\x00\x00", 0.0, False, False, False),
    ("healthy", 10),
    ("frame", 272, b"L\n\x00\x00\x00\xf5Q\x1f", 0.0, False, False, False),
    ("frame", 288, b"b\x00\x00\x00\x00\x00\x00\x00", 0.0, False, False, False),
    ("frame", 272, b"\xce\t\x00\x00\x00\x00\x00\x00", 0.0, False, False, False),
    ("healthy", 60)]


@FAST
@given(steps)
@example(BACKDATED_FAULTS)
def test_receive_path_direct(sequence):
    run_direct(sequence)


@FAST
@given(trigger_steps)
def test_receive_path_through_frame_trigger(sequence):
    run_trigger(sequence)


class _CountingCore:
    """Stands in for the core where only the trigger's arithmetic is under test."""
    limit = 10_000

    def __init__(self):
        self.cycles = []
        self.frames = 0

    def cycle(self, t_s, *args, **kwargs):
        self.cycles.append(t_s)
        if len(self.cycles) > self.limit:
            raise AssertionError(f"FrameTrigger ran more than {self.limit} cycles for one frame")
        return []

    def on_frame(self, *args, **kwargs):
        self.frames += 1


@pytest.mark.parametrize("first, later", [(math.nan, 0.5), (math.inf, 0.5), (-math.inf, 0.5),
                                           (0.5, math.nan), (0.5, math.inf), (0.5, 1e300)])
def test_frame_trigger_survives_non_finite_and_absurd_timestamps(first, later):
    """A frame stamped NaN/inf (a corrupt log line, a broken driver clock) or 10^300 s must
    neither raise out of FrameTrigger.feed nor make it run an unbounded number of cycles; the
    frames after it are still handed over."""
    core = _CountingCore()
    trigger = FrameTrigger(core, P)
    trigger.feed(0x110, bytes(8), first)
    trigger.feed(0x110, bytes(8), later)
    trigger.feed(0x110, bytes(8), 0.7)
    assert core.frames == 3
    assert all(math.isfinite(t) for t in core.cycles)


@FAST
@given(st.lists(st.one_of(valid_frames(), raw_frames()), max_size=40), timestamps)
def test_silence_after_anything_ends_in_safe(frames, t_last):
    """Whatever came before (including a frame stamped NaN or inf), once the bus stays silent the
    essential frames time out: the controller must be SAFE (or still INIT) within the timeout."""
    core = new_core()
    for _, fid, data, t, ext, err, rtr in frames:
        core.on_frame(fid, data, t, is_extended=ext, is_error_frame=err, is_remote=rtr)
    timeout = CONFIG.supervision.timeout_cycles * P
    t = 10.0
    for k in range(int(round(timeout / P)) + 2):
        core.cycle(t + k * P)
    assert core.state in (S, I), [(tr.from_state, tr.to_state, tr.cause) for tr in core.transitions]


@pytest.mark.slow
@SLOW
@given(steps)
@example(BACKDATED_FAULTS)
def test_receive_path_direct_slow(sequence):
    run_direct(sequence)


@pytest.mark.slow
@SLOW
@given(trigger_steps)
def test_receive_path_through_frame_trigger_slow(sequence):
    run_trigger(sequence)


# ------------------------------------------------------------------------------------------------
# configuration loading
# ------------------------------------------------------------------------------------------------
def _leaf_keys(table: dict, prefix: str = "") -> list[tuple[str, ...]]:
    out = []
    for k, v in table.items():
        if isinstance(v, dict):
            out += [(k,) + sub for sub in _leaf_keys(v)]
        else:
            out.append((k,))
    return out


DEFAULTS = tomllib.loads(default_config_text())
KEYS = _leaf_keys(DEFAULTS)

toml_scalars = st.one_of(
    st.booleans(), st.integers(-(2 ** 63), 2 ** 63 - 1), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20), st.sampled_from(["safe", "sky-cg", "sky-ra", "virtual", "socketcan", ""]))
toml_values = st.recursive(toml_scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=5), st.dictionaries(st.text(max_size=8), inner, max_size=3)), max_leaves=8)


def _override(path: tuple[str, ...], value) -> dict:
    out: dict = value
    for part in reversed(path):
        out = {part: out}
    return out


def _near_default(path):
    node = DEFAULTS
    for part in path:
        node = node[part]
    return node


def check_config_value(path: tuple[str, ...], value) -> None:
    key = ".".join(path)
    try:
        load_config(overrides=_override(path, value))
    except ConfigError as exc:
        # The key itself or one of its elements; a cross-field check may report the other key of
        # the constraint, of the same section, or must name the changed key in its message
        # (cross-section checks: test_hardening.py).
        same_section = exc.key.split(".")[0] == path[0]
        assert exc.key == key or exc.key.startswith(key + "[") or exc.key.startswith(key + ".") \
            or same_section or key in str(exc) or f"[{path[0]}]" in str(exc), (key, exc.key, str(exc))
        assert exc.key in str(exc) and repr(exc.value) in str(exc)


@FAST
@given(st.sampled_from(KEYS), toml_values)
def test_config_any_value_is_a_config_or_a_config_error(path, value):
    check_config_value(path, value)


@FAST
@given(st.sampled_from(KEYS), st.data())
def test_config_perturbed_defaults(path, data):
    """Values near the shipped ones (the same type, scaled, negated, an element dropped or added)
    probe the range and cross-field checks rather than the type checks."""
    default = _near_default(path)
    if isinstance(default, bool):
        value = data.draw(st.one_of(st.booleans(), st.integers(0, 1)))
    elif isinstance(default, (int, float)):
        factor = data.draw(st.sampled_from([-1.0, 0.0, 0.5, 2.0, 10.0, 1e6, math.nan]))
        value = type(default)(default * factor) if math.isfinite(factor) else factor
    elif isinstance(default, list):
        choice = data.draw(st.integers(0, 3))
        value = list(default)
        if choice == 0 and value:
            value.pop(data.draw(st.integers(0, len(value) - 1)))
        elif choice == 1:
            value.append(value[-1] if value else 0)
        elif choice == 2 and value:
            value.reverse()
        elif value and isinstance(value[0], (int, float)) and not isinstance(value[0], bool):
            value[0] = -abs(value[0]) - 1
    else:
        value = data.draw(st.text(max_size=10))
    check_config_value(path, value)


@pytest.mark.slow
@SLOW
@given(st.sampled_from(KEYS), toml_values)
def test_config_any_value_slow(path, value):
    check_config_value(path, value)

"""The fault catalogue in closed loop: plant and controller over the virtual bus, faults injected
by hil.faults.FaultInjector through the harness's tap.

Per kind: detected within 3 cycles of becoming observable (a stuck value is observable after
supervision.stuck_cycles samples), the expected SAFE/DEGRADED output within 4, the right
SUSP_STATUS flag, recovery no earlier than the debounce and not much later, the vehicle within its
stroke, a SUSP_STATUS every cycle, and can.log showing the frames as the receivers got them.
"""
from __future__ import annotations

import logging

import can
import pytest
from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_check

from firmware_py.codec import (DAMPER_CMD, SUSP_MODE_REQ,
                               SUSP_STATUS, FrameDecoder, load_database, received_frame_ids)
from firmware_py.config import load_config
from firmware_py.types import ControllerState
from hil.faults import (DLC_WRONG, INVALID_MODE_REQ, KINDS, FaultInjector, FaultSpecError,
                        StatusSample, fault_report, parse_fault, read_status)
from hil.harness import run_closed_loop

CONFIG = load_config()
P = CONFIG.runtime.period_s
DEBOUNCE = CONFIG.supervision.recovery_debounce_s
E2E_WINDOW_S = CONFIG.supervision.e2e_window_frames * P
STUCK_S = CONFIG.supervision.stuck_cycles * P
TRACK = "iso-rough"
START = 1.0
TAIL = 1.0           # after the fault: debounce + E2E window + margin


def _duration(kind: str) -> float:
    return STUCK_S + 0.5 if "stuck" in kind else 0.5


def _observable_after(kind: str) -> float:
    """Time from onset until the fault is observable by definition (not a reaction delay)."""
    return STUCK_S if "stuck" in kind else 0.0


def _run(tmp_path, faults, *, seed=1, duration=None):
    injector = FaultInjector(faults, seed=seed)
    end = max(f.end_s for f in injector.faults) if injector.faults else START
    total = duration or round(end + TAIL, 6)
    logging.disable(logging.WARNING)
    try:
        # a vehicle already driving on the track from t = 0: the faults hit it while it moves
        metrics = run_closed_loop(CONFIG, "sky-ra", TRACK, duration_s=total, seed=seed, start_at_rest=False,
                                  out_dir=tmp_path, tap=injector, write_report=False)
    finally:
        logging.disable(logging.NOTSET)
    return injector, metrics, total


def _log(tmp_path):
    return list(can.LogReader(str(tmp_path / "can.log")))


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    out = tmp_path_factory.mktemp("baseline")
    injector, metrics, total = _run(out, [], duration=START + 0.5 + TAIL)
    return {"log": _log(out), "status": injector.status, "metrics": metrics}


def _commands(frames, t0, t1):
    return [(m.timestamp, bytes(m.data)) for m in frames
            if m.arbitration_id == DAMPER_CMD and not m.is_rx and t0 <= m.timestamp < t1]


# ------------------------------------------------------------------------------------------------
# parsing
# ------------------------------------------------------------------------------------------------
def test_parse_fault_forms():
    f = parse_fault("loss-strut@1.25+0.5")
    assert (f.kind, f.start_s, f.duration_s, f.end_s) == ("loss-strut", 1.25, 0.5, 1.75)
    assert f.active(1.25) and f.active(1.7) and not f.active(1.75) and not f.active(1.2)
    open_ended = parse_fault("strut-stuck-fl@2")
    assert open_ended.duration_s is None and open_ended.active(1e9)


@pytest.mark.parametrize("spec, fragment", [
    ("loss-wheel@1.0", "unknown kind 'loss-wheel'"),
    ("loss-strut", "expected KIND@T[+DURATION]"),
    ("loss-strut@soon", "start 'soon' is not a number"),
    ("loss-strut@1.0+-2", "duration must be a finite number"),
    ("loss-strut@1.0+0", "duration must be > 0"),
    ("loss-strut@nan", "finite"),
])
def test_parse_fault_errors_name_spec_and_kinds(spec, fragment):
    with pytest.raises(FaultSpecError) as err:
        parse_fault(spec)
    text = str(err.value)
    assert repr(spec) in text and fragment in text
    if "KIND@T" in fragment or "unknown kind" in fragment:
        assert "loss-imu-accel" in text and "unknown-flood" in text


def test_kill_restart_is_refused_with_a_reason():
    with pytest.raises(FaultSpecError, match="acts on the controller, not on frames"):
        FaultInjector(["kill-restart@1.0+0.2"])


# ------------------------------------------------------------------------------------------------
# every kind in closed loop
# ------------------------------------------------------------------------------------------------
WIRE_KINDS = [k for k, info in KINDS.items() if info.virtual_only and k != "send-fail"
              and not any(k.startswith(p) and k != p for p in ("crc-", "dlc-"))
              and not k.startswith(("counter-repeat-", "counter-skip-"))]
TARGETED_E2E = ["crc-strut", "counter-repeat-imu-rate", "counter-skip-imu-accel", "dlc-strut"]


@pytest.mark.parametrize("kind", WIRE_KINDS + TARGETED_E2E)
def test_fault_kind_in_closed_loop(kind, tmp_path, baseline):
    spec = f"{kind}@{START}+{_duration(kind)}"
    injector, metrics, total = _run(tmp_path, [spec])
    fault = injector.faults[0]
    expect = KINDS[kind].expect
    (report,) = fault_report(injector.faults, injector.status, run_end_s=total)
    late = _observable_after(kind)

    # The controller never went silent: one SUSP_STATUS per cycle, the fault window included.
    assert report["status_frames"] == pytest.approx(fault.duration_s / P, abs=1)
    if expect.flag is not None:
        assert report["detected_s"] is not None and report["detected_s"] <= late + 3 * P + 1e-9
    if expect.state in (ControllerState.SAFE, ControllerState.DEGRADED):
        assert report["safe_or_degraded_s"] <= late + 4 * P + 1e-9
        assert report["worst_state"] == expect.state.name
        # Recovery: never before the debounce; E2E faults also wait for their window to clear.
        extra = E2E_WINDOW_S if expect.flag == "FaultE2E" else 0.0
        assert DEBOUNCE - 1e-9 <= report["recovered_s"] <= DEBOUNCE + extra + 3 * P + 1e-9
        during = [s for s in injector.status if fault.start_s + late + 4 * P <= s.t_s < fault.end_s]
        assert during and all(s.state == expect.state for s in during)
        assert all(expect.flag in s.flags for s in during if "jump" not in kind)
        if expect.state == ControllerState.SAFE:
            # Fail-safe currents on all four corners while SAFE.
            safe_i = CONFIG.damper.fail_safe_current_A
            decoder = FrameDecoder()
            for _, data in _commands(_log(tmp_path), during[0].t_s, during[-1].t_s + P / 2):
                values = decoder.decode(DAMPER_CMD, data)
                assert [values[f"Current_{c}"] for c in ("FL", "FR", "RL", "RR")] == \
                    pytest.approx([safe_i] * 4, abs=1e-3)
    else:
        assert report["worst_state"] == "ACTIVE"
    final = injector.status[-1]
    assert final.state == ControllerState.ACTIVE
    # FaultE2E reports an error within the last e2e_window_frames of any ID: for SUSP_MODE_REQ
    # (100 ms) that window is 2 s long, so it may still be set at the end of the run.
    lingering = {"FaultE2E"} if SUSP_MODE_REQ in KINDS[kind].ids and expect.flag == "FaultE2E" else set()
    assert final.flags <= lingering

    # Within its stroke: no end-stop contact, and a comfortable margin to the stops.
    assert metrics["end_stop_hits_total"] == 0
    assert metrics["rattlespace_max_pct"] < 50.0

    _check_log(kind, fault, tmp_path, injector, baseline)


def _check_log(kind, fault, tmp_path, injector, baseline):
    frames = _log(tmp_path)
    in_window = [m for m in frames if fault.start_s <= m.timestamp < fault.end_s]
    info = KINDS[kind]
    rx = [m for m in in_window if m.is_rx and not m.is_extended_id and m.arbitration_id in info.ids]
    tx = [m for m in in_window if not m.is_rx and m.arbitration_id in info.ids]
    summary = injector.counts
    if kind.startswith("loss-"):
        assert rx == [] and summary[kind] > 0
    elif kind.startswith(("crc", "dlc")):
        assert rx and len(rx) == summary[kind]
        for m in rx:
            if kind.startswith("dlc"):
                assert len(m.data) == DLC_WRONG
            else:
                assert not e2e_p01_check(bytearray(m.data), m.arbitration_id,
                                         data_id_mode=E2E_P01_DATAID_BOTH)
    elif kind.startswith("counter-"):
        assert rx
        for fid in {m.arbitration_id for m in rx}:
            counters = [m.data[1] & 0x0F for m in rx if m.arbitration_id == fid]
            steps = {(b - a) % 15 for a, b in zip(counters, counters[1:])}
            assert steps == ({0} if kind.startswith("counter-repeat") else {2})
            assert all(e2e_p01_check(bytearray(m.data), fid, data_id_mode=E2E_P01_DATAID_BOTH)
                       for m in rx if m.arbitration_id == fid)
    elif kind.startswith(("strut-", "imu-")) or kind == "mode-invalid":
        # Signal faults are re-encoded: valid CRC and counter sequence, the value as injected.
        assert rx
        decoder = FrameDecoder()
        for m in rx:
            assert e2e_p01_check(bytearray(m.data), m.arbitration_id, data_id_mode=E2E_P01_DATAID_BOTH)
        for fid in {m.arbitration_id for m in rx}:
            counters = [m.data[1] & 0x0F for m in rx if m.arbitration_id == fid]
            assert all((b - a) % 15 == 1 for a, b in zip(counters, counters[1:]))
        values = [decoder.decode(m.arbitration_id, bytes(m.data)) for m in rx]
        for name in info.signals:
            series = [v[name] for v in values if name in v]
            if "saturated" in kind:
                sig = load_database().get_message_by_frame_id(info.ids[0]).get_signal_by_name(name)
                assert series and all(x == pytest.approx(sig.maximum) for x in series)
            elif "stuck" in kind:
                assert series and len(set(series)) == 1
            elif name == "ModeReq":
                assert series and set(series) == {INVALID_MODE_REQ}
    elif kind == "unknown-flood":
        flood = [m for m in in_window if m.is_rx and (m.is_extended_id
                 or m.arbitration_id not in received_frame_ids())]
        # 1 kHz for the fault's duration, every one of them in the log.
        assert len(flood) == pytest.approx(fault.duration_s / 0.001, abs=1)
        # Ignored: the controller's commands are bit-identical to the fault-free run.
        assert _commands(frames, 0.0, fault.end_s + 1.0) == \
            _commands(baseline["log"], 0.0, fault.end_s + 1.0)
    elif kind.startswith("cmd-"):
        # can.log holds the frames as the receivers got them (hil/tap.py): a DAMPER_CMD the
        # plant never received is not on its wire, a corrupted one is logged corrupted.
        if kind == "cmd-loss":
            assert tx == []
        else:
            assert tx and all(not e2e_p01_check(bytearray(m.data), DAMPER_CMD,
                                                data_id_mode=E2E_P01_DATAID_BOTH) for m in tx)
    if kind in ("loss-mode", "mode-invalid"):
        # The mode is kept and the controller's decisions do not change at all.
        assert _commands(frames, 0.0, fault.end_s + 1.0) == \
            _commands(baseline["log"], 0.0, fault.end_s + 1.0)
    if kind in ("loss-mode", "mode-invalid", "unknown-flood", "cmd-loss", "cmd-crc"):
        # State, mode and flags as in the fault-free run (ModeReq faults: FaultRange aside).
        def view(status):
            return [(round(s.t_s, 6), s.state, s.active_mode, s.flags - {"FaultRange"})
                    for s in status]
        assert view(injector.status) == view(baseline["status"])
    # The log written by the harness and the tap's view agree on the controller's status.
    logged = read_status(tmp_path / "can.log")
    assert [(round(s.t_s, 6), s.state, s.flags) for s in logged] == \
        [(round(s.t_s, 6), s.state, s.flags) for s in injector.status if s.on_wire]


def test_two_faults_in_one_run_are_reported_separately(tmp_path):
    injector, metrics, total = _run(tmp_path, ["loss-imu-rate@1.0+0.3", "strut-saturated-rr@2.2+0.3"])
    first, second = fault_report(injector.faults, injector.status, run_end_s=total)
    assert (first["kind"], first["worst_state"]) == ("loss-imu-rate", "SAFE")
    assert first["detected_s"] <= 3 * P + 1e-9 and first["recovered_s"] >= DEBOUNCE - 1e-9
    assert second["kind"] == "strut-saturated-rr" and second["safe_or_degraded_s"] <= 4 * P + 1e-9
    # The second fault starts after the first recovered: it only degrades.
    assert [s.state for s in injector.status if 2.2 + 4 * P <= s.t_s < 2.5] == \
        [ControllerState.DEGRADED] * len([s for s in injector.status if 2.2 + 4 * P <= s.t_s < 2.5])


# ------------------------------------------------------------------------------------------------
# send failure: the controller's own bus refuses to send
# ------------------------------------------------------------------------------------------------
class _RecordingBus:
    def __init__(self):
        self.sent = []

    def send(self, msg, timeout=None):
        self.sent.append(msg)


def test_send_fail_bus_raises_only_inside_the_window():
    injector = FaultInjector(["send-fail@1.0+0.1"])
    inner = _RecordingBus()
    bus = injector.controller_bus(inner)
    ok = can.Message(arbitration_id=SUSP_STATUS, data=bytes(8), timestamp=0.99)
    bus.send(ok)
    with pytest.raises(can.CanOperationError, match="send-fail"):
        bus.send(can.Message(arbitration_id=DAMPER_CMD, data=bytes(8), timestamp=1.0))
    bus.send(can.Message(arbitration_id=DAMPER_CMD, data=bytes(8), timestamp=1.1))
    assert [m.timestamp for m in inner.sent] == [0.99, 1.1] and bus.refused == 1
    assert FaultInjector(["loss-strut@1"]).controller_bus(inner) is inner


def test_send_fail_in_closed_loop(tmp_path, monkeypatch):
    """The harness's controller bus fails its sends for 0.2 s: the controller must go SAFE with
    FaultBusError, keep cycling, and recover after the debounce. Needs the harness to send through
    FaultInjector.controller_bus and to report send failures to the core (see the report)."""
    injector = FaultInjector(["send-fail@1.0+0.2"])
    real_bus = can.Bus
    created = []

    def bus_factory(*args, **kwargs):
        bus = real_bus(*args, **kwargs)
        created.append(bus)
        # The harness opens the plant's bus first, then the controller's.
        return injector.controller_bus(bus) if len(created) == 2 else bus

    monkeypatch.setattr(can, "Bus", bus_factory)
    logging.disable(logging.WARNING)
    try:
        run_closed_loop(CONFIG, "sky-ra", TRACK, duration_s=2.5, seed=1, out_dir=tmp_path,
                        tap=injector, write_report=False)
    finally:
        logging.disable(logging.NOTSET)
    (report,) = fault_report(injector.faults, injector.status, run_end_s=2.5)
    assert report["detected_s"] <= 3 * P + 1e-9 and report["safe_or_degraded_s"] <= 4 * P + 1e-9
    assert DEBOUNCE - 1e-9 <= report["recovered_s"] <= DEBOUNCE + 3 * P + 1e-9
    refused = [s for s in injector.status if not s.on_wire]
    assert refused and all(1.0 <= s.t_s < 1.2 for s in refused)


# ------------------------------------------------------------------------------------------------
# fault_report on its own
# ------------------------------------------------------------------------------------------------
def _status(t, state, *flags):
    return StatusSample(t, state, 2, frozenset(flags))


def test_fault_report_timing_laws():
    A, S = ControllerState.ACTIVE, ControllerState.SAFE
    status = [_status(0.99, A), _status(1.00, A), _status(1.01, A, "FaultStrutTimeout"),
              _status(1.02, S, "FaultStrutTimeout"), _status(1.50, S), _status(1.60, S),
              _status(1.70, A)]
    (r,) = fault_report([parse_fault("loss-strut@1.0+0.5")], status)
    assert (r["detected_s"], r["safe_or_degraded_s"], r["recovered_s"]) == \
        pytest.approx((0.01, 0.02, 0.2))
    assert r["worst_state"] == "SAFE" and r["end"] == 1.5 and r["flag"] == "FaultStrutTimeout"
    # A fault the controller never noticed: nothing detected, nothing to recover from.
    (quiet,) = fault_report([parse_fault("loss-strut@1.0+0.5")], [_status(t, A) for t in (1.0, 1.6)])
    assert quiet["detected_s"] is None and quiet["recovered_s"] is None and quiet["worst_state"] == "ACTIVE"

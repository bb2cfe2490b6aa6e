"""runner.py in-process on the virtual bus (frame trigger, ASC log with its sidecar, foreign
frames in the summary) and the rcmap CLI's refusal paths."""
from __future__ import annotations

import json
import logging
import signal
import threading
import uuid

import can
import pytest

from firmware_py import runner
from firmware_py.canlog import meta_path
from firmware_py.codec import DAMPER_CMD, SUSP_STATUS, FrameEncoder
from firmware_py.kinematics import cli as rcmap_cli


@pytest.fixture
def restore_process_state():
    """runner.main installs signal handlers and its own log handler: put both back."""
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    logger = logging.getLogger("firmware_py")
    saved = (logger.handlers[:], logger.level, logger.propagate)
    yield
    for s, h in handlers.items():
        signal.signal(s, h)
    logger.handlers[:], logger.level, logger.propagate = saved


def test_frame_trigger_run_logs_what_it_sends_and_reports_foreign_frames(tmp_path, capsys,
                                                                        restore_process_state):
    channel = f"cov-run-{uuid.uuid4().hex[:8]}"
    log_path = tmp_path / "run.asc"
    stop = threading.Event()

    def foreign_node():
        encoder = FrameEncoder()
        with can.Bus(interface="virtual", channel=channel) as bus:
            while not stop.is_set():
                bus.send(can.Message(arbitration_id=0x7AB, data=b"\x01", is_extended_id=False))
                _, data = encoder.encode("SUSP_MODE_REQ", {"ModeReq": 0})
                bus.send(can.Message(arbitration_id=0x140, data=data, is_extended_id=False))
                stop.wait(0.02)

    sender = threading.Thread(target=foreign_node, daemon=True)
    sender.start()
    try:
        # --log-all: without it the bus's acceptance filters keep 0x7AB away from the controller
        code = runner.main(["--interface", "virtual", "--channel", channel, "--trigger", "frame",
                            "--duration", "0.4", "--log", str(log_path), "--log-all", "-q"])
    finally:
        stop.set()
        sender.join(timeout=2)
    assert code == 0
    out = capsys.readouterr().out
    assert "summary:" in out and "(ended by duration)" in out
    assert "ignored:    0x7AB x" in out
    assert "0x140 SUSP_MODE_REQ" in out
    with can.LogReader(str(log_path)) as reader:
        ids = [m.arbitration_id for m in reader]
    assert DAMPER_CMD in ids and SUSP_STATUS in ids and 0x7AB in ids
    meta = json.loads(meta_path(log_path).read_text())
    assert meta["event"] == "startup"
    assert meta["bus"]["interface"] == "virtual" and meta["bus"]["channel"] == channel
    assert meta["bus"]["source"] == "command line"


def test_unwritable_log_is_a_bus_error_exit(tmp_path, capsys, restore_process_state):
    blocker = tmp_path / "file"
    blocker.write_text("")
    code = runner.main(["--interface", "virtual", "--channel", f"cov-{uuid.uuid4().hex[:8]}",
                        "--duration", "0.05", "--log", str(blocker / "run.log"), "-q"])
    assert code == runner.EXIT_BUS_ERROR
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"error: cannot write frame log {blocker / 'run.log'}")


def test_fields_formatter_appends_the_structured_fields():
    formatter = runner.FieldsFormatter("%(message)s")
    record = logging.LogRecord("firmware_py.x", logging.INFO, __file__, 1, "hello", (), None)
    record.fields = {"event": "shadow", "n": 3}
    assert formatter.format(record) == "hello | event='shadow' n=3"


# ------------------------------------------------------------------------------------------
# python -m firmware_py rcmap
# ------------------------------------------------------------------------------------------
def test_rcmap_build_refuses_a_non_positive_step(tmp_path, capsys):
    assert rcmap_cli.main(["build", "-o", str(tmp_path / "m.npz"), "--step-mm", "0"]) == 2
    assert "--step-mm must be positive" in capsys.readouterr().err
    assert not (tmp_path / "m.npz").exists()


def test_rcmap_check_of_an_unreadable_map_is_exit_1(tmp_path, capsys):
    bogus = tmp_path / "bogus.npz"
    bogus.write_bytes(b"not a map")
    assert rcmap_cli.main(["check", "--map", str(bogus)]) == 1
    assert capsys.readouterr().err.startswith("error: ")
    assert rcmap_cli.main(["check", "--map", str(bogus), "--json"]) == 1
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    assert report["error"] and len(report["geometry_hash"]) == 64
    assert captured.err.startswith("error: ")


def test_rcmap_plot_of_an_unreadable_map_is_exit_1(tmp_path, capsys):
    bogus = tmp_path / "bogus.npz"
    bogus.write_bytes(b"not a map")
    assert rcmap_cli.main(["plot", "--map", str(bogus), "-o", str(tmp_path / "p.png")]) == 1
    assert "error: " in capsys.readouterr().err
    assert not (tmp_path / "p.png").exists()


def test_rcmap_needs_a_command(capsys):
    with pytest.raises(SystemExit) as info:
        rcmap_cli.main([])
    assert info.value.code == 2

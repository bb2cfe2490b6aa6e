"""``python -m firmware_py run`` as a process: SIGTERM, listen-only, broken config, unusable bus."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading

import can
import pytest

from firmware_py.codec import DAMPER_CMD, SUSP_STATUS, FrameDecoder
from firmware_py.config import load_config
from firmware_py.types import ControllerState

ENV = dict(os.environ, PYTHONUNBUFFERED="1")


def _run(*args, **kw):
    return subprocess.run([sys.executable, "-m", "firmware_py", "run", *args], capture_output=True,
                          text=True, timeout=60, env=ENV, **kw)


def _read_log(path):
    with can.LogReader(str(path)) as reader:
        return list(reader)


def test_sigterm_goes_safe_sends_fail_safe_and_exits_0(tmp_path):
    log = tmp_path / "run.log"
    proc = subprocess.Popen([sys.executable, "-m", "firmware_py", "run", "--interface", "virtual",
                             "--scenario", "demo", "--duration", "60", "--log", str(log)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    recovered = threading.Event()
    stderr_lines = []

    def watch():
        for line in proc.stderr:
            stderr_lines.append(line)
            if "SAFE -> " in line and "transition" in line:
                recovered.set()

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        # The demo's dropout sends the controller SAFE and back; stop it once it has recovered.
        assert recovered.wait(timeout=30), "".join(stderr_lines)
        proc.send_signal(signal.SIGTERM)
        stdout, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    watcher.join(timeout=5)
    assert proc.returncode == 0, "".join(stderr_lines)
    assert "summary" in stdout and "SIGTERM" in stdout
    messages = _read_log(log)
    decoder = FrameDecoder()
    commands = [m for m in messages if m.arbitration_id == DAMPER_CMD]
    statuses = [m for m in messages if m.arbitration_id == SUSP_STATUS]
    assert commands and statuses
    fail_safe = load_config().damper.fail_safe_current_A
    last = decoder.decode(DAMPER_CMD, bytes(commands[-1].data))
    assert [last[f"Current_{c}"] for c in ("FL", "FR", "RL", "RR")] == [pytest.approx(fail_safe)] * 4
    assert decoder.decode(SUSP_STATUS, bytes(statuses[-1].data))["State"] == ControllerState.SAFE
    states = {decoder.decode(SUSP_STATUS, bytes(m.data))["State"] for m in statuses}
    assert {ControllerState.ACTIVE, ControllerState.SAFE} <= states
    assert any(m.arbitration_id == 0x110 for m in messages)   # received frames are logged too


def test_listen_only_sends_nothing(tmp_path):
    log = tmp_path / "shadow.log"
    result = _run("--interface", "virtual", "--scenario", "demo", "--duration", "0.5",
                  "--listen-only", "--log", str(log))
    assert result.returncode == 0, result.stderr
    ids = {m.arbitration_id for m in _read_log(log)}
    assert 0x110 in ids and not ids & {DAMPER_CMD, SUSP_STATUS}
    assert "would send" in result.stdout


def test_broken_config_one_line_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[supervision]\ntimeout_cycles = 0\n")
    result = _run("--config", str(bad), "--interface", "virtual", "--duration", "0.1")
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "supervision.timeout_cycles" in lines[0]
    assert "Traceback" not in result.stderr


def test_unusable_bus_one_line_error():
    result = _run("--interface", "socketcan", "--channel", "nosuchcan9", "--duration", "0.1")
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "nosuchcan9" in lines[0]

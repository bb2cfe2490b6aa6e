"""HIL over a real Linux SocketCAN stack (vcan0): plant and controller as separate processes.

The ``socketcan``-marked tests need a vcan0: inside the qemu VM of ``hil.vcan_vm``
(``SUSP_IN_VCAN_VM=1``) or on a host whose kernel has one (``native_vcan_available``); elsewhere
they skip. ``test_socketcan_suite_in_vm`` (host side, not marked) boots the VM once and runs
them there. The plant's numba kernels are cached in ``plant_sim/__pycache__``, which the guest
shares; the guest CPU under TCG is not the host's, so both sides compile for
``NUMBA_CPU_NAME=generic`` (the host first, so the guest only loads the cache).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import can
import pytest

from hil import vcan_vm

REPO_ROOT = Path(__file__).resolve().parents[1]
CHANNEL = "vcan0"
GENERIC_CPU = {"NUMBA_CPU_NAME": "generic"}
VM_TIMEOUT_S = 480.0


def _vcan_here() -> bool:
    return os.environ.get(vcan_vm.IN_VM_ENV) == "1" or vcan_vm.native_vcan_available(CHANNEL)


needs_vcan = pytest.mark.skipif(not _vcan_here(), reason="no vcan0 here (runs inside the vcan VM)")


@pytest.mark.socketcan
@needs_vcan
def test_lockstep_processes_over_vcan0_lose_nothing_and_log_for_can_utils(tmp_path):
    from firmware_py.codec import DAMPER_CMD, IMU_ACCEL, IMU_RATE, STRUT_POS, SUSP_MODE_REQ
    out = tmp_path / "run"
    duration = 2.0
    run = subprocess.run([sys.executable, "-m", "hil", "run", "--bus", "socketcan", "--channel", CHANNEL,
                          "--controller", "sky-ra", "--track", "iso-smooth", "--duration", repr(duration),
                          "--out", str(out)], capture_output=True, text=True, timeout=400)
    assert run.returncode == 0, run.stdout + run.stderr + (out / "processes.log").read_text()
    metrics = json.loads((out / "metrics.json").read_text())
    n = round(duration / 0.01)
    plant = metrics["processes"]["plant"]
    assert plant["cycles"] == n and plant["command_timeouts"] == 0, metrics["processes"]
    assert plant["damper_cmd_accepted"] == n and plant["damper_cmd_discarded"] == 0
    assert metrics["processes"]["lockstep_sets"] == {"complete": n, "incomplete": 0, "resyncs": 0}
    sensor_ids = {STRUT_POS, IMU_ACCEL, IMU_RATE, SUSP_MODE_REQ}
    on_bus = [bytes(m.data) for m in can.LogReader(str(out / "can.log")) if m.arbitration_id in sensor_ids]
    at_controller = [bytes(m.data) for m in can.LogReader(str(out / "controller.log"))
                     if m.arbitration_id in sensor_ids]
    assert len(on_bus) == plant["sensor_frames_sent"] == 3 * n + n // 10
    assert sorted(at_controller) == sorted(on_bus)
    commands = [m for m in can.LogReader(str(out / "can.log")) if m.arbitration_id == DAMPER_CMD]
    assert len(commands) == n + 1                  # one per cycle and the fail-safe at shutdown
    assert metrics["states"].get("ACTIVE", 0.0) > 0.99
    # can-utils reads the capture (candump -L format): log2asc converts every frame
    if shutil.which("log2asc"):
        asc = tmp_path / "can.asc"
        conv = subprocess.run(["log2asc", "-I", str(out / "can.log"), "-O", str(asc), CHANNEL],
                              capture_output=True, text=True, timeout=60)
        assert conv.returncode == 0, conv.stderr
        frame_lines = [line for line in asc.read_text().splitlines() if " Rx " in line or " Tx " in line]
        assert len(frame_lines) == metrics["frames"]["total"]


def _precompile_plant_for_generic_cpu() -> None:
    """One short plant run on the host with the guest's numba target, so the guest loads the
    kernels from the shared cache instead of compiling them under emulation."""
    probe = ("from firmware_py.config import load_config; from plant_sim.tracks import make_track; "
             "from plant_sim.vehicle import VehiclePlant; c = load_config(); "
             "p = VehiclePlant(c, make_track('iso-smooth', 1, 10.0), 10.0, 1); p.sensor_frames(0.0); p.advance(0.05)")
    subprocess.run([sys.executable, "-c", probe], cwd=REPO_ROOT, env=dict(os.environ, **GENERIC_CPU),
                   check=True, timeout=600)


# Opt-in until its guest run fits the CI budget: the first measured run (with a second VM
# competing for the host's two CPUs) did not finish within VM_TIMEOUT_S.
OPT_IN_ENV = "SUSP_HIL_VM"


def test_socketcan_suite_in_vm():
    if os.environ.get(OPT_IN_ENV) != "1":
        pytest.skip(f"set {OPT_IN_ENV}=1 to boot the vcan VM for the HIL process tests")
    available, reason = vcan_vm.vm_available()
    if not available:
        pytest.skip(reason)
    _precompile_plant_for_generic_cpu()
    scratch = Path(tempfile.mkdtemp(prefix=".vcan-hil-", dir=REPO_ROOT))
    try:
        # No coverage or other host pytest options inside: they would slow the guest down and
        # apply thresholds meant for the whole suite to this subset.
        env = dict(GENERIC_CPU, PYTEST_ADDOPTS="", TMPDIR=str(scratch))
        result = vcan_vm.run_in_vm([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", "socketcan",
                                    "tests/test_socketcan_hil.py"], timeout_s=VM_TIMEOUT_S, workdir=REPO_ROOT,
                                   memory_mib=1024, env=env)
        report = f"status={result.status} rc={result.returncode} {result.detail}\n{result.output}"
        assert result.status == "ok" and result.returncode == 0, report
        assert " passed" in result.output and "skipped" not in result.output, report
        print(f"vcan VM HIL: boot {result.boot_s:.1f} s, total {result.total_s:.1f} s")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)

"""The plant shares the DBC with the controller and nothing else: importing plant_sim and
running it (sensor frames out, E2E-protected commands in, its CLI) loads no firmware_py module."""
from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

SHORT_RUN = r"""
import json, sys
import can
from plant_sim import codec
from plant_sim.tracks import make_track
from plant_sim.vehicle import VehiclePlant
for name in ("nominal", "mismatch"):
    plant = VehiclePlant(name, make_track("iso-rough", 1, 10.0), seed=1)
    encoder = codec.VehicleEncoder()
    for k in range(30):
        plant.sensor_frames(k * 0.01)
        frame_id, data = encoder.encode("DAMPER_CMD", {f"Current_{c}": 1.0 for c in ("FL", "FR", "RL", "RR")})
        plant.on_frame(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False), t_s=(k + 1) * 0.01)
    plant.advance(0.3)
    assert plant.stats["damper_cmd_accepted"] == 30, plant.stats
print(json.dumps(sorted(m for m in sys.modules if m == "firmware_py" or m.startswith("firmware_py."))))
"""


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def test_a_short_plant_run_loads_no_firmware_module():
    out = subprocess.run([sys.executable, "-c", SHORT_RUN], capture_output=True, text=True, env=_env(),
                         cwd=ROOT, timeout=600)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []


def test_the_plant_cli_loads_no_firmware_module():
    code = ("import runpy, sys, json\nsys.argv = ['plant_sim', 'modes', '--json', '--vehicle', 'mismatch']\n"
            "try:\n    runpy.run_module('plant_sim', run_name='__main__')\nexcept SystemExit as e:\n    assert not e.code\n"
            "print(json.dumps(sorted(m for m in sys.modules if m.startswith('firmware_py'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env(), cwd=ROOT,
                         timeout=600)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []


def test_no_plant_source_imports_the_controller():
    for path in sorted((ROOT / "plant_sim").rglob("*.py")):
        tree = ast.parse(path.read_text("utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            else:
                continue
            assert not any(n == "firmware_py" or n.startswith("firmware_py.") for n in names), (path, names)

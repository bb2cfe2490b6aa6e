"""Packaging: a lean base install, extras for the rest, one version, console scripts."""
from __future__ import annotations

import importlib.metadata
import json
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import firmware_py
from firmware_py import extras

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text("utf-8"))
LEAN_BASE = {"python-can", "cantools", "autosar-e2e", "numpy"}
HEAVY = ("numba", "llvmlite", "scipy", "matplotlib", "tqdm", "rich", "msgpack", "asammdf", "dask",
         "distributed")


def _name(requirement: str) -> str:
    return re.split(r"[\s<>=!~;\[]", requirement, maxsplit=1)[0].lower()


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def test_base_dependencies_are_the_lean_set():
    assert {_name(r) for r in PYPROJECT["project"]["dependencies"]} == LEAN_BASE


def test_every_optional_module_is_in_the_extra_the_error_names():
    optional = PYPROJECT["project"]["optional-dependencies"]
    for module, extra in extras.EXTRA_OF_MODULE.items():
        if module in ("llvmlite", "casadi"):            # numba's own dependency; not used yet
            continue
        assert module in {_name(r) for r in optional[extra]}, (module, extra)
    # the test command installs every extra the tests import
    test_extra = " ".join(optional["test"])
    for extra in ("sim", "monitor", "udp", "fleet"):
        assert extra in test_extra


def test_version_lives_in_one_place():
    project = PYPROJECT["project"]
    assert "version" not in project and "version" in project["dynamic"]
    assert PYPROJECT["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "firmware_py.__version__"}


def test_version_flag_matches_the_package_and_its_metadata():
    try:
        installed = importlib.metadata.version("susp-controller")
    except importlib.metadata.PackageNotFoundError:
        pytest.skip("susp-controller is not installed in this interpreter")
    assert installed == firmware_py.__version__
    for module, prog in (("firmware_py", "susp-controller"), ("hil", "susp-hil"), ("plant_sim", "susp-plant")):
        out = subprocess.run([sys.executable, "-m", module, "--version"], capture_output=True, text=True,
                             env=_env(), timeout=60)
        assert out.returncode == 0, out.stderr
        assert out.stdout.strip() == f"{prog} {firmware_py.__version__}"


def test_console_scripts_point_at_the_module_entry_points():
    scripts = PYPROJECT["project"]["scripts"]
    assert scripts == {"susp-controller": "firmware_py.__main__:main", "susp-hil": "hil.__main__:main",
                       "susp-plant": "firmware_py.extras:plant_main"}
    for target in scripts.values():
        module, func = target.split(":")
        assert callable(getattr(importlib.import_module(module), func))


# The controller's own paths, imported and run in a fresh interpreter: none of them may pull in a
# module of an extra (the base install has none of them).
CONTROLLER_PATH = r"""
import json, sys, tempfile, pathlib
from firmware_py.__main__ import main
out = pathlib.Path(tempfile.mkdtemp())
assert main(["run", "--interface", "virtual", "--scenario", "demo", "--duration", "0.3",
             "--log", str(out / "run.log"), "-q"]) == 0
assert main(["replay", str(out / "run.log"), "-o", str(out / "replay.log"), "--json"]) in (0, 1)
assert main(["service", "print"]) == 0
assert main(["config", "--schema"]) == 0
heavy = %r
print(json.dumps(sorted({m.split(".")[0] for m in sys.modules} & set(heavy))), file=sys.stderr)
"""


def test_run_replay_service_import_no_module_of_an_extra():
    out = subprocess.run([sys.executable, "-c", CONTROLLER_PATH % (HEAVY,)], capture_output=True,
                         text=True, env=_env(), timeout=120)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stderr.strip().splitlines()[-1]) == []


def test_missing_extra_is_one_line_naming_the_install(capsys):
    exc = ModuleNotFoundError("No module named 'scipy'", name="scipy")
    assert extras.report_missing_extra("'rcmap'", exc) == 2
    err = capsys.readouterr().err
    assert err == "error: 'rcmap' needs the [sim] extra: pip install 'susp-controller[sim]'\n"
    with pytest.raises(ModuleNotFoundError):           # a module no extra provides is a real bug
        extras.report_missing_extra("'run'", ModuleNotFoundError("x", name="firmware_py.nothing"))


def _without(tmp_path, module: str) -> dict:
    """An environment whose ``module`` cannot be imported: what a base install sees."""
    blocker = tmp_path / module
    blocker.mkdir()
    (blocker / "__init__.py").write_text(f"raise ModuleNotFoundError({f'No module named {module}'!r}, name={module!r})\n")
    return {**_env(), "PYTHONPATH": f"{tmp_path}{os.pathsep}{ROOT}"}


def test_udp_multicast_without_msgpack_names_the_udp_extra(tmp_path):
    out = subprocess.run([sys.executable, "-m", "firmware_py", "run", "--interface", "udp_multicast",
                          "--duration", "0.2", "-q"], capture_output=True, text=True,
                         env=_without(tmp_path, "msgpack"), timeout=60)
    assert out.returncode == 3, out.stderr
    assert "needs the [udp] extra: pip install 'susp-controller[udp]'" in out.stderr
    assert "Traceback" not in out.stderr


def test_a_verb_whose_extra_is_missing_exits_2_without_a_traceback(tmp_path):
    env = _without(tmp_path, "rich")
    out = subprocess.run([sys.executable, "-m", "firmware_py", "monitor", "--once"], capture_output=True,
                         text=True, env=env, timeout=60)
    assert out.returncode == 2
    assert out.stderr == "error: 'monitor' needs the [monitor] extra: pip install 'susp-controller[monitor]'\n"


def test_plant_script_without_the_sim_extra_is_one_line(tmp_path):
    # a process of its own: importing plant_sim with numba and scipy blocked, in this process,
    # would leave a second copy of its modules behind for the tests that follow
    env = _without(tmp_path, "numba")
    (tmp_path / "scipy").mkdir()
    (tmp_path / "scipy" / "__init__.py").write_text("raise ModuleNotFoundError('No module named scipy', name='scipy')\n")
    script = "import sys; from firmware_py import extras; sys.argv = ['susp-plant'] + sys.argv[1:]; sys.exit(extras.plant_main())"
    out = subprocess.run([sys.executable, "-c", script, "modes"], capture_output=True, text=True, env=env,
                         timeout=60)
    assert out.returncode == 2, out.stderr
    assert "needs the [sim] extra: pip install 'susp-controller[sim]'" in out.stderr
    assert "Traceback" not in out.stderr
    out = subprocess.run([sys.executable, "-c", script, "--version"], capture_output=True, text=True, env=env,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout == f"susp-plant {firmware_py.__version__}\n"


def test_plant_module_version_needs_no_sim_extra(tmp_path):
    env = _without(tmp_path, "numba")
    (tmp_path / "scipy").mkdir()
    (tmp_path / "scipy" / "__init__.py").write_text("raise ModuleNotFoundError('No module named scipy', name='scipy')\n")
    out = subprocess.run([sys.executable, "-m", "plant_sim", "--version"], capture_output=True, text=True,
                         env=env, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("susp-plant ") and out.stderr == ""
    out = subprocess.run([sys.executable, "-m", "plant_sim", "modes"], capture_output=True, text=True,
                         env=env, timeout=60)
    assert out.returncode == 2 and "needs the [sim] extra" in out.stderr and "Traceback" not in out.stderr


def test_output_into_a_closed_pipe_ends_quietly():
    proc = subprocess.Popen([sys.executable, "-m", "firmware_py", "config", "--schema"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env=_env())
    proc.stdout.close()                                # `| head` that has read enough
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 0
    assert "Traceback" not in err

"""The controller's damper map fitted to a damper dyno (firmware_py.damper_calibration)."""
from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware_py.config import load_config
from firmware_py.damper import DamperCharacteristic
from firmware_py.damper_calibration import (EXIT_BAD_INPUT, EXIT_NO_MAP, CalibrationInputError, calibrate,
                                            fit_map, main, read_dyno_csv)

ROOT = Path(__file__).resolve().parent.parent
MR = load_config().damper.motion_ratio


def _write(path: Path, rows, header=("current_A", "frequency_hz", "amplitude_m", "velocity_m_s", "force_N")):
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)
    return path


def _linear_dyno(path: Path, coefficients: dict[float, float]) -> Path:
    rows = []
    for current, c in coefficients.items():
        for f_hz, amp in ((1.0, 0.02), (5.0, 0.01)):
            t = np.arange(100) / 100 / f_hz
            v = 2 * np.pi * f_hz * amp * np.cos(2 * np.pi * f_hz * t)
            rows += [[current, f_hz, amp, repr(float(x)), repr(float(c * x))] for x in v]
    return _write(path, rows)


def test_a_linear_damper_is_recovered_exactly(tmp_path):
    truth = {0.0: 12000.0, 0.7: 20000.0, 1.4: 31000.0, 2.0: 38000.0}
    csv_path = _linear_dyno(tmp_path / "linear.csv", truth)
    out = tmp_path / "damper.toml"
    calibration, _ = calibrate(csv_path, out)
    assert calibration.current_A == list(truth)
    for fit, c in zip(calibration.fits, truth.values()):
        assert fit.coefficient_damper_Ns_per_m == pytest.approx(c, rel=1e-12)
        assert fit.rms_error_N == pytest.approx(0.0, abs=1e-8)
        assert fit.max_error_N == pytest.approx(0.0, abs=1e-8)
    # The written file is a configuration the controller loads, with that very map.
    damper = DamperCharacteristic.from_config(load_config(out).damper)
    for current, c in truth.items():
        assert damper.coefficient_damper(current) == pytest.approx(c, rel=1e-9)
    assert damper.current_for_damper_coefficient(25500.0) == pytest.approx(1.05, rel=1e-9)


@pytest.fixture(scope="module")
def plant_dyno(tmp_path_factory):
    from plant_sim.damper import load_plant_damper  # noqa: PLC0415
    from plant_sim.dyno import sweep, write_csv  # noqa: PLC0415
    strokes = sweep(load_plant_damper(), currents=(0.0, 0.5, 1.0, 2.0))
    path = tmp_path_factory.mktemp("dyno") / "damper_dyno.csv"
    write_csv(strokes, path)
    return path, strokes


def test_round_trip_dyno_calibrate_reproduces_the_dyno(plant_dyno, tmp_path):
    path, strokes = plant_dyno
    out = tmp_path / "damper.toml"
    calibration, _ = calibrate(path, out)
    fitted = DamperCharacteristic.from_config(load_config(out).damper)
    for fit in calibration.fits:
        mine = [s for s in strokes if s.current_A == fit.current_A]
        v = np.concatenate([s.samples[:, 2] for s in mine])
        f = np.concatenate([s.samples[:, 3] for s in mine])
        c = fitted.coefficient_damper(fit.current_A)
        # Energy: the fitted viscous damper dissipates what the dyno measured (least squares is
        # the equivalent viscous damping), to the CSV's 9 significant digits.
        assert np.sum(c * v * v) == pytest.approx(np.sum(f * v), rel=1e-6)
        # Mean force magnitude within 10 %: what a linear map can do for a degressive,
        # asymmetric damper (the fit error says the rest).
        assert np.mean(np.abs(c * v)) == pytest.approx(np.mean(np.abs(f)), rel=0.10)
        assert fit.mean_abs_fitted_force_N == pytest.approx(np.mean(np.abs(c * v)), rel=1e-6)
        assert 0.0 < fit.rms_error_N <= fit.max_error_N
        assert fit.relative_rms_error < 0.35
    # And the map is that of the plant's damper, not a copy of the controller's default one.
    shipped = DamperCharacteristic.from_config(load_config().damper)
    ratios = [fitted.coefficient_wheel(i) / shipped.coefficient_wheel(i) for i in calibration.current_A]
    assert all(0.8 < r < 1.2 for r in ratios)
    assert max(abs(r - 1.0) for r in ratios) > 1e-3


def test_cli_reports_per_current_and_writes_a_loadable_file(plant_dyno, tmp_path, capsys):
    path, _ = plant_dyno
    out = tmp_path / "fitted.toml"
    assert main([str(path), "-o", str(out)]) == 0
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    assert "RMS err N" in lines[1] and "max err N" in lines[1]
    assert len([line for line in lines if line.strip().startswith(("0.000", "0.500", "1.000", "2.000"))]) == 4
    assert lines[-1].startswith("overall: RMS error")
    assert f"wrote {out}" in captured.err
    assert load_config(out).damper.current_A == (0.0, 0.5, 1.0, 2.0)
    # Without -o the section goes to stdout; --json gives the fit as data.
    assert main([str(path)]) == 0
    assert "[damper]" in capsys.readouterr().out
    assert main([str(path), "--json", "--motion-ratio", "0.7"]) == 0
    import json  # noqa: PLC0415
    data = json.loads(capsys.readouterr().out.split("\n\n")[0])
    assert data["motion_ratio"] == 0.7 and len(data["fits"]) == 4


@pytest.mark.parametrize("content, message", [
    (None, "no such file"),
    ("", "is empty"),
    ("current_A,speed,force_N\n0,1,2\n", "lacks column(s) velocity_m_s"),
    ("current_A,velocity_m_s,force_N\n", "no data rows"),
    ("current_A,velocity_m_s,force_N\n0,0.1,abc\n", "line 2: force_N = 'abc' is not a number"),
    ("current_A,velocity_m_s,force_N\n0,0.1,nan\n", "is not finite"),
    ("current_A,velocity_m_s,force_N\n0,0.1,100\n0,0.2,200\n", "1 current step(s)"),
    ("current_A,velocity_m_s,force_N\n0,0,100\n1,0.2,200\n", "every velocity is 0"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, content, message):
    path = tmp_path / "dyno.csv"
    if content is not None:
        path.write_text(content)
    assert main([str(path)]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and message in err
    assert "Traceback" not in err
    with pytest.raises(CalibrationInputError):
        main([str(path), "-v"])


def test_a_directory_and_binary_file_are_bad_input(tmp_path, capsys):
    assert main([str(tmp_path)]) == EXIT_BAD_INPUT
    assert "is a directory" in capsys.readouterr().err
    blob = tmp_path / "blob.csv"
    blob.write_bytes(b"\xff\xfe\x00\x01")
    assert main([str(blob)]) == EXIT_BAD_INPUT
    assert "not a UTF-8" in capsys.readouterr().err


def test_a_map_that_does_not_increase_is_refused_with_exit_3(tmp_path, capsys):
    path = _linear_dyno(tmp_path / "flat.csv", {0.0: 20000.0, 1.0: 15000.0})
    assert main([str(path), "-o", str(tmp_path / "x.toml")]) == EXIT_NO_MAP
    assert "does not increase from 0 A" in capsys.readouterr().err
    wrong_sign = _linear_dyno(tmp_path / "sign.csv", {0.0: -20000.0, 1.0: -5000.0})
    assert main([str(wrong_sign)]) == EXIT_NO_MAP
    assert "sign convention" in capsys.readouterr().err
    # A map the configuration refuses (its fail-safe current lies outside the fitted range).
    narrow = _linear_dyno(tmp_path / "narrow.csv", {0.0: 10000.0, 0.5: 20000.0})
    assert main([str(narrow), "-o", str(tmp_path / "narrow.toml")]) == EXIT_NO_MAP
    assert "does not load as a configuration" in capsys.readouterr().err
    assert main([str(narrow), "--motion-ratio", "-1"]) == EXIT_BAD_INPUT


def test_fit_needs_the_data_not_the_order():
    rng = np.random.default_rng(3)
    from firmware_py.damper_calibration import DynoData  # noqa: PLC0415
    current = np.repeat([0.0, 1.0, 2.0], 50)
    v = rng.normal(0.0, 0.3, current.size)
    f = np.interp(current, [0, 1, 2], [1e4, 2e4, 3e4]) * v
    a = fit_map(DynoData(current, v, f, "x"), MR)
    order = rng.permutation(current.size)
    b = fit_map(DynoData(current[order], v[order], f[order], "x"), MR)
    assert a.coefficient_wheel_Ns_per_m == pytest.approx(b.coefficient_wheel_Ns_per_m, rel=1e-12)


def test_python_m_firmware_py_calibrate_damper(tmp_path):
    path = _linear_dyno(tmp_path / "linear.csv", {0.0: 12000.0, 2.0: 38000.0})
    done = subprocess.run([sys.executable, "-m", "firmware_py", "calibrate-damper", str(path), "-o",
                           str(tmp_path / "d.toml")], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "d.toml").exists()
    missing = subprocess.run([sys.executable, "-m", "firmware_py", "calibrate-damper", str(tmp_path / "no.csv")],
                             capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert missing.returncode == EXIT_BAD_INPUT
    assert missing.stderr.count("\n") == 1 and "Traceback" not in missing.stderr
    assert read_dyno_csv(path).current_A.size == 400

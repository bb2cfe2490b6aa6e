"""``python -m hil``: verbs, argument checks, the guarded delegation to other modules."""
from __future__ import annotations

import json

import pytest

import hil.__main__ as cli


def test_help_lists_every_verb(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for verb in ("run", "compare", "demo", "vcan-vm", "bench"):
        assert verb in out


def test_missing_delegated_module_is_a_clear_error(monkeypatch, capsys):
    monkeypatch.setitem(cli.DELEGATED, "bench", ("hil.no_such_module_for_test", "x"))
    assert cli.main(["bench"]) == 2
    assert "hil.no_such_module_for_test" in capsys.readouterr().err


def test_unknown_controller_is_refused(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["run", "--controller", "ground-hook", "--track", "iso-rough", "--out", "x"])
    assert exc.value.code == 2


def test_run_verb_writes_metrics(tmp_path, capsys):
    assert cli.main(["run", "--controller", "passive-ride", "--track", "bump-sym", "--duration", "2",
                     "--out", str(tmp_path)]) == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["controller"] == "passive-ride" and metrics["duration_s"] == 2.0
    assert (tmp_path / "report.png").exists()


def test_an_unknown_vehicle_is_one_line_and_exit_2(tmp_path, capsys):
    assert cli.main(["run", "--controller", "passive", "--track", "bump-sym", "--vehicle", "no-such",
                     "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "nominal" in err and "\n" not in err
    assert not (tmp_path / "metrics.json").exists()


def test_run_on_the_mismatched_vehicle_says_so(tmp_path, capsys):
    assert cli.main(["run", "--controller", "passive", "--track", "bump-sym", "--duration", "2",
                     "--vehicle", "mismatch", "--out", str(tmp_path)]) == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["vehicle"] == "mismatch"
    # the heavier vehicle on the softer tires loads them more
    assert metrics["tire_static_kN"]["fl"] > 27.0 * 1.1


def test_a_trigger_without_realtime_is_one_line_and_exit_2(tmp_path, capsys):
    code = cli.main(["run", "--controller", "sky-ra", "--track", "iso-smooth", "--interface", "udp_multicast",
                 "--trigger", "sensor", "--out", str(tmp_path / "x")])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--realtime" in err[0]
    assert not (tmp_path / "x").exists()


def test_compare_refuses_an_unknown_case_and_a_bound_without_the_fixed_sweep(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["compare", "--cases", "iso-rough@10,no-such@1", "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert "unknown case no-such@1" in " ".join(capsys.readouterr().err.split())
    pytest.importorskip("casadi")
    assert cli.main(["compare", "--bound", "--fixed-currents", "none", "--cases", "bump-sym@8",
                     "--out", str(tmp_path)]) == 2
    assert "--bound needs the fixed sweep" in capsys.readouterr().err

"""``fixed:CURRENT_A``: the plant's own damper held at a constant current, and the best-fixed
baseline of ``hil compare``."""
from __future__ import annotations

import json

import numpy as np
import pytest

from firmware_py.config import load_config
from hil import compare
from hil.harness import check_controller, fixed_controller, fixed_current_of, plant_damper_for


def test_fixed_spec_parses_and_bad_ones_name_the_fix():
    assert fixed_current_of("fixed:1.25") == 1.25
    assert fixed_current_of("sky-ra") is None
    assert fixed_controller(0.5) == "fixed:0.5" and fixed_controller(2.0) == "fixed:2"
    assert check_controller("fixed:0") == "fixed:0"
    assert plant_damper_for("fixed:1") == "semi-active" and plant_damper_for("passive") == "passive"
    with pytest.raises(ValueError, match="e.g. fixed:1.2"):
        check_controller("fixed:soft")
    with pytest.raises(ValueError, match="finite number >= 0"):
        check_controller("fixed:-1")
    with pytest.raises(ValueError, match="drivers hold 0 ... 2 A"):
        check_controller("fixed:2.5")
    with pytest.raises(ValueError, match="unknown controller 'skyhook'"):
        check_controller("skyhook")


def _run(heave, pitch=0.5, roll=1.0, dtl=5.0):
    return {"heave_rms": heave, "pitch_rms": pitch, "roll_rms": roll, "dtl_rms_max_kN": dtl,
            "lift_off": False, "lift_off_s": 0.0}


def test_best_fixed_is_the_sweeps_lowest_heave_and_targets_use_it():
    sweep = {"fixed:0": _run(1.5, pitch=0.4), "fixed:1": _run(1.2, pitch=0.6), "fixed:2": _run(1.3, pitch=0.7)}
    results = {"iso-rough@10": {**sweep, "sky-ra": _run(1.0)},
               "iso-smooth@15": {**sweep, "sky-ra": _run(1.1)},
               "nf-pitch": {**sweep, "sky-ra": _run(1.0, pitch=0.45)}}
    compare.add_best_fixed(results, ("fixed:0", "fixed:1", "fixed:2"))
    assert results["iso-rough@10"]["best-fixed"]["best_fixed_controller"] == "fixed:1"
    assert results["iso-rough@10"]["best-fixed"]["heave_rms"] == 1.2
    targets = {t["name"]: t for t in compare.best_fixed_targets(results)}
    rough = targets["heave_vs_best_fixed_iso_rough_10"]
    assert rough["value"] == pytest.approx(1.0 / 1.2) and rough["pass"] is True
    smooth = targets["heave_vs_best_fixed_iso_smooth_15"]
    assert smooth["value"] == pytest.approx(1.1 / 1.2) and smooth["pass"] is False
    # On a natural-frequency track the comparison is in the excited mode's metric, against the
    # fixed setting best in it (here fixed:0, not the heave-best fixed:1).
    pitch = targets["pitch_rms_vs_best_fixed_nf_pitch"]
    assert "fixed:0" in pitch["description"] and pitch["value"] == pytest.approx(0.45 / 0.4)
    assert pitch["pass"] is False
    assert targets["heave_rms_vs_best_fixed_nf_heave"]["pass"] is None   # not run
    md = compare.best_fixed_markdown(results)
    assert "| iso-rough@10 | fixed:1 | 1.2 |" in md


def test_ties_go_to_the_lower_current():
    runs = {"fixed:2": _run(1.0), "fixed:0.5": _run(1.0), "passive": _run(0.1)}
    assert compare.best_fixed(runs)[0] == "fixed:0.5"
    assert compare.best_fixed({"passive": _run(0.1)}) is None


def test_a_fixed_run_holds_its_current_and_has_no_controller_on_the_bus(tmp_path):
    from hil.harness import run_closed_loop  # noqa: PLC0415
    from hil.record import read_bus_trace  # noqa: PLC0415
    config = load_config()
    metrics = run_closed_loop(config, "fixed:1.5", "iso-rough", 10.0, 3.0, 1, out_dir=tmp_path, write_report=False)
    assert metrics["controller"] == "fixed:1.5"
    assert json.loads((tmp_path / "metrics.json").read_text())["heave_rms"] == metrics["heave_rms"]
    trace = read_bus_trace(tmp_path / "can.log", 0.0)
    assert trace.cmd_t.size == 0
    soft = run_closed_loop(config, "fixed:0", "iso-rough", 10.0, 3.0, 1, out_dir=tmp_path / "soft",
                           write_report=False)
    # The setting is the plant damper's: another current, another ride.
    assert soft["heave_rms"] != metrics["heave_rms"]
    assert np.isfinite(soft["heave_rms"])
    with pytest.raises(ValueError, match="virtual bus"):
        run_closed_loop(config, "fixed:1", "iso-rough", 10.0, 1.0, 1, bus="udp_multicast", out_dir=tmp_path / "x")


def test_hil_cli_refuses_a_bad_fixed_spec(capsys):
    from hil.__main__ import main  # noqa: PLC0415
    with pytest.raises(SystemExit) as exc:
        main(["run", "--controller", "fixed:9", "--track", "iso-rough", "--out", "unused"])
    assert exc.value.code == 2
    assert "drivers hold 0 ... 2 A" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["compare", "--out", "unused", "--fixed-currents", "0,x"])
    assert "give currents in A" in capsys.readouterr().err
    assert main(["compare", "--out", "unused", "--fixed-currents", "0,7"]) == 2
    assert "--fixed-currents" in capsys.readouterr().err

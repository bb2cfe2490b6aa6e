"""The comparison's bookkeeping: reference data file, case list, targets, tables."""
from __future__ import annotations

import copy

import pytest

from hil import compare
from hil.reference import TABLE_METRICS, load_reference, reference_value


def _run(heave, roll=1.0, seat_z=1.0, lift=False):
    return {"heave_rms": heave, "pitch_rms": 0.5, "roll_rms": roll,
            "aw_cg": {"x": 0.1, "y": 0.2, "z": 0.3, "total": 0.4},
            "aw_seat": {"x": 0.1, "y": 0.2, "z": seat_z, "total": 0.4},
            "dtl_rms_max_kN": 5.0, "rattlespace_max_pct": 30.0,
            "lift_off": lift, "lift_off_s": 0.2 if lift else 0.0}


def _results(**over):
    rough = {"passive": _run(2.0, seat_z=2.0), "passive-ride": _run(1.5), "passive-handling": _run(1.8),
             "sky-cg": _run(0.9, roll=1.1), "sky-ra": _run(0.9, roll=1.0, seat_z=0.9),
             "comfort-ra": _run(0.85, roll=1.0, seat_z=0.85)}
    wash = {"passive": _run(0.5), "passive-ride": _run(0.4), "passive-handling": _run(0.45),
            "sky-cg": _run(0.1), "sky-ra": _run(0.1), "comfort-ra": _run(0.1)}
    res = {"iso-rough@10": rough, "washboard-asym@10": wash}
    for path, value in over.items():
        case, ctrl, key = path.split("__")
        res[case.replace("_at_", "@").replace("_", "-")][ctrl.replace("_", "-")][key] = value
    return res


def test_reference_file_has_every_table_case_and_note():
    ref = load_reference()
    assert set(ref["tables"]) == set(TABLE_METRICS) == set(ref["table_titles"])
    assert set(ref["cases"]) == {c.key for c in compare.CASES}
    assert "Hyvarinen 2004" in ref["source"]
    assert len(ref["notes"]) >= 3
    assert reference_value("5_heave_rms_m_s2", "iso-rough@10", "passive") == 2.0775
    assert reference_value("9_iso2631_weighted_rms_seat_m_s2", "iso-rough@10", "sky-ra")["z"] == 1.016
    assert reference_value("7_roll_rms_rad_s2", "nf-heave", "passive") is None


def test_every_reference_case_is_run_and_maps_to_a_track_speed():
    assert len(compare.CASES) == 12
    for case in compare.CASES:
        if case.key.startswith("nf-"):
            assert case.speed_kmh is None
        else:
            assert case.key.endswith(f"@{case.speed_kmh:g}")


def test_targets_pass_and_fail_on_their_limits():
    good = {t["name"]: t for t in compare.evaluate_targets(_results())}
    assert all(t["pass"] for t in good.values()), good
    assert good["heave_ratio_iso_rough_10"]["value"] == pytest.approx(0.45)
    assert good["heave_vs_best_passive_iso_rough_10"]["value"] == pytest.approx(0.6)

    bad = _results()
    bad["iso-rough@10"]["sky-ra"] = _run(1.45, roll=1.2, seat_z=1.2, lift=True)
    bad["washboard-asym@10"]["sky-ra"] = _run(0.2)
    verdicts = {t["name"]: t["pass"] for t in compare.evaluate_targets(bad)}
    assert not any(verdicts.values()), verdicts


def test_targets_are_not_applicable_without_the_runs():
    targets = compare.evaluate_targets({})
    assert targets and all(t["pass"] is None for t in targets)


def test_tables_hold_ours_reference_and_ratios():
    res = _results()
    md, data = compare.comparison_tables(res)
    cell = data["5_heave_rms_m_s2"]["iso-rough@10"]
    assert cell["passive"] == {"ours": 2.0, "reference": 2.0775}
    assert cell["sky-ra/passive"]["ours"] == pytest.approx(0.45)
    assert cell["sky-ra/passive"]["reference"] == pytest.approx(0.8752 / 2.0775)
    assert data["9_iso2631_weighted_rms_seat_m_s2.z"]["iso-rough@10"]["sky-ra"]["reference"] == 1.016
    assert "| iso-rough@10 |" in md and "Table 11" in md
    # passive-ride/-handling have no reference column
    assert cell["passive-ride"]["reference"] is None


def test_demo_table_lists_every_controller_per_case():
    text = compare.demo_table(copy.deepcopy(_results()))
    for name in compare.CONTROLLERS:
        assert name in text
    assert text.count("iso-rough@10") == 1


def test_demo_table_rates_every_controller_against_the_best_fixed_setting():
    results = copy.deepcopy(_results())
    for case, heave in (("iso-rough@10", (1.2, 1.0, 1.1)), ("washboard-asym@10", (0.3, 0.2, 0.25))):
        for current, h in zip((0.0, 0.5, 1.0), heave):
            results[case][f"fixed:{current:g}"] = _run(h)
    compare.add_best_fixed(results, ("fixed:0", "fixed:0.5", "fixed:1"))
    text = compare.demo_table(results)
    rough = text.split("washboard-asym@10")[0]
    assert "best-fixed (fixed:0.5)" in rough
    row = next(line for line in rough.splitlines() if line.strip().startswith("comfort-ra"))
    assert row.split()[-1] == "0.85"          # 0.85 / 1.0: heave against the best fixed setting


def test_robustness_table_puts_each_controller_on_both_vehicles():
    nominal = _results()
    mismatched = copy.deepcopy(nominal)
    for runs in mismatched.values():
        for run in runs.values():
            run["heave_rms"] *= 1.25
    mismatched["iso-rough@10"]["sky-ra"]["heave_rms"] = 0.9 * 1.5
    md, data = compare.robustness_table(nominal, mismatched)
    cell = data["iso-rough@10"]["sky-ra"]
    assert cell == {"nominal": 0.9, "mismatch": pytest.approx(1.35), "ratio": pytest.approx(1.5)}
    assert data["iso-rough@10"]["passive"]["ratio"] == pytest.approx(1.25)
    assert data["iso-rough@10"]["sky-ra/passive nominal"] == pytest.approx(0.45)
    assert data["iso-rough@10"]["sky-ra/passive mismatch"] == pytest.approx(1.35 / 2.5)
    assert "Robustness" in md and "| iso-rough@10 |" in md
    # a run missing on the mismatched vehicle is shown as missing, not as a number
    del mismatched["washboard-asym@10"]["sky-cg"]
    _, data = compare.robustness_table(nominal, mismatched)
    assert data["washboard-asym@10"]["sky-cg"]["mismatch"] is None


def test_the_mismatched_runs_have_their_own_directory(tmp_path):
    assert compare.run_dir(tmp_path, "iso-rough@10", "sky-ra") == tmp_path / "runs" / "iso-rough_at_10" / "sky-ra"
    assert compare.run_dir(tmp_path, "iso-rough@10", "sky-ra", "mismatch") == (
        tmp_path / "runs-mismatch" / "iso-rough_at_10" / "sky-ra")


def test_gap_closed_is_the_share_of_the_gap_between_best_fixed_and_bound():
    assert compare.gap_closed(1.0, 0.8, 0.6) == pytest.approx(0.5)
    assert compare.gap_closed(1.0, 0.6, 0.6) == pytest.approx(1.0)      # at the bound
    assert compare.gap_closed(1.0, 1.0, 0.6) == pytest.approx(0.0)      # no better than fixed
    assert compare.gap_closed(1.0, 1.2, 0.6) == pytest.approx(-0.5)     # worse than fixed
    assert compare.gap_closed(1.0, 0.8, 1.0) is None                    # no gap to close
    assert compare.gap_closed(1.0, 0.8, 1.1) is None
    assert compare.gap_closed(None, 0.8, 0.6) is None
    assert compare.gap_closed(1.0, None, 0.6) is None


def test_the_bound_row_gives_every_controller_its_gap_and_comfort_ra_its_target():
    results = copy.deepcopy(_results())
    for current, h in zip((0.0, 0.5, 1.0), (1.2, 1.0, 1.1)):
        results["iso-rough@10"][f"fixed:{current:g}"] = _run(h, seat_z=1.0)
    compare.add_best_fixed(results, ("fixed:0", "fixed:0.5", "fixed:1"))
    results["iso-rough@10"][compare.BOUND] = _run(0.8, seat_z=0.8)
    md = compare.gap_markdown(results)
    heave = md.split("seat Wk z:")[0]
    row = next(line for line in heave.splitlines() if line.startswith("| iso-rough@10"))
    # sky-cg, sky-ra 0.9 -> 50 %; comfort-ra 0.85 -> 75 %
    assert row.rstrip(" |").split(" | ")[-3:] == ["50 %", "50 %", "75 %"]
    assert "washboard-asym@10" not in md        # no bound there: no row
    (target,) = compare.gap_targets(results)
    assert target["value"] == pytest.approx(0.75) and target["pass"] is False
    results["iso-rough@10"]["comfort-ra"]["heave_rms"] = 0.82
    (target,) = compare.gap_targets(results)
    assert target["value"] == pytest.approx(0.9) and target["pass"] is True

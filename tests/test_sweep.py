"""hil sweep: the grid, its table identical on every executor, the Pareto front, usage errors."""
from __future__ import annotations

import itertools
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, strategies as st

from hil import sweep

ROOT = Path(__file__).resolve().parents[1]
GRID = """
controllers = ["sky-ra", "fixed:1.0"]
tracks = ["iso-rough"]
speeds_kmh = [10.0]
seeds = [1]
duration_s = 1.5
[parameters]
"controller.zeta_heave" = [0.4, 1.6]
"""


def test_overrides_nest_the_dotted_keys():
    assert sweep.overrides_of({"controller.zeta_heave": 1.0, "controller.comfort.x": 2, "damper.y": 3}) == {
        "controller": {"zeta_heave": 1.0, "comfort": {"x": 2}}, "damper": {"y": 3}}


def test_the_grid_is_every_combination_in_order(tmp_path):
    grid = sweep.parse_grid(GRID + '"controller.groundhook_zeta" = [0.0, 0.1, 0.2]\n')
    points = sweep.points_of(grid, tmp_path)
    assert len(points) == 2 * 3 * 2
    assert [p.index for p in points] == list(range(len(points)))
    assert len({p.out_dir for p in points}) == len(points)
    settings = [dict(p.setting) for p in points[::2]]
    assert settings == [{"controller.zeta_heave": a, "controller.groundhook_zeta": b}
                        for a, b in itertools.product((0.4, 1.6), (0.0, 0.1, 0.2))]
    assert points[0].config.controller.zeta_heave == 0.4
    assert points[-1].config.controller.groundhook_zeta == 0.2


@given(st.lists(st.tuples(st.floats(0, 10), st.floats(0, 10)), min_size=1, max_size=30))
def test_the_pareto_front_is_exactly_the_undominated_points(points):
    front = set(sweep.pareto_front(points))

    def dominates(a, b):
        return a[0] <= b[0] and a[1] <= b[1] and a != b

    for i, p in enumerate(points):
        assert (i in front) == (not any(dominates(q, p) for q in points))


def test_the_table_is_the_same_bytes_on_every_executor(tmp_path):
    pytest.importorskip("distributed")
    grid = sweep.parse_grid(GRID)
    tables, rows_of = {}, {}
    # (a process pool against this process: tests/test_fleet.py, tests/test_executor.py)
    for label, kwargs in {"here": dict(workers=1), "dask": dict(workers=2, scheduler="local")}.items():
        out = tmp_path / label
        rows_of[label] = sweep.run_sweep(grid, out, **kwargs)
        tables[label] = (out / "sweep.csv").read_bytes()
        assert len(rows_of[label]) == 4
    assert tables["here"] == tables["dask"]
    by = {(r["controller"], r["controller.zeta_heave"]): r for r in rows_of["here"]}
    # the gain acts on the controller and not on a fixed damper setting
    assert by[("fixed:1.0", 0.4)]["heave_rms"] == by[("fixed:1.0", 1.6)]["heave_rms"]
    assert by[("sky-ra", 0.4)]["heave_rms"] != by[("sky-ra", 1.6)]["heave_rms"]
    md = (tmp_path / "here" / "sweep.md").read_text("utf-8")
    assert "Pareto" in md and "| 3 |" in md
    assert (tmp_path / "here" / "pareto_iso-rough_10.png").stat().st_size > 0
    assert (tmp_path / "here" / "metric_vs_controller.zeta_heave.png").stat().st_size > 0


def test_a_failed_run_is_a_row_with_its_error_and_the_table_lists_it(tmp_path):
    from firmware_py.config import load_config

    grid = sweep.parse_grid(GRID)
    bad = sweep.Point(0, (("controller.zeta_heave", 0.4),), "sky-ra", "no-such-track", 10.0, 1, 1.0,
                      "nominal", load_config(), str(tmp_path / "runs" / "bad"))
    row = sweep.run_point(bad)
    assert "no-such-track" in row["error"] and "heave_rms" not in row
    good = {"index": 1, "controller.zeta_heave": 0.4, "controller": "sky-ra", "track": "iso-rough",
            "speed_kmh": 10.0, "seed": 1, "evaluated_s": 1.0,
            **{m: 1.0 for m, _ in sweep.METRICS}}
    info = sweep.write_outputs([row, good], grid, tmp_path)
    assert info["failed"] == 1 and info["runs"] == 2
    md = (tmp_path / "sweep.md").read_text("utf-8")
    assert "## Failed runs" in md and "no-such-track" in md
    assert (tmp_path / "sweep.csv").read_text("utf-8").count("\n") == 3


@pytest.mark.parametrize("text, needle", [
    ('controllers = ["sky-ra"]\ntracks = ["moon"]\n', "unknown track 'moon'"),
    ('controllers = ["warp-drive"]\ntracks = ["iso-rough"]\n', "unknown controller"),
    ('controllers = ["sky-ra"]\n', "'tracks' is missing"),
    ('controllers = ["sky-ra"]\ntracks = ["iso-rough"]\nvehicle = "tank"\n', "unknown vehicle 'tank'"),
    ('controllers = ["sky-ra"]\ntracks = ["iso-rough"]\nduration_s = -1\n', "duration_s = -1"),
    ('controllers = ["sky-ra"]\ntracks = ["iso-rough"]\nspeed = [1]\n', "unknown key(s) speed"),
    ('controllers = ["sky-ra"]\ntracks = ["iso-rough"]\n[parameters]\n"controller.zeta_heav" = [1.0]\n',
     "zeta_heav"),
    ('controllers = ["sky-ra"]\ntracks = ["iso-rough"]\n[parameters]\n"controller.zeta_heave" = [99.0]\n',
     "zeta_heave"),
])
def test_a_bad_grid_is_one_line_and_exit_2(tmp_path, text, needle):
    grid = tmp_path / "grid.toml"
    grid.write_text(text)
    proc = subprocess.run([sys.executable, "-m", "hil", "sweep", "--grid", str(grid), "--out",
                           str(tmp_path / "out")], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and needle in proc.stderr, proc.stderr

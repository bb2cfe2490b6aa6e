"""``python -m firmware_py rcmap build|check|plot``: the roll-centre map's tools."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from firmware_py.config import load_config

from .geometry import geometry_hash
from .linkage import KinematicsError
from .rcmap import AXLES, DEFAULT_STEP_M, MapData, RollCentreMap, build_map, check_map, default_map_path

# The targets of the map (issue "Suspension kinematics, roll-centre lookup map"): the check fails
# (exit 1) when a map misses them.
TARGET_MAX_RC_ERROR_MM = 1.0
TARGET_MAX_SYMMETRIC_RC_Y_MM = 0.01


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m firmware_py rcmap",
                                     description="Build, check or plot the roll-centre lookup map.")
    sub = parser.add_subparsers(dest="command", required=True)
    build = sub.add_parser("build", help="sample the direct kinematics into a map file")
    build.add_argument("--config", help="TOML file merged over the shipped defaults")
    build.add_argument("-o", "--output", help=f"map file (default: the shipped {default_map_path().name})")
    build.add_argument("--step-mm", type=float, default=DEFAULT_STEP_M * 1e3,
                       help="largest grid spacing of the strut deflection (default %(default)s mm)")
    build.add_argument("--seed", type=int, default=0, help="seed of the random error-check points")
    check = sub.add_parser("check", help="compare map lookups with the direct kinematics")
    check.add_argument("--config", help="TOML file merged over the shipped defaults")
    check.add_argument("--map", help="map file (default: the shipped one)")
    check.add_argument("--seed", type=int, default=1, help="seed of the random points")
    check.add_argument("--points", type=int, default=2000, help="random (left, right) points per axle")
    check.add_argument("--json", action="store_true", help="print the report as JSON")
    plot = sub.add_parser("plot", help="plot roll-centre height and lateral position over the grid")
    plot.add_argument("--config", help="TOML file merged over the shipped defaults")
    plot.add_argument("--map", help="map file (default: the shipped one)")
    plot.add_argument("-o", "--output", required=True, help="PNG file")
    return parser


def _load_map(path: str | None, geometry) -> RollCentreMap:
    return RollCentreMap.load(Path(path) if path else default_map_path(), geometry)


def _build(args) -> int:
    cfg = load_config(args.config)
    if not args.step_mm > 0.0:
        print("error: --step-mm must be positive", file=sys.stderr)
        return 2
    data = build_map(cfg.geometry, step_m=args.step_mm * 1e-3, seed=args.seed)
    data.metadata["config_source"] = cfg.source
    out = Path(args.output) if args.output else default_map_path()
    data.save(out)
    err = data.metadata["error"]
    grid = data.metadata["grid"]
    print(f"wrote {out}: geometry {data.metadata['geometry_hash'][:12]}..., "
          + ", ".join(f"{a} {grid[a]['nodes']} nodes [{grid[a]['min_m'] * 1e3:.0f}, {grid[a]['max_m'] * 1e3:.0f}] mm"
                      for a in AXLES)
          + f"; max RC error {err['max_rc_error_mm']:.4f} mm, max TC error {err['max_tc_error_mm']:.4f} mm")
    return 0


def _check(args) -> int:
    cfg = load_config(args.config)
    try:
        rc_map = _load_map(args.map, cfg.geometry)
    except KinematicsError as exc:
        if args.json:
            print(json.dumps({"error": str(exc), "geometry_hash": geometry_hash(cfg.geometry)}))
        print(f"error: {exc}", file=sys.stderr)
        return 1
    report = check_map(rc_map, cfg.geometry, seed=args.seed, random_points=args.points)
    report["targets"] = {"max_rc_error_mm": TARGET_MAX_RC_ERROR_MM,
                         "max_symmetric_rc_y_mm": TARGET_MAX_SYMMETRIC_RC_Y_MM}
    passed = (report["max_rc_error_mm"] <= TARGET_MAX_RC_ERROR_MM
              and report["max_symmetric_rc_y_mm"] <= TARGET_MAX_SYMMETRIC_RC_Y_MM)
    report["passed"] = passed
    if args.json:
        print(json.dumps(report, indent=2, sort_keys=True))
    else:
        print(f"map geometry {report['geometry_hash'][:12]}... ({report['points']} points)")
        print(f"  max RC error            {report['max_rc_error_mm']:.5f} mm (target <= {TARGET_MAX_RC_ERROR_MM})")
        print(f"  max |RC y|, symmetric   {report['max_symmetric_rc_y_mm']:.2e} mm "
              f"(target <= {TARGET_MAX_SYMMETRIC_RC_Y_MM})")
        print(f"  max TC error            {report['max_tc_error_mm']:.5f} mm")
        print(f"  max wheel travel error  {report['max_wheel_travel_error_mm']:.5f} mm")
        print(f"  max motion ratio error  {report['max_motion_ratio_error']:.2e}")
        print("PASS" if passed else "FAIL")
    return 0 if passed else 1


def _plot(args) -> int:
    import matplotlib  # noqa: PLC0415  (plotting only; not needed by the controller)
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    cfg = load_config(args.config)
    rc_map = _load_map(args.map, cfg.geometry)
    data: MapData = rc_map.data
    fig, axes = plt.subplots(2, 3, figsize=(15, 10), constrained_layout=True)
    for row, name in enumerate(AXLES):
        axle = getattr(cfg.geometry, name)
        ground_z = axle.TC[2]
        grid_mm = data.grids[name] * 1e3
        rc = data.rcs[name]
        height_mm = (rc[:, :, 2] - ground_z) * 1e3
        lateral_mm = rc[:, :, 1] * 1e3
        extent = (grid_mm[0], grid_mm[-1], grid_mm[0], grid_mm[-1])
        for col, (values, title, cmap) in enumerate(((height_mm, "RC height above ground [mm]", "viridis"),
                                                     (lateral_mm, "RC lateral position y [mm]", "coolwarm"))):
            ax = axes[row, col]
            # Rows of the table are the left deflection: show it on the x axis.
            im = ax.imshow(values.T, origin="lower", extent=extent, cmap=cmap, aspect="equal")
            levels = ax.contour(grid_mm, grid_mm, values.T, colors="k", linewidths=0.5, levels=12)
            ax.clabel(levels, fontsize=7, fmt="%.0f")
            for stop in (-axle.free_stroke_rebound_m * 1e3, axle.free_stroke_bump_m * 1e3):
                ax.axvline(stop, color="w", ls="--", lw=0.8)
                ax.axhline(stop, color="w", ls="--", lw=0.8)
            ax.set_xlabel("left strut deflection [mm] (compression +)")
            ax.set_ylabel("right strut deflection [mm]")
            ax.set_title(f"{name}: {title}")
            fig.colorbar(im, ax=ax, shrink=0.8)
        ax = axes[row, 2]
        diagonal = range(grid_mm.size)
        wheel = data.wheels[name]
        ax.plot(grid_mm, [height_mm[i, i] for i in diagonal], label="RC height, equal travel [mm]")
        antisym = [height_mm[i, grid_mm.size - 1 - i] for i in diagonal]
        ax.plot(grid_mm, antisym, label="RC height, left = -right [mm]")
        ax.plot(grid_mm, [lateral_mm[i, grid_mm.size - 1 - i] for i in diagonal], label="RC y, left = -right [mm]")
        ax.plot(grid_mm, wheel[:, 3] * 1e3, label="wheel travel [mm]")
        ax2 = ax.twinx()
        ax2.plot(grid_mm, wheel[:, 4], "k:", label="motion ratio")
        ax2.set_ylabel("motion ratio (strut / wheel travel)")
        ax.set_xlabel("left strut deflection [mm]")
        ax.set_title(f"{name}: sections through the map")
        ax.grid(True, lw=0.3)
        lines = ax.get_legend_handles_labels()
        lines2 = ax2.get_legend_handles_labels()
        ax.legend(lines[0] + lines2[0], lines[1] + lines2[1], fontsize=7, ncol=2, loc="upper center",
                  bbox_to_anchor=(0.5, -0.14))
    fig.suptitle(f"Roll-centre map, geometry {rc_map.geometry_hash[:12]}... "
                 "(dashed: free stroke; beyond it: end-stop margin)")
    fig.savefig(args.output, dpi=110)
    plt.close(fig)
    print(f"wrote {args.output}")
    return 0


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    try:
        return {"build": _build, "check": _check, "plot": _plot}[args.command](args)
    except KinematicsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1

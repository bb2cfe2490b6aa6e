"""The roll-centre lookup map ([T] §8, THEORY.md §3 "Lookup map").

Offline (numpy allowed): sample the direct kinematics over the whole possible strut stroke (free
stroke plus end-stop margin) of each axle. Per-wheel quantities depend on that wheel's deflection
only and are stored 1-D (left corner; the right corner is its mirror image): tire contact
(x, y, z), wheel travel, motion ratio. The roll centre depends on both wheels of an axle and is
stored on the 2-D (left, right) deflection grid. The file (npz) carries the geometry hash, the
grid, the units and the interpolation error measured against the direct kinematics.

Online (controller hot path, 100 Hz): linear / bilinear interpolation over plain Python lists
prepared at load time; with ``out=`` a lookup allocates no containers.
"""
from __future__ import annotations

import io
import json
import math
import zipfile
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .geometry import AxleGeometry, GeometryConfig, geometry_hash
from .linkage import KinematicsError, motion_ratio, roll_centre, solve_corner, wheel_travel

MAP_FORMAT = "susp-rcmap/1"
DEFAULT_MAP_RESOURCE = "rcmap.npz"
DEFAULT_STEP_M = 0.005
# Per-wheel columns of the 1-D tables.
WHEEL_COLUMNS = ("tc_x_m", "tc_y_m", "tc_z_m", "wheel_travel_m", "motion_ratio")
_NW = len(WHEEL_COLUMNS)
UNITS = {"deflection": "m, strut compression +", "rc": "m, body/CG coordinates (x, y, z)",
         "tc": "m, body/CG coordinates, left corner (right corner: y -> -y)",
         "wheel_travel": "m, bump +, 0 at design", "motion_ratio": "1, strut travel per wheel travel"}
AXLES = ("front", "rear")


def default_map_path() -> Path:
    return Path(str(resources.files("firmware_py.data").joinpath(DEFAULT_MAP_RESOURCE)))


class MapLookup:
    """Result of one lookup (reusable: pass it back as ``out``)."""
    __slots__ = ("rc_front", "rc_rear", "tc", "wheel_travel_m", "motion_ratio", "in_range")

    def __init__(self) -> None:
        self.rc_front = [0.0, 0.0, 0.0]
        self.rc_rear = [0.0, 0.0, 0.0]
        self.tc = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
        self.wheel_travel_m = [0.0, 0.0, 0.0, 0.0]
        self.motion_ratio = [0.0, 0.0, 0.0, 0.0]
        self.in_range = True

    def __repr__(self) -> str:
        return (f"MapLookup(rc_front={self.rc_front}, rc_rear={self.rc_rear}, tc={self.tc}, "
                f"wheel_travel_m={self.wheel_travel_m}, motion_ratio={self.motion_ratio}, "
                f"in_range={self.in_range})")


# ------------------------------------------------------------------------------------------
# Building (offline)
# ------------------------------------------------------------------------------------------
def axle_grid(axle: AxleGeometry, step_m: float = DEFAULT_STEP_M) -> np.ndarray:
    """Deflection nodes covering the whole possible stroke, spacing at most ``step_m``."""
    lo, hi = axle.deflection_min_m, axle.deflection_max_m
    n = max(2, int(math.ceil((hi - lo) / step_m - 1e-9)) + 1)
    return np.linspace(lo, hi, n)


def sample_axle(axle: AxleGeometry, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Direct kinematics on the grid: wheel table (n, 5) of the left corner, RC table (n, n, 3)."""
    left = [solve_corner(axle, float(d), +1) for d in grid]
    right = [solve_corner(axle, float(d), -1) for d in grid]
    wheel = np.array([(*p.TC, wheel_travel(axle, float(d)), motion_ratio(axle, float(d)))
                      for p, d in zip(left, grid)])
    rc = np.array([[roll_centre(pl, pr) for pr in right] for pl in left])
    return wheel, rc


_FIXED_ZIP_TIME = (1980, 1, 1, 0, 0, 0)


@dataclass
class MapData:
    """The arrays and metadata of a map file."""
    grids: dict[str, np.ndarray]
    wheels: dict[str, np.ndarray]
    rcs: dict[str, np.ndarray]
    metadata: dict[str, Any]

    def save(self, path: str | Path) -> None:
        arrays = {}
        for axle in AXLES:
            arrays[f"{axle}_deflection_m"] = self.grids[axle]
            arrays[f"{axle}_wheel"] = self.wheels[axle]
            arrays[f"{axle}_rc_m"] = self.rcs[axle]
        arrays["metadata_json"] = np.array(json.dumps(self.metadata, sort_keys=True))
        # Written member by member with a fixed zip timestamp so the same geometry always gives
        # a byte-identical file (np.savez stamps the current time into every member).
        with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
            for name in sorted(arrays):
                member = zipfile.ZipInfo(f"{name}.npy", date_time=_FIXED_ZIP_TIME)
                member.compress_type = zipfile.ZIP_DEFLATED
                buffer = io.BytesIO()
                np.lib.format.write_array(buffer, np.asanyarray(arrays[name]), allow_pickle=False)
                archive.writestr(member, buffer.getvalue())

    @classmethod
    def load(cls, path: str | Path) -> "MapData":
        try:
            with np.load(path, allow_pickle=False) as npz:
                metadata = json.loads(str(npz["metadata_json"]))
                if metadata.get("format") != MAP_FORMAT:
                    raise KinematicsError(f"{path}: not a roll-centre map of format {MAP_FORMAT} "
                                          f"(found {metadata.get('format')!r})")
                grids = {a: np.array(npz[f"{a}_deflection_m"]) for a in AXLES}
                wheels = {a: np.array(npz[f"{a}_wheel"]) for a in AXLES}
                rcs = {a: np.array(npz[f"{a}_rc_m"]) for a in AXLES}
        except (OSError, KeyError, ValueError) as exc:
            if isinstance(exc, KinematicsError):
                raise
            raise KinematicsError(f"cannot read roll-centre map {path}: {exc}") from None
        for a in AXLES:
            n = grids[a].shape[0]
            if wheels[a].shape != (n, _NW) or rcs[a].shape != (n, n, 3) or n < 2:
                raise KinematicsError(f"{path}: inconsistent array shapes for the {a} axle")
        return cls(grids, wheels, rcs, metadata)


def build_map(geometry: GeometryConfig, step_m: float = DEFAULT_STEP_M, seed: int = 0,
              random_points: int = 2000) -> MapData:
    """Sample the kinematics and measure the interpolation error of the result."""
    grids, wheels, rcs = {}, {}, {}
    for name in AXLES:
        axle = getattr(geometry, name)
        grids[name] = axle_grid(axle, step_m)
        wheels[name], rcs[name] = sample_axle(axle, grids[name])
    metadata = {
        "format": MAP_FORMAT,
        "geometry_hash": geometry_hash(geometry),
        "units": UNITS,
        "wheel_columns": list(WHEEL_COLUMNS),
        "interpolation": "linear (per wheel), bilinear (roll centre, index [left, right])",
        "grid": {a: {"min_m": float(grids[a][0]), "max_m": float(grids[a][-1]), "nodes": int(grids[a].size),
                     "step_m": float(grids[a][1] - grids[a][0])} for a in AXLES},
        "numpy": np.__version__,
    }
    data = MapData(grids, wheels, rcs, metadata)
    report = check_map(RollCentreMap(data, geometry), geometry, seed=seed, random_points=random_points)
    metadata["error"] = {k: report[k] for k in ("max_rc_error_mm", "max_tc_error_mm", "max_wheel_travel_error_mm",
                                                 "max_motion_ratio_error", "max_symmetric_rc_y_mm", "points")}
    metadata["error"]["measured_at"] = "cell centres and uniform random points over the whole grid"
    metadata["error"]["seed"] = seed
    return data


# ------------------------------------------------------------------------------------------
# Runtime lookup
# ------------------------------------------------------------------------------------------
class _AxleTable:
    """One axle's tables as Python lists of float tuples, one tuple per grid node (no numpy in
    the hot path; one index and one unpacking per node instead of an index per value)."""
    __slots__ = ("d0", "inv_step", "last", "n", "wheel", "rc")

    def __init__(self, grid: np.ndarray, wheel: np.ndarray, rc: np.ndarray) -> None:
        steps = np.diff(grid)
        if not np.allclose(steps, steps[0], rtol=1e-9, atol=0.0) or steps[0] <= 0.0:
            raise KinematicsError("roll-centre map grid must be uniform and increasing")
        self.n = int(grid.size)
        self.d0 = float(grid[0])
        self.inv_step = float((self.n - 1) / (grid[-1] - grid[0]))
        self.last = float(self.n - 1)
        # wheel[i]: the left corner's (tc x, y, z, travel, motion ratio) at node i;
        # rc[i * n + j]: the roll centre (x, y, z) at left node i, right node j
        self.wheel = [tuple(float(v) for v in row) for row in wheel]
        self.rc = [tuple(float(v) for v in node) for node in rc.reshape(-1, 3)]


class RollCentreMap:
    """Interpolated kinematics for the controller: roll centres, tire contacts, travel, MR."""

    def __init__(self, data: MapData, geometry: GeometryConfig | None = None) -> None:
        self.metadata = data.metadata
        self.geometry_hash = str(data.metadata.get("geometry_hash", ""))
        if geometry is not None and geometry_hash(geometry) != self.geometry_hash:
            raise KinematicsError(
                f"roll-centre map was built for geometry {self.geometry_hash[:12]}..., the configured "
                f"geometry is {geometry_hash(geometry)[:12]}...: rebuild it with `python -m firmware_py rcmap build`")
        self.data = data
        self._front = _AxleTable(data.grids["front"], data.wheels["front"], data.rcs["front"])
        self._rear = _AxleTable(data.grids["rear"], data.wheels["rear"], data.rcs["rear"])

    @classmethod
    def load(cls, path: str | Path, geometry: GeometryConfig) -> "RollCentreMap":
        return cls(MapData.load(path), geometry)

    @classmethod
    def load_default(cls, config: Any) -> "RollCentreMap":
        """The shipped map; refuses it when it was built for another geometry than ``config``'s."""
        return cls.load(default_map_path(), config.geometry)

    @property
    def grid(self) -> dict[str, dict[str, float]]:
        return self.metadata["grid"]

    def lookup(self, defl_fl: float, defl_fr: float, defl_rl: float, defl_rr: float,
               out: MapLookup | None = None) -> MapLookup:
        """Interpolate everything for four strut deflections (m, compression +).

        A deflection outside the grid (or NaN) is clamped to the grid edge and clears
        ``in_range``; the runtime treats that as FaultKinematics."""
        res = MapLookup() if out is None else out
        ok_front = _lookup_axle(self._front, defl_fl, defl_fr, res.rc_front, res.tc[0], res.tc[1],
                                res.wheel_travel_m, res.motion_ratio, 0)
        ok_rear = _lookup_axle(self._rear, defl_rl, defl_rr, res.rc_rear, res.tc[2], res.tc[3],
                               res.wheel_travel_m, res.motion_ratio, 2)
        res.in_range = ok_front and ok_rear
        return res


def _cell(t: _AxleTable, deflection: float) -> tuple[int, float, bool]:
    """Grid cell index, fraction within it, and whether the deflection lay on the grid (a value
    off the grid, or NaN, is clamped to the nearest edge)."""
    u = (deflection - t.d0) * t.inv_step
    ok = True
    if not u >= 0.0:  # below the grid, or NaN
        u, ok = 0.0, False
    elif u > t.last:
        u, ok = t.last, False
    i = int(u)
    if i >= t.n - 1:
        i = t.n - 2
    return i, u - i, ok


def _lookup_axle(t: _AxleTable, d_left: float, d_right: float, rc: list, tc_left: list, tc_right: list,
                 travel: list, ratio: list, k: int) -> bool:
    i, fl, ok_left = _cell(t, d_left)
    j, fr, ok_right = _cell(t, d_right)
    ok = ok_left and ok_right

    w = t.wheel
    a0, a1, a2, a3, a4 = w[i]
    b0, b1, b2, b3, b4 = w[i + 1]
    tc_left[0] = a0 + fl * (b0 - a0)
    tc_left[1] = a1 + fl * (b1 - a1)
    tc_left[2] = a2 + fl * (b2 - a2)
    travel[k] = a3 + fl * (b3 - a3)
    ratio[k] = a4 + fl * (b4 - a4)
    # Right corner: the mirror image of the left one at its own deflection.
    a0, a1, a2, a3, a4 = w[j]
    b0, b1, b2, b3, b4 = w[j + 1]
    tc_right[0] = a0 + fr * (b0 - a0)
    tc_right[1] = -(a1 + fr * (b1 - a1))
    tc_right[2] = a2 + fr * (b2 - a2)
    travel[k + 1] = a3 + fr * (b3 - a3)
    ratio[k + 1] = a4 + fr * (b4 - a4)

    nodes = t.rc
    i00 = i * t.n + j   # node (i, j); i + 1 is the next left node (stride n), j + 1 the next right
    i10 = i00 + t.n
    x00, y00, z00 = nodes[i00]
    x10, y10, z10 = nodes[i10]
    x01, y01, z01 = nodes[i00 + 1]
    x11, y11, z11 = nodes[i10 + 1]
    g = fl * fr
    rc[0] = x00 + fl * (x10 - x00) + fr * (x01 - x00) + g * (x11 - x10 - x01 + x00)
    rc[1] = y00 + fl * (y10 - y00) + fr * (y01 - y00) + g * (y11 - y10 - y01 + y00)
    rc[2] = z00 + fl * (z10 - z00) + fr * (z01 - z00) + g * (z11 - z10 - z01 + z00)
    return ok


# ------------------------------------------------------------------------------------------
# Checking against the direct kinematics
# ------------------------------------------------------------------------------------------
def _direct(axle: AxleGeometry, d_left: float, d_right: float):
    left = solve_corner(axle, d_left, +1)
    right = solve_corner(axle, d_right, -1)
    return roll_centre(left, right), left, right


def check_map(rc_map: RollCentreMap, geometry: GeometryConfig, seed: int = 0,
              random_points: int = 2000) -> dict[str, Any]:
    """Largest lookup errors against the direct kinematics at every cell centre of both axles and
    at ``random_points`` uniform random (left, right) pairs per axle over the whole grid."""
    rng = np.random.default_rng(seed)
    out = MapLookup()
    max_rc = max_tc = max_travel = max_ratio = max_sym = 0.0
    points = 0
    for index, name in enumerate(AXLES):
        axle = getattr(geometry, name)
        grid = rc_map.data.grids[name]
        centres = (grid[:-1] + grid[1:]) / 2.0
        # Per-wheel direct solutions at the cell centres, reused for every (left, right) pair.
        poses_l = [solve_corner(axle, float(d), +1) for d in centres]
        poses_r = [solve_corner(axle, float(d), -1) for d in centres]
        pairs = [(a, b, None) for a in range(centres.size) for b in range(centres.size)]
        randoms = rng.uniform(grid[0], grid[-1], size=(random_points, 2))
        pairs += [(float(dl), float(dr), True) for dl, dr in randoms]
        for a, b, is_random in pairs:
            if is_random:
                d_left, d_right = a, b
                rc_true, pose_l, pose_r = _direct(axle, d_left, d_right)
            else:
                d_left, d_right = float(centres[a]), float(centres[b])
                pose_l, pose_r = poses_l[a], poses_r[b]
                rc_true = roll_centre(pose_l, pose_r)
            defl = [0.0, 0.0, 0.0, 0.0]
            defl[2 * index], defl[2 * index + 1] = d_left, d_right
            rc_map.lookup(*defl, out=out)
            rc = out.rc_front if index == 0 else out.rc_rear
            max_rc = max(max_rc, math.dist(rc, rc_true))
            for corner, pose, d in ((2 * index, pose_l, d_left), (2 * index + 1, pose_r, d_right)):
                max_tc = max(max_tc, math.dist(out.tc[corner], pose.TC))
            points += 1
        for d in list(centres) + list(rng.uniform(grid[0], grid[-1], size=random_points)):
            d = float(d)
            defl = [0.0, 0.0, 0.0, 0.0]
            defl[2 * index] = defl[2 * index + 1] = d
            rc_map.lookup(*defl, out=out)
            rc = out.rc_front if index == 0 else out.rc_rear
            max_sym = max(max_sym, abs(rc[1]))
            max_travel = max(max_travel, abs(out.wheel_travel_m[2 * index] - wheel_travel(axle, d)))
            max_ratio = max(max_ratio, abs(out.motion_ratio[2 * index] - motion_ratio(axle, d)))
    return {
        "max_rc_error_mm": max_rc * 1e3,
        "max_tc_error_mm": max_tc * 1e3,
        "max_wheel_travel_error_mm": max_travel * 1e3,
        "max_motion_ratio_error": max_ratio,
        "max_symmetric_rc_y_mm": max_sym * 1e3,
        "points": points,
        "grid": rc_map.grid,
        "geometry_hash": rc_map.geometry_hash,
        "map_geometry_matches": rc_map.geometry_hash == geometry_hash(geometry),
    }

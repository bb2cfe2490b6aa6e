"""``python -m firmware_py calibrate-damper DYNO.csv [-o damper.toml]``: the controller's damper
map fitted to a damper dyno's measurement.

The controller models its damper as linear-viscous per coil current: F = c(I) v at the damper,
tabulated as the coefficient at the wheel, c_wheel = c MR0² (``[damper]`` of the configuration,
``firmware_py.damper``). A dyno CSV (``python -m plant_sim damper-dyno``; columns ``current_A``,
``velocity_m_s``, ``force_N``, any others ignored; velocity and force of one sign convention,
force resisting the motion) holds, per current step, force against velocity over several strokes.
Per current the least-squares coefficient c = argmin sum (F - c v)² = sum F v / sum v² is the
equivalent viscous damping: for strokes sampled evenly in time it dissipates the same energy as
the real damper over the dyno's strokes. What a linear map cannot follow (the bleed, blow-off,
rebound/compression asymmetry, hysteresis) is the fit error, reported per current as RMS and
maximum of F - c v.

The dyno's current steps become the map's breakpoints. ``-o FILE`` writes a ``[damper]`` section
that ``--config FILE`` merges over the shipped defaults; it is checked by loading it.

Exit codes: 0 written/reported, 2 bad input (missing file, wrong columns, values that are not
numbers, fewer than two currents), 3 the fit gives no usable map (coefficients not increasing
with current, or the file would not load). Errors are one line on stderr; ``-v`` shows the
traceback.
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from firmware_py.config import ConfigError, load_config

REQUIRED_COLUMNS = ("current_A", "velocity_m_s", "force_N")
EXIT_BAD_INPUT = 2
EXIT_NO_MAP = 3


class CalibrationInputError(ValueError):
    """The dyno file cannot be used (exit 2)."""


class CalibrationFitError(ValueError):
    """The fit gives no map the controller can use (exit 3)."""


@dataclass(frozen=True)
class DynoData:
    current_A: np.ndarray
    velocity_m_s: np.ndarray
    force_N: np.ndarray
    sha256: str


@dataclass(frozen=True)
class CurrentFit:
    current_A: float
    samples: int
    coefficient_damper_Ns_per_m: float
    coefficient_wheel_Ns_per_m: float
    rms_error_N: float
    max_error_N: float
    rms_force_N: float
    mean_abs_force_N: float
    mean_abs_fitted_force_N: float

    @property
    def relative_rms_error(self) -> float:
        return self.rms_error_N / self.rms_force_N if self.rms_force_N > 0.0 else 0.0


@dataclass(frozen=True)
class Calibration:
    fits: tuple[CurrentFit, ...]
    motion_ratio: float
    source: str
    source_sha256: str

    @property
    def current_A(self) -> list[float]:
        return [f.current_A for f in self.fits]

    @property
    def coefficient_wheel_Ns_per_m(self) -> list[float]:
        return [f.coefficient_wheel_Ns_per_m for f in self.fits]

    def to_dict(self) -> dict:
        return {"source": self.source, "source_sha256": self.source_sha256, "motion_ratio": self.motion_ratio,
                "fits": [{**f.__dict__, "relative_rms_error": f.relative_rms_error} for f in self.fits]}


def read_dyno_csv(path: str | Path) -> DynoData:
    """The three columns the fit needs, as float arrays."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise CalibrationInputError(f"{p}: no such file (give the CSV of python -m plant_sim damper-dyno)") from None
    except IsADirectoryError:
        raise CalibrationInputError(f"{p} is a directory: give the dyno CSV file inside it") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise CalibrationInputError(f"{p} is not a UTF-8 text CSV") from None
    reader = csv.reader(text.splitlines())
    header = next(reader, None)
    if not header:
        raise CalibrationInputError(f"{p} is empty: it needs a header with {', '.join(REQUIRED_COLUMNS)}")
    header = [h.strip() for h in header]
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise CalibrationInputError(f"{p} lacks column(s) {', '.join(missing)} (needs {', '.join(REQUIRED_COLUMNS)}; "
                                    f"has {', '.join(header)})")
    index = [header.index(c) for c in REQUIRED_COLUMNS]
    rows: list[tuple[float, float, float]] = []
    for line_no, row in enumerate(reader, start=2):
        if not row:
            continue
        values = []
        for col, i in zip(REQUIRED_COLUMNS, index):
            cell = row[i].strip() if i < len(row) else ""
            try:
                value = float(cell)
            except ValueError:
                raise CalibrationInputError(f"{p} line {line_no}: {col} = {cell!r} is not a number") from None
            if not math.isfinite(value):
                raise CalibrationInputError(f"{p} line {line_no}: {col} = {cell!r} is not finite")
            values.append(value)
        rows.append(tuple(values))
    if not rows:
        raise CalibrationInputError(f"{p} has a header but no data rows")
    data = np.array(rows)
    return DynoData(data[:, 0], data[:, 1], data[:, 2], hashlib.sha256(raw).hexdigest())


def fit_map(data: DynoData, motion_ratio: float, source: str = "") -> Calibration:
    """Per current step, the least-squares linear coefficient and its error."""
    currents = np.unique(data.current_A)
    if currents.size < 2:
        raise CalibrationInputError(f"{source or 'the dyno data'} holds {currents.size} current step(s); "
                                    "the map needs at least two")
    fits = []
    for current in currents:
        mask = data.current_A == current
        v, f = data.velocity_m_s[mask], data.force_N[mask]
        if not np.any(v != 0.0):
            raise CalibrationInputError(f"{source or 'the dyno data'}: at {current:g} A every velocity is 0, "
                                        "nothing to fit")
        (c,), *_ = np.linalg.lstsq(v[:, None], f, rcond=None)
        residual = f - c * v
        fits.append(CurrentFit(
            current_A=float(current), samples=int(mask.sum()), coefficient_damper_Ns_per_m=float(c),
            coefficient_wheel_Ns_per_m=float(c * motion_ratio ** 2),
            rms_error_N=float(np.sqrt(np.mean(residual ** 2))), max_error_N=float(np.max(np.abs(residual))),
            rms_force_N=float(np.sqrt(np.mean(f ** 2))), mean_abs_force_N=float(np.mean(np.abs(f))),
            mean_abs_fitted_force_N=float(np.mean(np.abs(c * v)))))
    calibration = Calibration(tuple(fits), float(motion_ratio), source, data.sha256)
    coeffs = calibration.coefficient_wheel_Ns_per_m
    for (i0, c0), (i1, c1) in zip(zip(currents, coeffs), zip(currents[1:], coeffs[1:])):
        if not c1 > c0:
            raise CalibrationFitError(f"the fitted coefficient does not increase from {i0:g} A ({c0:.1f}) to {i1:g} A "
                                      f"({c1:.1f} N s/m at the wheel): the controller's inverse map needs it to; "
                                      "check the dyno's current steps")
    if coeffs[0] <= 0.0:
        raise CalibrationFitError(f"the fitted coefficient at {currents[0]:g} A is {coeffs[0]:.1f} N s/m: "
                                  "force and velocity must share a sign convention (force resisting the motion)")
    return calibration


def _toml_list(values) -> str:
    return "[" + ", ".join(repr(round(float(v), 6)) for v in values) + "]"


def to_toml(calibration: Calibration) -> str:
    lines = ["# The controller's damper map, fitted by python -m firmware_py calibrate-damper",
             f"# to {calibration.source or 'a dyno CSV'} (sha256 {calibration.source_sha256[:16]}...):",
             "# per current, the least-squares viscous coefficient at the damper, times MR0^2.",
             "# Fit error per current (F - c v over the dyno's samples): RMS / max [N]",
             *(f"#   {f.current_A:6.3f} A: {f.rms_error_N:8.1f} / {f.max_error_N:8.1f}"
               f"  ({100 * f.relative_rms_error:.1f} % of the RMS force)" for f in calibration.fits),
             "# Use: --config THIS_FILE (merged over the shipped defaults).",
             "[damper]",
             f"current_A = {_toml_list(calibration.current_A)}",
             f"coefficient_wheel_Ns_per_m = {_toml_list(calibration.coefficient_wheel_Ns_per_m)}",
             f"motion_ratio = {calibration.motion_ratio!r}", ""]
    return "\n".join(lines)


def report(calibration: Calibration, previous=None) -> str:
    """A table of the fit per current; ``previous``: the configuration's current map to compare."""
    head = f"{'current A':>10} {'c damper':>10} {'c wheel':>10} {'RMS err N':>10} {'max err N':>10} {'rel RMS':>8}"
    if previous is not None:
        head += f" {'configured':>11}"
    lines = [f"damper map fitted to {calibration.source} (MR0 = {calibration.motion_ratio}), "
             "coefficients in N s/m", head]
    for f in calibration.fits:
        line = (f"{f.current_A:>10.3f} {f.coefficient_damper_Ns_per_m:>10.1f} {f.coefficient_wheel_Ns_per_m:>10.1f}"
                f" {f.rms_error_N:>10.1f} {f.max_error_N:>10.1f} {100 * f.relative_rms_error:>7.1f}%")
        if previous is not None:
            line += f" {previous.coefficient_wheel(f.current_A):>11.1f}"
        lines.append(line)
    rms_all = math.sqrt(sum(f.rms_error_N ** 2 * f.samples for f in calibration.fits)
                        / sum(f.samples for f in calibration.fits))
    lines.append(f"overall: RMS error {rms_all:.1f} N, max error {max(f.max_error_N for f in calibration.fits):.1f} N")
    return "\n".join(lines)


def calibrate(csv_path: str | Path, output: str | Path | None, config_path: str | None = None,
              motion_ratio: float | None = None) -> tuple[Calibration, str]:
    """Fit, check the result loads as a configuration, write it. Returns (fit, TOML text)."""
    from firmware_py.damper import DamperCharacteristic  # noqa: PLC0415
    config = load_config(config_path)
    mr = config.damper.motion_ratio if motion_ratio is None else float(motion_ratio)
    if not (mr > 0.0 and math.isfinite(mr)):
        raise CalibrationInputError(f"--motion-ratio must be a positive number (got {motion_ratio!r})")
    calibration = fit_map(read_dyno_csv(csv_path), mr, str(csv_path))
    text = to_toml(calibration)
    if output is not None:
        out = Path(output)
        out.write_text(text, "utf-8")
        try:
            fitted = load_config(out)
        except ConfigError as exc:
            raise CalibrationFitError(f"{out} does not load as a configuration: {exc}") from None
        DamperCharacteristic.from_config(fitted.damper)
    return calibration, text


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m firmware_py calibrate-damper",
                                     description="Fit the controller's current <-> coefficient map to a damper "
                                                 "dyno CSV by least squares and report the fit error.",
                                     epilog="exit codes: 0 ok, 2 bad input, 3 no usable map")
    parser.add_argument("dyno_csv", help="CSV with current_A, velocity_m_s, force_N (python -m plant_sim damper-dyno)")
    parser.add_argument("-o", "--output", help="write the fitted [damper] section here (else print it)")
    parser.add_argument("--config", help="configuration whose motion ratio and map to use (default: shipped)")
    parser.add_argument("--motion-ratio", type=float, help="MR0 for the wheel-side coefficient (default: the config's)")
    parser.add_argument("--json", action="store_true", help="print the fit as JSON instead of the table")
    parser.add_argument("-v", "--verbose", action="store_true", help="show tracebacks")
    return parser


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    try:
        calibration, text = calibrate(args.dyno_csv, args.output, args.config, args.motion_ratio)
        from firmware_py.damper import DamperCharacteristic  # noqa: PLC0415
        previous = DamperCharacteristic.from_config(load_config(args.config).damper)
    except (CalibrationInputError, ConfigError) as exc:
        if args.verbose:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except CalibrationFitError as exc:
        if args.verbose:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_NO_MAP
    if args.json:
        print(json.dumps(calibration.to_dict(), indent=1))
    else:
        print(report(calibration, previous))
    if args.output is not None:
        print(f"wrote {args.output} (use it with --config {args.output})", file=sys.stderr)
    else:
        print()
        print(text, end="")
    return 0

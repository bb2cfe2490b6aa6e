"""The plant's damper on a damper dyno: sinusoidal strokes at several frequencies and amplitudes
per current step, as a test bench measures a damper for its calibration.

Each stroke runs the damper model of ``plant_sim.damper`` (the very kernels of the vehicle's
integrator) at a constant valve current for ``SETTLE_CYCLES`` cycles, then records one cycle of
``SAMPLES_PER_CYCLE`` equally spaced samples. CSV columns (damper side, compression +, force
resisting the motion):

    current_A, frequency_hz, amplitude_m, time_s, displacement_m, velocity_m_s, force_N

``python -m plant_sim damper-dyno --out DIR`` writes ``DIR/damper_dyno.csv`` and
``DIR/damper_dyno.png`` (force against velocity per current, and the force-displacement loops).
Deterministic: the same damper file gives a bit-identical CSV.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plant_sim.damper import PlantDamper, bench_run

CSV_COLUMNS = ("current_A", "frequency_hz", "amplitude_m", "time_s", "displacement_m", "velocity_m_s", "force_N")
CURRENTS_A = tuple(0.25 * k for k in range(9))          # 0 ... 2 A
# Peak stroke velocities 0.03 ... 1.1 m/s: the damper speeds of smooth to rough terrain.
FREQUENCIES_HZ = (0.5, 1.5, 4.0, 7.0)
AMPLITUDES_M = (0.010, 0.025)
SETTLE_CYCLES = 3
SAMPLES_PER_CYCLE = 200
# Integration steps per recorded sample, at least; and the step never exceeds a tenth of the
# shortest force lag (~0.5 ms), whatever the stroke's period.
STEPS_PER_SAMPLE = 20
MAX_STEP_S = 5e-5


@dataclass(frozen=True)
class Stroke:
    current_A: float
    frequency_hz: float
    amplitude_m: float
    samples: np.ndarray     # (n, 4): time, displacement, velocity, force over one steady cycle

    @property
    def energy_per_cycle_J(self) -> float:
        """Work done on the damper over the recorded cycle (trapezoid of F dx over a closed loop)."""
        x, f = self.samples[:, 1], self.samples[:, 3]
        x_closed = np.append(x, x[0])
        f_closed = np.append(f, f[0])
        return float(np.sum(0.5 * (f_closed[1:] + f_closed[:-1]) * np.diff(x_closed)))


def run_bench(damper: PlantDamper, *, duration_s: float, h: float, amplitude_m: float = 0.0,
              frequency_hz: float = 0.0, velocity_m_s: float = 0.0, commands=((0.0, None),),
              initial_current_A: float | None = None) -> np.ndarray:
    """The damper alone under a prescribed stroke (``velocity_m_s`` drift plus a sinusoid);
    ``commands`` are (time the driver receives it, current) pairs, which act at the valve a dead
    time later, like the vehicle's drivers (a None current: the initial one). Returns (n, 5):
    t, displacement, velocity, force, valve current."""
    start = damper.deenergised_current_A if initial_current_A is None else float(initial_current_A)
    times = [-math.inf] + [t + damper.dead_time_s for t, _ in commands]
    values = [start] + [start if c is None else float(c) for _, c in commands]
    n_steps = int(round(duration_s / h))
    out = np.zeros((n_steps + 1, 5))
    state = np.array([0.0, start, 0.0])
    bench_run(damper.params(), damper.valve_natural_frequency_rad_s, h, n_steps, amplitude_m,
              2.0 * math.pi * frequency_hz, velocity_m_s, np.array(times), np.array(values), state, out)
    return out


def stroke(damper: PlantDamper, current_A: float, frequency_hz: float, amplitude_m: float, *,
           settle_cycles: int = SETTLE_CYCLES, samples_per_cycle: int = SAMPLES_PER_CYCLE) -> Stroke:
    """One steady sinusoidal stroke at a constant current (the valve settled at it)."""
    period = 1.0 / frequency_hz
    per_sample = max(STEPS_PER_SAMPLE, math.ceil(period / samples_per_cycle / MAX_STEP_S))
    n_cycle = samples_per_cycle * per_sample
    h = period / n_cycle
    out = run_bench(damper, duration_s=(settle_cycles + 1) * period, h=h, amplitude_m=amplitude_m,
                    frequency_hz=frequency_hz, initial_current_A=current_A)
    last = out[settle_cycles * n_cycle:(settle_cycles + 1) * n_cycle:per_sample]
    samples = np.column_stack([last[:, 0] - last[0, 0], last[:, 1], last[:, 2], last[:, 3]])
    return Stroke(float(current_A), float(frequency_hz), float(amplitude_m), samples)


def sweep(damper: PlantDamper, currents=CURRENTS_A, frequencies=FREQUENCIES_HZ,
          amplitudes=AMPLITUDES_M) -> list[Stroke]:
    return [stroke(damper, i, f, a) for i in currents for f in frequencies for a in amplitudes]


def write_csv(strokes: list[Stroke], path: Path) -> None:
    with open(path, "w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(CSV_COLUMNS)
        for s in strokes:
            for t, x, v, f in s.samples:
                writer.writerow([repr(s.current_A), repr(s.frequency_hz), repr(s.amplitude_m),
                                 f"{t:.9g}", f"{x:.9g}", f"{v:.9g}", f"{f:.9g}"])


def plot(strokes: list[Stroke], path: Path) -> None:
    import matplotlib  # noqa: PLC0415
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415
    currents = sorted({s.current_A for s in strokes})
    cmap = plt.get_cmap("viridis")
    fig, (ax_v, ax_x) = plt.subplots(1, 2, figsize=(13, 5.5))
    fastest = max(s.frequency_hz * s.amplitude_m for s in strokes)
    for s in strokes:
        colour = cmap(currents.index(s.current_A) / max(1, len(currents) - 1))
        loop = np.vstack([s.samples, s.samples[:1]])
        ax_v.plot(loop[:, 2], loop[:, 3] / 1e3, color=colour, lw=0.7)
        if s.frequency_hz * s.amplitude_m == fastest:
            ax_x.plot(loop[:, 1] * 1e3, loop[:, 3] / 1e3, color=colour, lw=0.9,
                      label=f"{s.current_A:g} A")
    ax_v.set_xlabel("damper velocity [m/s] (compression +)")
    ax_v.set_ylabel("damper force [kN] (resisting compression +)")
    ax_v.set_title("force-velocity, every stroke (colour: current)")
    ax_v.grid(True, alpha=0.3)
    ax_x.set_xlabel("displacement [mm]")
    ax_x.set_ylabel("damper force [kN]")
    ax_x.set_title("force-displacement loops, fastest stroke")
    ax_x.grid(True, alpha=0.3)
    ax_x.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_dyno(damper: PlantDamper, out_dir: Path) -> dict:
    """The sweep into ``out_dir``; returns what was written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    strokes = sweep(damper)
    csv_path, png_path = out_dir / "damper_dyno.csv", out_dir / "damper_dyno.png"
    write_csv(strokes, csv_path)
    plot(strokes, png_path)
    return {"csv": str(csv_path), "plot": str(png_path), "strokes": len(strokes),
            "rows": sum(len(s.samples) for s in strokes)}

"""Plots of one run (report.png) and of a comparison (bar charts), matplotlib with the Agg backend."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy import signal  # noqa: E402

from hil import iso2631  # noqa: E402
from hil.metrics import CORNERS  # noqa: E402

CURRENT_EXCERPT_S = 2.0
CORNER_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red")
CONTROLLER_COLOURS = {"passive": "0.45", "passive-ride": "0.7", "passive-handling": "0.25",
                      "sky-cg": "tab:blue", "sky-ra": "tab:red"}


def _psd(x: np.ndarray, fs: float) -> tuple[np.ndarray, np.ndarray]:
    nper = int(min(len(x), max(256, 2 ** int(np.log2(fs * 8)))))
    return signal.welch(x - np.mean(x), fs=fs, nperseg=nper)


def _spectrum_axes(ax, fs: float) -> None:
    """0.2-50 Hz, and five decades below the peak (the weighted spectrum falls off steeply)."""
    ax.set_xlim(0.2, min(50.0, fs / 2))
    peak = max(float(np.max(line.get_ydata())) for line in ax.get_lines())
    ax.set_ylim(peak * 1e-5, peak * 3)


def run_report(record, trace, metrics: dict, path: Path) -> None:
    """report.png: body accelerations, damper currents, strut travel, tire loads over time, and
    spectra of the body motion and of the seat's vertical acceleration."""
    t = record.t
    # what is not scored: up to the metrics window's start (run-up, ramp, settling)
    window = metrics.get("window")
    settle = (float(window["start_s"]) - float(t[0])) if window else metrics["settle_s"]
    fig, axes = plt.subplots(3, 2, figsize=(15, 11), constrained_layout=True)
    title = (f"{metrics['controller']} on {metrics['track']} at {metrics['speed_kmh']:g} km/h, "
             f"seed {metrics['seed']}: heave {metrics['heave_rms']:.3g} m/s², "
             f"roll {metrics['roll_rms']:.3g} rad/s², seat a_wz {metrics['aw_seat']['z']:.3g} m/s², "
             f"worst DTL {metrics['dtl_rms_max_kN']:.3g} kN, rattlespace {metrics['rattlespace_max_pct']:.3g} %")
    fig.suptitle(title, fontsize=11)

    ax = axes[0, 0]
    ax.plot(t, record.heave_acc, lw=0.8, label="heave [m/s²]")
    ax.plot(t, record.pitch_acc, lw=0.8, label="pitch [rad/s²]")
    ax.plot(t, record.roll_acc, lw=0.8, label="roll [rad/s²]")
    ax.set_title("body acceleration at the CG")
    ax.legend(loc="upper right", fontsize=8)

    ax = axes[0, 1]
    # Semi-active currents switch every few cycles: a 2 s excerpt keeps them readable.
    lo_t = t[0] + settle
    hi_t = min(t[-1], lo_t + CURRENT_EXCERPT_S)
    sel = (t >= lo_t) & (t <= hi_t)
    for i, c in enumerate(CORNERS):
        ax.plot(t[sel], record.current_delivered_A[sel, i], color=CORNER_COLOURS[i], lw=1.0, label=f"{c} delivered")
    if trace.cmd_t.size:
        cs = (trace.cmd_t >= lo_t) & (trace.cmd_t <= hi_t)
        ax.step(trace.cmd_t[cs], trace.cmd_current_A[cs, 0], where="post", color="k", lw=0.7, ls="--",
                label="fl DAMPER_CMD")
    if not trace.cmd_t.size:
        ax.text(0.5, 0.5, "passive damper: no controller on the bus", transform=ax.transAxes,
                ha="center", va="center")
    ax.set_title(f"damper current [A], {CURRENT_EXCERPT_S:g} s excerpt after settling")
    ax.set_xlabel("t [s]")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8, ncol=3)

    ax = axes[1, 0]
    for i, c in enumerate(CORNERS):
        ax.plot(t, 1000.0 * record.strut_defl_m[:, i], color=CORNER_COLOURS[i], lw=0.8, label=c)
    ax.axhline(1000.0 * float(np.min(record.free_bump_m)), color="k", ls=":", lw=0.8)
    ax.axhline(-1000.0 * float(np.min(record.free_rebound_m)), color="k", ls=":", lw=0.8)
    ax.set_title("strut deflection [mm] (compression +; dotted: free stroke to the stops)")
    ax.legend(loc="upper right", fontsize=8, ncol=4)

    ax = axes[1, 1]
    for i, c in enumerate(CORNERS):
        ax.plot(t, record.tire_force_N[:, i] / 1000.0, color=CORNER_COLOURS[i], lw=0.8, label=c)
    ax.axhline(float(np.mean(record.tire_static_N)) / 1000.0, color="k", ls=":", lw=0.8)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_title("tire load [kN] (dotted: static)")
    ax.legend(loc="upper right", fontsize=8, ncol=4)

    for ax in (axes[0, 0], axes[1, 0], axes[1, 1]):
        ax.axvspan(t[0], t[0] + settle, color="0.9", zorder=-1)
        ax.set_xlabel("t [s] (shaded: before the metrics window, not evaluated)")
        ax.grid(alpha=0.3)

    start = int(np.searchsorted(t, t[0] + settle))
    fs = record.fs_hz
    ax = axes[2, 0]
    for series, label in ((record.heave_acc, "heave [(m/s²)²/Hz]"), (record.pitch_acc, "pitch [(rad/s²)²/Hz]"),
                          (record.roll_acc, "roll [(rad/s²)²/Hz]")):
        f, p = _psd(series[start:], fs)
        ax.loglog(f[1:], p[1:], lw=0.9, label=label)
    _spectrum_axes(ax, fs)
    ax.set_title("spectra of body acceleration (Welch)")
    ax.set_xlabel("f [Hz]")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which="both")

    ax = axes[2, 1]
    z = record.sf_seat[:, 2]
    f, p = _psd(z[start:], fs)
    ax.loglog(f[1:], p[1:], lw=0.9, label="seat z, unweighted")
    zw, fsw = iso2631.weight("Wk", z, fs)
    f, p = _psd(zw[int(round((t[0] + settle - t[0]) * fsw)):], fsw)
    ax.loglog(f[1:], p[1:], lw=0.9, label="seat z, Wk weighted")
    _spectrum_axes(ax, fs)
    ax.set_title("seat vertical acceleration spectrum [(m/s²)²/Hz]")
    ax.set_xlabel("f [Hz]")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which="both")

    fig.savefig(path, dpi=90)
    plt.close(fig)


def bar_chart(title: str, cases: list[str], series: dict[str, list[float | None]], ylabel: str, path: Path,
              reference: dict[str, list[float | None]] | None = None) -> None:
    """Grouped bars per case, one bar per controller; the reference's values as black ticks."""
    names = list(series)
    n = len(names)
    width = 0.8 / max(n, 1)
    x = np.arange(len(cases))
    fig, ax = plt.subplots(figsize=(max(8.0, 1.1 * len(cases) + 3), 4.8), constrained_layout=True)
    for j, name in enumerate(names):
        vals = np.array([np.nan if v is None else v for v in series[name]], dtype=float)
        xs = x - 0.4 + width * (j + 0.5)
        ax.bar(xs, vals, width, label=name, color=CONTROLLER_COLOURS.get(name))
        if reference and name in reference:
            ref = np.array([np.nan if v is None else v for v in reference[name]], dtype=float)
            ax.scatter(xs, ref, marker="_", s=220, color="k", zorder=3,
                       label="[T] reference" if j == 0 or "[T] reference" not in ax.get_legend_handles_labels()[1] else None)
    ax.set_xticks(x, cases, rotation=30, ha="right")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, ncol=3)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def damper_curve_plot(velocity_m_per_s: np.ndarray, curves: dict[str, np.ndarray], path: Path,
                      band: tuple[np.ndarray, np.ndarray] | None = None) -> None:
    """Force-velocity curves at the damper (like [T] figure 40): the passive dampers, and the
    semi-active range shaded between its softest and firmest setting."""
    fig, ax = plt.subplots(figsize=(8, 5.5), constrained_layout=True)
    if band is not None:
        soft, firm = band
        lo, hi = np.minimum(soft, firm), np.maximum(soft, firm)
        ax.fill_between(velocity_m_per_s, lo / 1000.0, hi / 1000.0, color="tab:blue", alpha=0.15,
                        label="semi-active range (c_min ... c_max)")
    for name, force in curves.items():
        ax.plot(velocity_m_per_s, force / 1000.0, lw=1.5, label=name, color=CONTROLLER_COLOURS.get(name))
    ax.axhline(0, color="k", lw=0.6)
    ax.axvline(0, color="k", lw=0.6)
    ax.set_xlabel("damper velocity [m/s] (rebound/extension +, bump/compression -)")
    ax.set_ylabel("damper force [kN] (tension +)")
    ax.set_title("damper force-velocity characteristic at the damper")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=9)
    fig.savefig(path, dpi=90)
    plt.close(fig)

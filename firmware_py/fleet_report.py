"""The fleet report of a replay-batch run: ``report.md`` and, with matplotlib, plots.

The worst logs come first: by differences against the reference (--compare), then time in SAFE,
then fault count. The report holds no wall-clock values, so the same logs give the same text
whatever ran them."""
from __future__ import annotations

from pathlib import Path

WORST_SHOWN = 25
PLOTS = ("safe_time.png", "faults.png")


def _differences(summary: dict) -> int:
    compare = summary.get("compare")
    if not compare:
        return 0
    if compare.get("missing_reference"):
        return 1 << 30   # a log with no reference is worse than any counted difference
    extra = 0 if compare["frames_out"] == compare["frames_ref"] else 1
    return compare["differences"] + extra


def ranking_key(record: dict):
    s = record["summary"]
    return (-_differences(s), -s["time_per_state_s"].get("SAFE", 0.0), -s["faults"]["total"],
            s["name"])


def _hours(seconds: float) -> str:
    return f"{seconds / 3600:.3f}"


def report_text(records: list[dict], plots: list[str] | None) -> str:
    ok = [r for r in records if r["status"] == "ok"]
    failed = [r for r in records if r["status"] != "ok"]
    ranked = sorted(ok, key=ranking_key)
    compared = any(r["summary"]["compare"] is not None for r in ok)
    duration = sum(r["summary"]["duration_s"] for r in ok)
    safe = sum(r["summary"]["time_per_state_s"].get("SAFE", 0.0) for r in ok)
    degraded = sum(r["summary"]["time_per_state_s"].get("DEGRADED", 0.0) for r in ok)
    faults = sum(r["summary"]["faults"]["total"] for r in ok)
    different = [r for r in ok if (r["summary"]["compare"] or {}).get("different")]
    lines = ["# Fleet replay report", "",
             "## Totals", "",
             "| logs | replayed | failed | hours | frames | cycles | SAFE [h] | DEGRADED [h] | faults |"
             + (" different |" if compared else ""),
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|" + ("---:|" if compared else ""),
             f"| {len(records)} | {len(ok)} | {len(failed)} | {_hours(duration)} | "
             f"{sum(r['summary']['frames'] for r in ok)} | {sum(r['summary']['cycles'] for r in ok)} | "
             f"{_hours(safe)} | {_hours(degraded)} | {faults} |"
             + (f" {len(different)} |" if compared else ""), ""]
    if failed:
        lines += ["## Logs that could not be replayed", "", "| log | error |", "|---|---|"]
        lines += [f"| {r['key']['input']} | {r['error'].replace('|', '/')} |"
                  for r in sorted(failed, key=lambda r: r["key"]["input"])]
        lines.append("")
    shown = ranked[:WORST_SHOWN]
    lines += [f"## Worst logs ({len(shown)} of {len(ranked)}: differences, then time in SAFE, "
              "then faults)", "",
              "| # | log | hours | " + ("differences | " if compared else "")
              + "SAFE [s] | DEGRADED [s] | faults | transitions | final state | mean current [A] |",
              "|---:|---|---:|" + ("---:|" if compared else "") + "---:|---:|---:|---:|---|---:|"]
    for rank, r in enumerate(shown, 1):
        s = r["summary"]
        cmds = [c["mean_A"] for k, c in s["commands"].items() if isinstance(c, dict)]
        mean_current = f"{sum(cmds) / len(cmds):.3f}" if cmds else "—"
        diff = ""
        if compared:
            c = s["compare"] or {}
            diff = ("no reference | " if c.get("missing_reference") else
                    f"{c.get('differences', 0)}{'+' if c.get('differences_capped') else ''}"
                    + (f" (frames {c['frames_out']} vs {c['frames_ref']})"
                       if c and c["frames_out"] != c["frames_ref"] else "") + " | ")
        lines.append(f"| {rank} | {s['name']} | {_hours(s['duration_s'])} | {diff}"
                     f"{s['time_per_state_s'].get('SAFE', 0.0):.2f} | "
                     f"{s['time_per_state_s'].get('DEGRADED', 0.0):.2f} | {s['faults']['total']} | "
                     f"{s['transitions']} | {s['final_state']} | {mean_current} |")
    lines.append("")
    if plots is None:
        lines += ["Plots: not drawn (matplotlib is not installed: pip install "
                  "'susp-controller[sim]').", ""]
    elif plots:
        lines += ["## Plots", ""] + [f"![{p}]({p})" for p in plots] + [""]
    lines += ["Per-log summaries: `replays/<log>.summary.json`; the run's record: `manifest.jsonl`.", ""]
    return "\n".join(lines)


def draw_plots(out_dir: Path, records: list[dict]) -> list[str] | None:
    """SAFE time and fault count of the worst logs; None when matplotlib is missing."""
    try:
        import matplotlib  # noqa: PLC0415
    except ImportError:
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    ok = sorted((r for r in records if r["status"] == "ok"), key=ranking_key)[:WORST_SHOWN]
    if not ok:
        return []
    names = [r["summary"]["name"] for r in ok]
    series = {
        "safe_time.png": ([r["summary"]["time_per_state_s"].get("SAFE", 0.0) for r in ok],
                          "time in SAFE [s]"),
        "faults.png": ([r["summary"]["faults"]["total"] for r in ok], "fault count"),
    }
    for file_name, (values, label) in series.items():
        fig, ax = plt.subplots(figsize=(8, 0.3 * len(names) + 1.5))
        ax.barh(range(len(names)), values)
        ax.set_yticks(range(len(names)), names, fontsize=7)
        ax.invert_yaxis()
        ax.set_xlabel(label)
        ax.set_title(f"worst logs: {label}")
        fig.tight_layout()
        fig.savefig(out_dir / file_name, metadata={"Software": None})
        plt.close(fig)
    return list(series)


def write_report(out_dir: Path, records: list[dict]) -> Path:
    plots = draw_plots(out_dir, records)
    path = out_dir / "report.md"
    path.write_text(report_text(records, plots), "utf-8")
    return path

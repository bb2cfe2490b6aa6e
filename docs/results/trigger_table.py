"""The table of docs/results/trigger.sh (clock vs sensor trigger in real-time HIL runs) from
the runs it wrote.

    python docs/results/trigger_table.py OUT > docs/results/trigger.md

Per track and controller: each trigger's mean over the seeds present (and the range, min-max,
when there are several), and sensor against clock in per cent. The command's age is recomputed
from each run's can.log (the listener's receive times) over the metrics window: the newest
sensor frame before each DAMPER_CMD, as hil.metrics does.
"""
from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import numpy as np

from hil.metrics import sensor_to_command_latency_s
from hil.record import first_sensor_time, read_bus_trace

TRIGGERS = ("clock", "sensor")
SENSOR_PHASE_S = 0.002   # plant.sensor_phase_s of the default configuration (the trace origin)
FIGURES = (   # (heading, function of one run's figures, format)
    ("heave RMS [m/s²]", lambda r: r["heave_rms"], ".4f"),
    ("seat Wk (aw z) [m/s²]", lambda r: r["aw_seat"]["z"], ".4f"),
    ("dyn. tire load RMS, worst tire [kN]", lambda r: r["dtl_rms_max_kN"], ".4f"),
    ("rattlespace, worst corner [%]", lambda r: r["rattlespace_max_pct"], ".2f"),
)
TIMING = (
    ("command age p50 [ms]", lambda r: r["age_ms_p50"], ".2f"),
    ("command age p99 [ms]", lambda r: r["age_ms_p99"], ".2f"),
    ("commands > 2 ms after the last sensor frame [%]", lambda r: r["age_over_2ms_pct"], ".1f"),
    ("overruns", lambda r: r["timing"]["overruns"], ".0f"),
    ("time not ACTIVE [%]", lambda r: 100.0 * (1.0 - r["states"].get("ACTIVE", 0.0)), ".2f"),
)


def load_run(run_dir: Path) -> dict | None:
    path = run_dir / "metrics.json"
    if not path.is_file():
        return None
    run = json.loads(path.read_text("utf-8"))
    log = run_dir / "can.log"
    first = first_sensor_time(log)
    trace = read_bus_trace(log, 0.0 if first is None else first - SENSOR_PHASE_S)
    sensors = np.concatenate([t for t in trace.sensor_t.values()])
    window = run["window"]
    cmd = trace.cmd_t[(trace.cmd_t >= window["start_s"]) & (trace.cmd_t < window["end_s"])]
    age = sensor_to_command_latency_s(sensors, cmd) * 1e3
    run["age_ms_p50"] = float(np.percentile(age, 50))
    run["age_ms_p99"] = float(np.percentile(age, 99))
    run["age_over_2ms_pct"] = float(100.0 * np.mean(age > 2.0))
    loads = [float(line.split("load average:")[1].split(",")[0])
             for line in (run_dir / "uptime.txt").read_text("utf-8").splitlines() if "load average:" in line]
    run["load_1min"] = loads
    return run


def cell(values: list[float], fmt: str) -> str:
    if not values:
        return "–"
    mean = statistics.fmean(values)
    if len(values) == 1:
        return format(mean, fmt)
    return f"{format(mean, fmt)} ({format(min(values), fmt)}–{format(max(values), fmt)})"


def change(clock: list[float], sensor: list[float]) -> str:
    if not clock or not sensor or statistics.fmean(clock) == 0:
        return "–"
    return f"{100.0 * (statistics.fmean(sensor) / statistics.fmean(clock) - 1.0):+.1f} %"


def table(out: Path) -> str:
    lines = []
    loads = []
    for track_dir in sorted(p for p in out.iterdir() if p.is_dir()):
        for controller_dir in sorted(p for p in track_dir.iterdir() if p.is_dir()):
            runs = {}
            for trigger in TRIGGERS:
                runs[trigger] = [r for d in sorted((controller_dir / trigger).glob("seed*"))
                                 if (r := load_run(d)) is not None]
                loads += [x for r in runs[trigger] for x in r["load_1min"]]
            seeds = sorted({r["seed"] for t in TRIGGERS for r in runs[t]})
            lines += [f"### {track_dir.name}, {controller_dir.name} (seeds {', '.join(map(str, seeds))})", "",
                      "| figure | clock | sensor | sensor vs clock |", "|---|---|---|---|"]
            for name, get, fmt in FIGURES + TIMING:
                clock = [get(r) for r in runs["clock"]]
                sensor = [get(r) for r in runs["sensor"]]
                lines.append(f"| {name} | {cell(clock, fmt)} | {cell(sensor, fmt)} | "
                             f"{change(clock, sensor) if (name, get, fmt) in FIGURES else ''} |")
            lines.append("")
    if loads:
        lines.append(f"Load average (1 min) before and after the runs: {min(loads):.2f} to {max(loads):.2f}.")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path)
    print(table(parser.parse_args().out))


if __name__ == "__main__":
    main()

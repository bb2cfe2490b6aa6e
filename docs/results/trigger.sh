#!/usr/bin/env bash
# HIL effect of the sensor-synchronous trigger (issue 19 item 4): `hil run --realtime` over
# udp_multicast, the controller process on --trigger clock and on --trigger sensor, one run at a
# time (a real-time run takes its simulated time in wall time; two at once would share the cores).
# Usage (from the repository root):
#   PYTHONPATH=$PWD docs/results/trigger.sh OUT [SEED...]        (default seeds: 1 2 3)
#   python docs/results/trigger_table.py OUT > docs/results/trigger.md
# Real-time settings: the controller as deployed (docs/results/trigger-rt.toml: SCHED_FIFO 50 on
# CPU 1); the whole run under SCHED_FIFO 40 (chrt, inherited by the plant and the listener), so
# that the plant, which stands in for the sensor ECU, keeps its schedule on a shared machine. Set
# CHRT= to run without (the plant's frames then jitter by milliseconds under load).
# Resumable: a run whose metrics.json exists is skipped. Each run dir gets uptime.txt (load
# before and after the run).
set -euo pipefail
OUT=$1; shift
SEEDS=${*:-1 2 3}
PY=${PY:-python}
CHRT=${CHRT-chrt -f 40}
CONFIG=${CONFIG:-docs/results/trigger-rt.toml}
CONTROLLERS=${CONTROLLERS:-sky-ra comfort-ra}
# iso-rough at 10 km/h (the reference's rough case) and nf-wheelhop (8.95 Hz: the wheel-hop
# band where a period of delay costs the most phase)
TRACKS=${TRACKS:-iso-rough nf-wheelhop}

for seed in $SEEDS; do
  for track in $TRACKS; do
    speed=(); [ "$track" = iso-rough ] && speed=(--speed-kmh 10)
    for controller in $CONTROLLERS; do
      for trigger in clock sensor; do   # interleaved: a change of load hits both alike
        dir="$OUT/$track/$controller/$trigger/seed$seed"
        [ -f "$dir/metrics.json" ] && continue
        mkdir -p "$dir"
        uptime > "$dir/uptime.txt"
        $CHRT "$PY" -m hil run --controller "$controller" --track "$track" "${speed[@]}" \
          --seed "$seed" --bus udp_multicast --realtime --trigger "$trigger" --config "$CONFIG" \
          --out "$dir" > "$dir/run.log" 2>&1 || { echo "FAILED: $dir (see $dir/run.log)" >&2; exit 1; }
        uptime >> "$dir/uptime.txt"
        echo "done $track $controller $trigger seed$seed"
      done
    done
  done
done

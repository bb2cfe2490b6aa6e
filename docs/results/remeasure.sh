#!/usr/bin/env bash
# Re-measurement of issue 17 item 6: every run is one `python -m hil run`, resumable (a run whose
# metrics.json exists is skipped), two at a time. Usage (from the repository root):
#   PYTHONPATH=$PWD docs/results/remeasure.sh OUT PHASE...
# PHASE: main-s1 | main-s2 | main-s3 (iso-rough@10 and iso-smooth@15, one seed, nominal and
# mismatch) | nf-nominal | nf-mismatch (the natural-frequency tracks, seed 1).
# Fixed sweep (CURRENTS, the machine's budget: not every 0.25 A step): 0, 0.25, 0.5, 0.75, 1,
# 1.5, 2 A for every case, seed and vehicle. Natural-frequency tracks: sky-ra against the same
# sweep (the target there is the controller, sky-ra, no worse than the best fixed setting).
# Layout: OUT/<vehicle>/seed<N>/<case>/<controller>/metrics.json; then
#   python docs/results/summarize.py OUT > docs/results/remeasure.md
set -euo pipefail
OUT=$1; shift
PY=${PY:-python}
JOBS=${JOBS:-2}
CONTROLLERS="passive sky-cg sky-ra"
CURRENTS="0 0.25 0.5 0.75 1 1.5 2"

NF_CONTROLLERS="sky-ra"
NF_CURRENTS=$CURRENTS

jobs_for() {   # vehicle seed case track speed(or -) [controllers currents]
  local vehicle=$1 seed=$2 case=$3 track=$4 speed=$5 ks=${6:-$CONTROLLERS} is=${7:-$CURRENTS} k
  for k in $ks $(for i in $is; do echo "fixed:$i"; done); do
    echo "$vehicle $seed $case $track $speed $k"
  done
}

phase() {
  case $1 in
    main-s[123]) local s=${1#main-s}
      for v in nominal mismatch; do
        jobs_for $v $s iso-rough@10 iso-rough 10
        jobs_for $v $s iso-smooth@15 iso-smooth 15
      done ;;
    nf-nominal|nf-mismatch) local v=${1#nf-}
      for t in nf-heave nf-pitch nf-roll nf-wheelhop; do jobs_for $v 1 $t $t - "$NF_CONTROLLERS" "$NF_CURRENTS"; done ;;
    *) echo "unknown phase $1 (main-s1|main-s2|main-s3|nf-nominal|nf-mismatch)" >&2; exit 2 ;;
  esac
}

run_one() {    # one job line
  local vehicle=$1 seed=$2 case=$3 track=$4 speed=$5 k=$6
  local dir="$OUT/$vehicle/seed$seed/$case/${k/:/_}"
  [ -f "$dir/metrics.json" ] && return 0
  local speed_arg=(); [ "$speed" != "-" ] && speed_arg=(--speed-kmh "$speed")
  nice -n 10 "$PY" -m hil run --controller "$k" --track "$track" "${speed_arg[@]}" \
    --vehicle "$vehicle" --seed "$seed" --out "$dir" > "$dir.log" 2>&1 || { echo "FAILED: $*" >&2; return 1; }
  echo "done $vehicle seed$seed $case $k"
}
export -f run_one; export OUT PY

for p in "$@"; do phase "$p"; done | xargs -P "$JOBS" -L 1 bash -c 'mkdir -p "$OUT/$0/seed$1/$2"; run_one "$0" "$@"'

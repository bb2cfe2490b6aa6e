#!/usr/bin/env bash
# Re-measurement of issue 17 item 6: every run is one `python -m hil run`, resumable (a run whose
# metrics.json exists is skipped), two at a time. Usage (from the repository root):
#   PYTHONPATH=$PWD docs/results/remeasure.sh OUT PHASE...
# PHASE: main-s1 | main-s2 | main-s3 (iso-rough@10 and iso-smooth@15, one seed, nominal and
# mismatch) | nf-nominal | nf-mismatch (the natural-frequency tracks, seed 1).
# Fixed sweep (CURRENTS): seed 1 0, 0.25, 0.5, 0.75, 1, 1.5, 2 A; seeds 2 and 3 (the machine's
# budget) only the seed-1 best current of the case and vehicle and its 0.25 A neighbours (NEAR,
# "case:vehicle=A,A,A"); the summary flags a best fixed setting at the edge of what was swept.
# Natural-frequency tracks: sky-ra against 0, 0.5, 1, 1.5, 2 A.
# Layout: OUT/<vehicle>/seed<N>/<case>/<controller>/metrics.json; then
#   python docs/results/summarize.py OUT > docs/results/remeasure.md
set -euo pipefail
OUT=$1; shift
PY=${PY:-python}
JOBS=${JOBS:-2}
CONTROLLERS="passive sky-cg sky-ra"
CURRENTS="0 0.25 0.5 0.75 1 1.5 2"

NF_CONTROLLERS="sky-ra"
NF_CURRENTS="0 0.5 1 1.5 2"
NEAR=${NEAR:-}

jobs_for() {   # vehicle seed case track speed(or -) [controllers currents]
  local vehicle=$1 seed=$2 case=$3 track=$4 speed=$5 ks=${6:-$CONTROLLERS} is=${7:-$CURRENTS} k
  for k in $ks $(for i in $is; do echo "fixed:$i"; done); do
    echo "$vehicle $seed $case $track $speed $k"
  done
}

phase() {
  case $1 in
    main-s1)
      for v in nominal mismatch; do
        jobs_for $v 1 iso-rough@10 iso-rough 10
        jobs_for $v 1 iso-smooth@15 iso-smooth 15
      done ;;
    main-s[23]) local s=${1#main-s} near
      for v in nominal mismatch; do
        for c in iso-rough@10:iso-rough:10 iso-smooth@15:iso-smooth:15; do
          IFS=: read -r case track speed <<< "$c"
          near=$(tr ' ' '\n' <<< "$NEAR" | sed -n "s/^$case:$v=//p" | tr , ' ')
          [ -n "$near" ] || { echo "NEAR has no $case:$v (seed 1's best and neighbours)" >&2; exit 2; }
          jobs_for $v $s "$case" "$track" "$speed" "$CONTROLLERS" "$near"
        done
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

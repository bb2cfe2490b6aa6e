#!/usr/bin/env bash
# Join and restart while driving, with and without the learnt-state file (README "Restart or join
# while driving"; docs/results/join.md). Usage, from the repository root:
#   PYTHONPATH=$PWD docs/results/join.sh OUT
# then
#   python docs/results/join_summary.py OUT/*.json
set -euo pipefail
OUT=$1
PY=${PY:-python}
mkdir -p "$OUT"
for seed in 1 2 3; do
  $PY -m hil join --track iso-smooth --speed-kmh 15 --seed "$seed" --restart-gap 0.5 --learnt-state \
    --out "$OUT/smooth-s$seed" > /dev/null
  cp "$OUT/smooth-s$seed/join.json" "$OUT/smooth-s$seed.json"
  $PY -m hil join --track iso-rough --seed "$seed" --restart-gap 0.5 --learnt-state \
    --out "$OUT/rough-s$seed" > /dev/null
  cp "$OUT/rough-s$seed/join.json" "$OUT/rough-s$seed.json"
done

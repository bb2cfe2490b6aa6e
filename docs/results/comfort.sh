#!/usr/bin/env bash
# COMFORT_RA against issue 18's per-case targets: `hil sweep` grids of passive, the fixed settings
# 0-2 A by 0.5 A, sky-ra and comfort-ra on iso-rough 10, iso-smooth 15, washboard-sym 10, bump-sym 8
# and nf-wheelhop, seeds 1-3, nominal and mismatch vehicle; comfort-ra once more with the wheel-hop
# guard off (BEFORE_CONFIG), the shipped law without it. One run at a time (--workers 1).
# Usage (from the repository root):
#   PYTHONPATH=$PWD docs/results/comfort.sh OUT
#   python docs/results/comfort_table.py OUT > docs/results/comfort-table.md
# Resumable: a grid whose sweep.csv exists is skipped.
set -euo pipefail
OUT=$1
PY=${PY:-python}
SEEDS=${SEEDS:-1, 2, 3}
VEHICLES=${VEHICLES:-nominal mismatch}
mkdir -p "$OUT/grids"
printf '[controller.comfort]\ngroundhook_zeta = 0.0\n' > "$OUT/grids/before.toml"
for vehicle in $VEHICLES; do
  for spec in nf-wheelhop: iso-rough:10 iso-smooth:15 washboard-sym:10 bump-sym:8; do
    track=${spec%%:*}; speed=${spec##*:}
    for set in all before; do
      if [ $set = all ]; then
        controllers='"passive", "fixed:0", "fixed:0.5", "fixed:1", "fixed:1.5", "fixed:2", "sky-ra", "comfort-ra"'
        dir="$OUT/$vehicle/$track"; config=()
      else
        controllers='"comfort-ra"'; dir="$OUT/$vehicle-before/$track"; config=(--config "$OUT/grids/before.toml")
      fi
      [ -f "$dir/sweep.csv" ] && continue
      grid="$OUT/grids/$track.$vehicle.$set.toml"
      { echo "controllers = [$controllers]"; echo "tracks = [\"$track\"]"
        [ -n "$speed" ] && echo "speeds_kmh = [$speed.0]"
        echo "seeds = [$SEEDS]"; echo "vehicle = \"$vehicle\""; } > "$grid"
      "$PY" -m hil sweep --grid "$grid" --out "$dir" --workers 1 "${config[@]}" > /dev/null
      echo "done $vehicle $track $set"
    done
  done
done

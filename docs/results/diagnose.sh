#!/usr/bin/env bash
# Diagnosis of sky-ra against the best fixed setting on iso-smooth 15 km/h (seed 1, nominal;
# OUT/<variant>/<controller>), and of some variants on other cases (OUT/<case>/<variant>/...):
# one `python -m hil run` per variant, resumable, two at a time. Usage (repository root):
#   PYTHONPATH=$PWD docs/results/diagnose.sh OUT
# Variants (no product change; plant variants run from a scratch copy of the tree whose
# plant_sim/data/damper.toml alone is edited):
#   fast-valve    plant valve dead time 0, rise time 2 ms (was 4 ms, 14 ms)
#   linear-fast   fast valve and a linear, symmetric valve: the controller's map exactly
#                 (bleed = map coefficient / MR0^2, no quadratic term, no blow-off, s(I) at 0.9 A)
#   calibrated    controller map fitted to the plant's dyno (plant_sim damper-dyno ->
#                 firmware_py calibrate-damper), --config OUT/dyno/damper.toml
#   zeta-heave    --config docs/results/diagnosis/zeta_heave_{0.5,2}.toml
#   map-low-speed --config docs/results/diagnosis/map_low_speed.toml (the map at the damper's
#                 low-speed slope), on the shipped plant and with the fast valve
#   groundhook    --config docs/results/diagnosis/groundhook_0.5.toml (nf-wheelhop)
set -euo pipefail
OUT=$1
PY=${PY:-python}
ROOT=$PWD
case_args() {  # case id -> hil run arguments (seed 1, nominal)
  case $1 in
    smooth15) echo "--track iso-smooth --speed-kmh 15" ;;
    rough10) echo "--track iso-rough --speed-kmh 10" ;;
    nf-*) echo "--track $1" ;;
  esac
}
export -f case_args

scratch() {    # name sed-script: a copy of the tree with an edited plant damper
  local dir=$OUT/tree-$1
  if [ ! -d "$dir" ]; then
    mkdir -p "$dir"
    cp -r "$ROOT/firmware_py" "$ROOT/plant_sim" "$ROOT/hil" "$ROOT/dbc" "$dir"
    find "$dir" -name __pycache__ -prune -exec rm -rf {} +
    sed -i -e "$2" "$dir/plant_sim/data/damper.toml"
  fi
  echo "$dir"
}
FAST='s/^dead_time_s = .*/dead_time_s = 0.0/; s/^rise_time_90_s = .*/rise_time_90_s = 0.002/'
LINEAR="$FAST"'; s/^current_saturation_A = .*/current_saturation_A = 0.9/;
  s/^bleed_Ns_per_m = .*/bleed_Ns_per_m = [13165.0, 39496.0]/;
  s/^bleed_quadratic_Ns2_per_m2 = .*/bleed_quadratic_Ns2_per_m2 = [0.0, 0.0]/;
  s/^blowoff_force_N = .*/blowoff_force_N = [1.0e9, 1.0e9]/'
T_FAST=$(scratch fast-valve "$FAST")
T_LINEAR=$(scratch linear-fast "$LINEAR")
if [ ! -f "$OUT/dyno/damper.toml" ]; then
  nice -n 10 "$PY" -m plant_sim damper-dyno --out "$OUT/dyno"
  nice -n 10 "$PY" -m firmware_py calibrate-damper "$OUT/dyno/damper_dyno.csv" -o "$OUT/dyno/damper.toml"
fi

{
  echo "smooth15 fast-valve $T_FAST sky-ra -"
  echo "smooth15 calibrated $ROOT sky-ra $OUT/dyno/damper.toml"
  echo "smooth15 zeta-heave-0.5 $ROOT sky-ra $ROOT/docs/results/diagnosis/zeta_heave_0.5.toml"
  echo "smooth15 zeta-heave-2 $ROOT sky-ra $ROOT/docs/results/diagnosis/zeta_heave_2.toml"
  echo "smooth15 map-low-speed $ROOT sky-ra $ROOT/docs/results/diagnosis/map_low_speed.toml"
  echo "smooth15 fast-valve+map-low-speed $T_FAST sky-ra $ROOT/docs/results/diagnosis/map_low_speed.toml"
  for k in sky-ra fixed:0 fixed:0.25 fixed:0.5; do echo "smooth15 linear-fast $T_LINEAR $k -"; done
  # the same levers on the other cases: is the smooth-road fix free elsewhere?
  echo "rough10 map-low-speed $ROOT sky-ra $ROOT/docs/results/diagnosis/map_low_speed.toml"
  echo "rough10 fast-valve $T_FAST sky-ra -"
  echo "nf-heave fast-valve $T_FAST sky-ra -"
  echo "nf-wheelhop fast-valve $T_FAST sky-ra -"
  echo "nf-heave zeta-heave-2 $ROOT sky-ra $ROOT/docs/results/diagnosis/zeta_heave_2.toml"
  echo "nf-wheelhop groundhook-0.5 $ROOT sky-ra $ROOT/docs/results/diagnosis/groundhook_0.5.toml"
} | xargs -P "${JOBS:-2}" -L 1 bash -c '
  cid=$0 variant=$1 tree=$2 k=$3 cfg=$4; dir='"$OUT"'/$variant/${k/:/_}
  [ "$cid" = smooth15 ] || dir='"$OUT"'/$cid/$variant/${k/:/_}
  [ -f "$dir/metrics.json" ] && exit 0
  mkdir -p "$dir"; c=(); [ "$cfg" != "-" ] && c=(--config "$cfg")
  cd "$tree" && PYTHONPATH=$tree nice -n 10 '"$PY"' -m hil run --controller "$k" $(case_args "$cid") --vehicle nominal --seed 1 "${c[@]}" \
    --out "$dir" > "$dir.log" 2>&1 && echo "done $variant $k" || echo "FAILED $variant $k" >&2'

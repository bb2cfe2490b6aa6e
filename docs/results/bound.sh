#!/bin/sh
# The bound against the controllers (docs/results/bound.md): for each seed, one `hil compare` of
# the four cases with the fixed sweep 0, 0.5 ... 2 A and the clairvoyant bound, on one core
# (one job; BLAS single-threaded: the window NLP is built once per process and reused).
# Usage (from the repository root): docs/results/bound.sh OUT [SEEDS...] ; then
#   python docs/results/bound_tables.py OUT  > tables of docs/results/bound.md
set -eu
OUT=$1; shift
SEEDS=${*:-1 2 3}
PY=${PY:-python}
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
for seed in $SEEDS; do
  $PY -m hil compare --cases iso-rough@10,bump-sym@8,washboard-sym@10,iso-smooth@15 --bound \
      --no-robustness --fixed-currents 0,0.5,1,1.5,2 --jobs 1 --seed "$seed" --out "$OUT/seed$seed"
done

#!/bin/bash
# Make packings for seeds 0..S-1 with plain mpirun, one after the other.
#
# Launch:   N=16000 SAMPLES=10 RANKS=2 bash jobs/pack-mpirun.sh
# Cost:     see docs/benchmarks/packing.md.
set -euo pipefail
N=${N:-2000}; PHI=${PHI:-0.74}; SAMPLES=${SAMPLES:-2}; RANKS=${RANKS:-2}
GRANMPI=${GRANMPI:-granmpi}
export OMP_NUM_THREADS=1
mkdir -p packings
for ((seed = 0; seed < SAMPLES; seed++)); do
  out="packings/N${N}_phi${PHI}_s${seed}.h5"
  [ -e "$out" ] && continue   # finished samples are not repeated on a re-run
  mpirun --oversubscribe -n "$RANKS" $GRANMPI pack -n "$N" --phi "$PHI" --seed "$seed" -o "$out"
done

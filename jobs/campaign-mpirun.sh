#!/bin/bash
# granmpi campaign: 500 samples of N16000.toml, seeds 0..499, 32 ranks each.
#
# Launch:   bash jobs/campaign-mpirun.sh
# Cost:     about 0.85 h per sample on 32 ranks (estimate from
#           docs/benchmarks: products with H, exact samples, packing; equilibration
#           taken as 5 x the production when automatic); 24 h requested.
#           Each sample writes its own file (paper_N16000_sSEED.h5); a re-run resumes.
set -uo pipefail
export OMP_NUM_THREADS=1
status=0
for ((i = 0; i <= 499; i++)); do
  SEED=$(( 0 + i ))
  mpirun --oversubscribe -n 32 granmpi run jobs/paper/N16000.toml --seed "$SEED" --resume || status=1
done
exit "$status"

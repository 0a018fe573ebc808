#!/bin/bash
# granmpi campaign: 500 samples of N16000.toml, seeds 0..499, 32 ranks each.
#
# Launch:   qsub jobs/campaign-pbs.sh
# Cost:     about 0.85 h per sample on 32 ranks (estimate from
#           docs/benchmarks: products with H, exact samples, packing; equilibration
#           taken as 5 x the production when automatic); 24 h requested.
#           Each sample writes its own file (paper_N16000_sSEED.h5); a re-run resumes.
#PBS -N granmpi
#PBS -J 0-499
#PBS -l select=1:ncpus=32:mpiprocs=32
#PBS -l walltime=24:00:00
#PBS -j oe
set -uo pipefail
cd "$PBS_O_WORKDIR"
export OMP_NUM_THREADS=1
SEED=$(( 0 + PBS_ARRAY_INDEX ))
mpirun -n 32 granmpi run jobs/paper/N16000.toml --seed "$SEED" --resume

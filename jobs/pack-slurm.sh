#!/bin/bash
# Make a campaign of jammed packings, one array task per seed.
#
# Launch:   sbatch --array=0-499 jobs/pack-slurm.sh        (N and PHI below)
# Cost:     see docs/benchmarks/packing.md; on this project's 2-core test
#           machine N = 64000 takes about a minute per rank pair.
#SBATCH --job-name=granmpi-pack
#SBATCH --ntasks=4
#SBATCH --time=01:00:00
#SBATCH --output=pack-%A_%a.log
set -euo pipefail
N=${N:-16000}
PHI=${PHI:-0.74}
SEED=${SLURM_ARRAY_TASK_ID:-0}
export OMP_NUM_THREADS=1
mkdir -p packings
# the output name carries N and the seed, so array tasks never collide
srun granmpi pack -n "$N" --phi "$PHI" --seed "$SEED" -o "packings/N${N}_phi${PHI}_s${SEED}.h5"

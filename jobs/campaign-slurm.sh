#!/bin/bash
# granmpi campaign: 500 samples of N16000.toml, seeds 0..499, 32 ranks each.
#
# Launch:   sbatch jobs/campaign-slurm.sh
# Cost:     about 0.85 h per sample on 32 ranks (estimate from
#           docs/benchmarks: products with H, exact samples, packing; equilibration
#           taken as 5 x the production when automatic); 24 h requested.
#           Each sample writes its own file (paper_N16000_sSEED.h5); a re-run resumes.
#SBATCH --job-name=granmpi
#SBATCH --array=0-499
#SBATCH --ntasks=32
#SBATCH --time=24:00:00
#SBATCH --signal=USR1@300
#SBATCH --output=granmpi-%A_%a.log
set -uo pipefail
export OMP_NUM_THREADS=1
SEED=$(( 0 + SLURM_ARRAY_TASK_ID ))
srun granmpi run jobs/paper/N16000.toml --seed "$SEED" --resume
status=$?
# status 3: a stage was stopped by the time-limit signal after writing its checkpoint
[ "$status" -eq 3 ] && scontrol requeue "$SLURM_JOB_ID"
exit "$status"

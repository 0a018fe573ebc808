#!/bin/bash
# granmpi campaign: 500 samples of N16000.toml, seeds 0..499, 32 ranks each.
#
# Launch:   bash jobs/campaign-mpirun.sh
# Cost:     about 0.0092 h per sample on 32 ranks without md, 0.14 h with md (10 of the seeds);
#           188 core-hours in all (granmpi/cost.py: measured costs, perfect scaling assumed;
#           docs/campaign-cost.md); 24 h requested.
#           Each sample writes its own file (paper_N16000_sSEED.h5); a re-run resumes.
# Needs:    granmpi's environment: GRANMPI_VENV (default: .venv of the folder this is
#           submitted from) is activated if it exists; otherwise load the modules that
#           provide granmpi before submitting.
set -uo pipefail
VENV=${GRANMPI_VENV:-.venv}
if [ -f "$VENV/bin/activate" ]; then . "$VENV/bin/activate"; fi
command -v granmpi >/dev/null || { echo "granmpi not found: set GRANMPI_VENV or load its modules" >&2; exit 2; }
export OMP_NUM_THREADS=1
status=0
for ((i = 0; i <= 499; i++)); do
  SEED=$(( 0 + i ))
  mpirun --oversubscribe -n 32 granmpi run jobs/paper/N16000.toml --seed "$SEED" --resume || status=1
done
exit "$status"

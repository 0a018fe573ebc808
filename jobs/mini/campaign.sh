#!/usr/bin/env bash
# The paper's protocol at small scale, on one 2-core machine: 7 sizes from N = 1000
# to 64000 (8 packings up to N = 16000, 3 at 32000, 2 at 64000), each packing with
# its lowest modes (every mode at N = 1000), moduli, and exact steady-state samples
# of the Stokes and normal models; then the summary, the figures and the report.
#
# Launch:   make mini-campaign        (or: bash jobs/mini/campaign.sh [OUT])
# Cost:     8.7 minutes on the 2 cores with 2 packings at N = 32000, 19.4 with 3 and
#           older code (docs/campaign-mini.md has the time per stage); peak memory
#           about 6 GiB per job at N = 64000.
# Resume:   run it again: finished jobs are skipped, unfinished ones resume
#           (granmpi run --resume), and the summary is rebuilt.
# Settings: PARALLEL jobs side by side (default 2), each on RANKS MPI ranks
#           (default 1; one rank per job keeps both cores busy at every size);
#           SIZES ("N:packings ...") and JOBS (folder of N<size>.toml) to change it;
#           NAME (default mini) the jobs' output prefix NAME_N<size>_s<seed>.h5 and the
#           report's name campaign-NAME.md; OVERLAY a second summary (another Hessian
#           model, same packings) drawn over this one's figures and report.
set -uo pipefail
cd "$(dirname "$0")/../.."
OUT=${1:-out/mini}
PARALLEL=${PARALLEL:-2}
RANKS=${RANKS:-1}
PY=${PY:-.venv/bin/python}
JOBS=${JOBS:-jobs/mini}      # the folder of the job files N<size>.toml
NAME=${NAME:-mini}           # their output files NAME_N<size>_s<seed>.h5
OVERLAY=${OVERLAY:-}         # a summary to overlay on the figures and the report
elapsed() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.1f", b - a }'; }
export OMP_NUM_THREADS=1 OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
mkdir -p "$OUT/logs"

# size:packings, the costliest first so that the two job slots finish together
SIZES=${SIZES:-"64000:2 32000:3 16000:8 8000:8 4000:8 2000:8 1000:8"}
tasks() {
  for entry in $SIZES; do
    n=${entry%%:*}; packings=${entry##*:}
    for ((s = 0; s < packings; s++)); do echo "$n $s"; done
  done
}

run_one() {  # N SEED: one job, logged and timed (wall and CPU seconds to times.tsv)
  local n=$1 seed=$2 launcher=() t TIMEFORMAT='%R %U %S'
  [[ $RANKS -gt 1 ]] && launcher=(mpirun --oversubscribe -n "$RANKS")
  if t=$( { time "${launcher[@]}" "$PY" -m granmpi run "$JOBS/N$n.toml" --seed "$seed" \
       --output-dir "$OUT" --resume > "$OUT/logs/N${n}_s${seed}.log" 2>&1 ; } 2>&1 ); then
    read -r wall user sys <<< "$t"
    printf '%s\t%s\t%s\t%s\t%s\n' "$n" "$seed" "$wall" "$RANKS" \
      "$(awk -v a="$user" -v b="$sys" 'BEGIN { printf "%.2f", a + b }')" >> "$OUT/times.tsv"
    echo "$NAME: N = $n seed $seed done in $wall s"
  else
    echo "$NAME: N = $n seed $seed FAILED (see $OUT/logs/N${n}_s${seed}.log)" >&2
    return 1
  fi
}
export -f run_one elapsed
export OUT RANKS PY JOBS NAME

begin=$(date +%s.%N)
status=0
tasks | xargs -P "$PARALLEL" -L 1 bash -c 'run_one $0 $1' || status=1
jobs_end=$(date +%s.%N)
printf 'all\t-\t%s\t%s\n' "$(elapsed "$begin" "$jobs_end")" "$PARALLEL x $RANKS" >> "$OUT/times.tsv"

files=()
while read -r n s; do files+=("$OUT/${NAME}_N${n}_s${s}.h5"); done < <(tasks)
overlay=()
if [[ -n $OVERLAY ]]; then
  if [[ -f $OVERLAY ]]; then overlay=(--overlay "$OVERLAY")
  else echo "$NAME: no overlay summary $OVERLAY; drawing without it" >&2; fi
fi
"$PY" analysis/aggregate.py "${files[@]}" -o "$OUT/summary.h5" || status=1
"$PY" analysis/paper_figures.py "$OUT/summary.h5" "${overlay[@]}" --out "$OUT/figures" \
  || status=1
"$PY" analysis/campaign_report.py "$OUT/summary.h5" "${overlay[@]}" --times "$OUT/times.tsv" \
  -o "$OUT/campaign-$NAME.md" || status=1
end=$(date +%s.%N)
echo "$NAME: campaign finished in $(elapsed "$begin" "$end") s (status $status)"
exit "$status"

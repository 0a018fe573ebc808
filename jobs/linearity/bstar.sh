#!/usr/bin/env bash
# B* and the hop rate against N and phi (docs/hops.md): eq. 1 against its
# stressed linearisation with the same noise, two B a decade, hops counted by
# FIRE quenches of the nonlinear trajectory every QUENCH steps.
#
#   bash jobs/linearity/bstar.sh OUT STREAM   # STREAM: n2000 | n8000 | phi8000 | n32000 | n128000
#   RANKS=4 bash jobs/linearity/bstar.sh OUT n32000     # mpirun -n 4 (same results on any P)
#   SEEDS="1" BS="1e-8 3e-8" bash jobs/linearity/bstar.sh OUT n2000   # a part of a stream
#   DRY=1 bash jobs/linearity/bstar.sh OUT n8000         # print the commands
#
# Resumable at every level: a (packing, noise seed, B) already in OUT/<stream>_*.json is
# not run again, the packings and modes in OUT/work are reused, and a run killed (or sent
# SIGTERM) continues from its checkpoint (written every 600 s of wall time) when the
# same line is started again. Costs per point, measured: docs/hops.md.
set -euo pipefail
OUT=${1:?usage: bstar.sh OUT STREAM}
STREAM=${2:?usage: bstar.sh OUT STREAM}
HERE=$(cd "$(dirname "$0")/../.." && pwd)
PY=${PY:-$HERE/.venv/bin/python}
RANKS=${RANKS:-1}
QUENCH=${QUENCH:-5000}          # steps between the hop-counting quenches (500 time units)
NOISE=${NOISE:-"7 8"}           # noise seeds
export OMP_NUM_THREADS=1 PYTHONPATH=$HERE${PYTHONPATH:+:$PYTHONPATH}
RUN="$PY $HERE/scripts/linearity_scan.py run --work $OUT/work"
if [ "$RANKS" -gt 1 ]; then
    RUN="mpirun --oversubscribe -n $RANKS $RUN"
fi
if [ -n "${DRY:-}" ]; then
    RUN="echo $RUN"             # DRY=1: print the commands only
fi
COMMON="--model normal --dt 0.1 --quench-every $QUENCH --noise-seeds $NOISE"
mkdir -p "$OUT/work"
case $STREAM in
n2000)    # 3 packings x 2 noise seeds, every mode stored (dense), 6000 time units
    for s in ${SEEDS:-1 2 3}; do
        # shellcheck disable=SC2086
        $RUN -n 2000 --seed "$s" $COMMON --nev 0 --steps 60000 --sample-every 20 --sv-every 20 \
            --B ${BS:-1e-10 3e-10 1e-9 3e-9 1e-8 3e-8 1e-7 3e-7 1e-6 3e-6 1e-5} \
            -o "$OUT/n2000_s$s.json"
    done ;;
n8000)    # 3 packings x 2 noise seeds, the 300 lowest modes, 4000 time units
    for s in ${SEEDS:-1 2 3}; do
        # shellcheck disable=SC2086
        $RUN -n 8000 --seed "$s" $COMMON --nev 300 --steps 40000 --sample-every 10 --sv-every 50 \
            --B ${BS:-1e-10 3e-10 1e-9 3e-9 1e-8 3e-8 1e-7 3e-7 1e-6 3e-6 1e-5} \
            -o "$OUT/n8000_s$s.json"
    done ;;
phi8000)  # phi = 0.66 and 0.70 at N = 8000 (0.74 is stream n8000)
    for phi in ${PHIS:-0.66 0.70}; do
        for s in ${SEEDS:-1 2 3}; do
            # shellcheck disable=SC2086
            $RUN -n 8000 --phi "$phi" --seed "$s" $COMMON --nev 300 --steps 40000 \
                --sample-every 10 --sv-every 50 \
                --B ${BS:-1e-11 3e-11 1e-10 3e-10 1e-9 3e-9 1e-8 3e-8 1e-7 3e-7 1e-6} \
                -o "$OUT/phi${phi}_n8000_s$s.json"
        done
    done ;;
n32000)   # 2 packings, one noise seed, the B around B*(8000)
    for s in ${SEEDS:-1 2}; do
        # shellcheck disable=SC2086
        $RUN -n 32000 --seed "$s" --model normal --dt 0.1 --quench-every "$QUENCH" \
            --noise-seeds ${NOISE%% *} --nev 300 --steps 30000 --sample-every 10 --sv-every 100 \
            --B ${BS:-1e-10 3e-10 1e-9 3e-9 1e-8 3e-8 1e-7 3e-7 1e-6} -o "$OUT/n32000_s$s.json"
    done ;;
n128000)  # 1 packing, one noise seed, the B around B*(32000) (at or below 1e-8)
    # about 11 core-hours with the modes: RANKS=16 or more on a cluster (docs/hops.md)
    # shellcheck disable=SC2086
    $RUN -n 128000 --seed "${SEEDS:-1}" --model normal --dt 0.1 --quench-every "$QUENCH" \
        --noise-seeds ${NOISE%% *} --nev 300 --steps 20000 --sample-every 10 --sv-every 200 \
        --B ${BS:-1e-10 3e-10 1e-9 3e-9 1e-8 3e-8 1e-7} -o "$OUT/n128000_s${SEEDS:-1}.json" ;;
*) echo "unknown stream $STREAM (n2000, n8000, phi8000, n32000, n128000)" >&2; exit 2 ;;
esac

#!/bin/bash
# Side-by-side wall time of `granmpi pack` at a git revision and in this tree, alternating.
#
#   benchmarks/ab_pack.sh REV N P ITERATIONS [ROUNDS] [SEED]
#
# Checks REV out into a temporary git worktree and runs, ROUNDS times (default 2),
# REV's and this tree's `granmpi pack -n N --seed SEED --max-iter ITERATIONS` on P
# ranks one after the other (the whole command is timed; a run that stops at
# --max-iter exits non-zero, which is expected). ITERATIONS 0 means no limit.
# Both use this tree's .venv. REV's first run also compiles its numba kernels, so
# read round 2 and later. Run from the repository root on an idle machine.
set -u
REV=$1; N=$2; P=$3; IT=$4; ROUNDS=${5:-2}; SEED=${6:-1}
ROOT=$(pwd); PY=$ROOT/.venv/bin/python
export OMP_NUM_THREADS=1 OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
OLD=$(mktemp -d); OUT=$(mktemp -d)
git worktree add --detach -f "$OLD" "$REV" > /dev/null 2>&1 || { echo "no revision $REV" >&2; exit 2; }
trap 'git worktree remove --force "$OLD"; rm -rf "$OUT"' EXIT
LIMIT=""; [ "$IT" != 0 ] && LIMIT="--max-iter $IT"
for round in $(seq "$ROUNDS"); do
  for tree in "$OLD" "$ROOT"; do
    name=$([ "$tree" = "$ROOT" ] && echo now || echo "$REV")
    cd "$tree"
    t0=$(date +%s.%N)
    mpirun --oversubscribe -n "$P" "$PY" -m granmpi pack -n "$N" --seed "$SEED" $LIMIT \
        -o "$OUT/p.h5" --force > "$OUT/log" 2>&1
    t1=$(date +%s.%N)
    printf 'round %s %-10s N=%s P=%s %.1f s\n' "$round" "$name" "$N" "$P" "$(echo "$t1 - $t0" | bc)"
  done
done

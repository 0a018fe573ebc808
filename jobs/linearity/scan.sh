#!/usr/bin/env bash
# The linearity scan of docs/linearity.md nonlinear eq. 1 against the
# unstressed and the stressed linearisation, same noise, B = 1e-8 .. 1e-3.
#
#   bash jobs/linearity/scan.sh OUT STREAM      # STREAM: n2000 | n16000 | n16000b | stokes | n16000c | dtcheck
#
# Each stream is one process on one core (run two streams side by side on two
# cores); each line appends to OUT/<N>_<model>_s<seed>.json and reuses the
# packings and modes already in OUT/work. A cluster runs the lines as separate
# jobs (one rank each, or mpirun -n P: the results do not depend on P).
set -euo pipefail
OUT=${1:?usage: scan.sh OUT STREAM}
STREAM=${2:?usage: scan.sh OUT STREAM}
HERE=$(cd "$(dirname "$0")/../.." && pwd)
PY=${PY:-$HERE/.venv/bin/python}
export OMP_NUM_THREADS=1 PYTHONPATH=$HERE${PYTHONPATH:+:$PYTHONPATH}
S="$PY $HERE/scripts/linearity_scan.py run --work $OUT/work"
BS="1e-8 1e-7 1e-6 1e-5 1e-4 1e-3"
mkdir -p "$OUT/work"
case $STREAM in
n2000)   # every mode stored (dense), 3 packings normal, 2 Stokes; dt = 0.1 (omega_max dt = 0.26)
    for s in 1 2 3; do
        $S -n 2000 --seed $s --model normal --B $BS --nev 0 --dt 0.1 --steps 60000 \
           --sample-every 20 --sv-every 20 -o "$OUT/N2000_normal_s$s.json"
    done
    for s in 1 2; do
        $S -n 2000 --seed $s --model stokes --B $BS --nev 0 --dt 0.1 --steps 20000 \
           --sample-every 20 --sv-every 20 -o "$OUT/N2000_stokes_s$s.json"
    done ;;
n16000)  # the 300 lowest modes; 2 packings normal (the second in n16000b), 1 Stokes
    $S -n 16000 --seed 1 --model normal --B $BS --nev 300 --dt 0.1 --steps 50000 \
       --sample-every 10 --sv-every 50 -o "$OUT/N16000_normal_s1.json"
    $S -n 16000 --seed 1 --model stokes --B $BS --nev 300 --dt 0.1 --steps 10000 \
       --sample-every 10 --sv-every 50 -o "$OUT/N16000_stokes_s1.json" ;;
n16000b) # a second packing at the two ends, shorter production (the time this machine had)
    $S -n 16000 --seed 2 --model normal --B 1e-8 1e-4 --nev 300 --dt 0.1 --steps 30000 \
       --sample-every 10 --sv-every 50 -o "$OUT/N16000_normal_s2.json" ;;
stokes)  # the Stokes control: packings 2 and 3 at N = 2000, B = 1e-3 at half the dt (at dt = 0.1
         # the step guard stops it), and packing 1 at N = 16000
    for s in 2 3; do
        $S -n 2000 --seed $s --model stokes --B 1e-8 1e-7 1e-6 1e-5 1e-4 --nev 0 --dt 0.1 \
           --steps 20000 --sample-every 20 --sv-every 20 -o "$OUT/N2000_stokes_s$s.json"
    done
    $S -n 2000 --seed 1 --model stokes --B 1e-3 --nev 0 --dt 0.05 --steps 40000 \
       --sample-every 40 --sv-every 40 -o "$OUT/N2000_stokes_s1_dt0.05.json"
    $S -n 16000 --seed 1 --model stokes --B $BS --nev 300 --dt 0.1 --steps 10000 \
       --sample-every 10 --sv-every 50 -o "$OUT/N16000_stokes_s1.json" ;;
n16000c) # the stressed runs on the modes of H at N = 16000 (packing 1 again, packing 2), then
         # packing 2 at the B values between
    $S -n 16000 --seed 1 --model normal --B 1e-4 --nev 300 --dt 0.1 --steps 50000 \
       --sample-every 10 --sv-every 50 --redo-stressed -o "$OUT/N16000_normal_s1.json"
    $S -n 16000 --seed 2 --model normal --B $BS --nev 300 --dt 0.1 --steps 30000 \
       --sample-every 10 --sv-every 50 --kinds stressed -o "$OUT/N16000_normal_s2_str.json"
    $S -n 16000 --seed 2 --model normal --B 1e-7 1e-6 1e-5 1e-3 --nev 300 --dt 0.1 --steps 30000 \
       --kinds unstressed --linear-from "$OUT/N16000_normal_s2_unstr.json" \
       -o "$OUT/N16000_normal_s2_unstr.json"
    for B in 1e-6 1e-3 1e-5 1e-7; do
        $S -n 16000 --seed 2 --model normal --B $B --nev 300 --dt 0.1 --steps 30000 \
           --sample-every 10 --sv-every 50 --kinds nonlinear -o "$OUT/N16000_normal_s2_nl.json"
    done ;;
dtcheck) # the nonlinear run at the paper's B at half the dt (same time spans)
    $S -n 2000 --seed 1 --model normal --B 1e-4 --nev 0 --dt 0.05 --steps 120000 --equil 12096 \
       --sample-every 40 --sv-every 40 --nonlinear-only -o "$OUT/N2000_normal_s1_dt0.05.json" ;;
*) echo "unknown stream $STREAM" >&2; exit 2 ;;
esac

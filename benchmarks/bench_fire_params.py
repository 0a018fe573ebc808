#!/usr/bin/env python3
"""FIRE's parameters over seeds: iterations (deterministic) and time to the packing tolerance.

    .venv/bin/python benchmarks/bench_fire_params.py -n 8000 --seeds 1 2 3 4 5 \\
        --json docs/benchmarks/fire-params.jsonl

Second lever: FIRE's own parameters, measured over seeds, not one.
From ``granmpi pack``'s random start (phi = 0.74), each parameter set of
``SETS`` (granmpi's defaults, LAMMPS's FIRE 2.0 defaults, and one change at a
time) minimises to ``--ftol``; the iteration count is exact (the trajectory
is deterministic and rank-independent), the wall time is that of the loop.
Prints per set the median and the range of the iterations over the seeds.
"""

import argparse
import dataclasses
import json
import time

import numpy as np
from mpi4py import MPI

from granmpi.minimize import FireParameters, fire
from granmpi.packing import box_for, random_start

BASE = FireParameters()
SETS = {
    "granmpi": {},
    "lammps defaults (delay 20, alpha 0.25)": dict(n_delay=20, alpha_start=0.25),
    "n_delay 10": dict(n_delay=10),
    "alpha_start 0.25": dict(alpha_start=0.25),
    "f_alpha 0.98": dict(f_alpha=0.98),
    "dt_max 1.0": dict(dt_max=1.0),
    "dt_max 0.35": dict(dt_max=0.35),
    "f_inc 1.2": dict(f_inc=1.2),
    "n_delay 3": dict(n_delay=3),
    "alpha_start 0.05": dict(alpha_start=0.05),
    "f_alpha 0.995": dict(f_alpha=0.995),
    "dt_max 0.6": dict(dt_max=0.6),
    "f_dec 0.7": dict(f_dec=0.7),
}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", type=int, default=8000)
    ap.add_argument("--phi", type=float, default=0.74)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--ftol", type=float, default=1e-13)
    ap.add_argument("--sets", nargs="+", default=list(SETS))
    ap.add_argument("--json")
    args = ap.parse_args()
    comm = MPI.COMM_WORLD
    n = args.n
    box = np.full(3, box_for(n, args.phi, 1.0))
    starts = {}
    for seed in args.seeds:
        gid, x0 = random_start(comm, n, box, seed)
        starts[seed] = (x0, gid)
    for name in args.sets:
        params = dataclasses.replace(BASE, **SETS[name])
        its, secs = [], []
        for seed, (x0, gid) in starts.items():
            t = time.perf_counter()
            r = fire(comm, gid, x0.copy(), box, args.ftol, params=params)
            secs.append(time.perf_counter() - t)
            its.append(r.iterations)
        rec = dict(N=n, set=name, params=dataclasses.asdict(params), seeds=args.seeds,
                   iterations=its, seconds=secs, ranks=comm.Get_size(),
                   date=time.strftime("%Y-%m-%d %H:%M"))
        if comm.Get_rank() == 0:
            print(f"{name:40s} iterations median {int(np.median(its))} (range {min(its)} to "
                  f"{max(its)}): {its}; seconds median {np.median(secs):.2f}", flush=True)
            if args.json:
                with open(args.json, "a") as f:
                    f.write(json.dumps(rec) + "\n")


if __name__ == "__main__":
    main()

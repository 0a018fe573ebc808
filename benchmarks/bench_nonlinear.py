#!/usr/bin/env python3
"""One DPD-VV step of the full equation of motion against one linear step, side by side.

    mpirun -n 1 .venv/bin/python benchmarks/bench_nonlinear.py P.h5 --json nl.jsonl
    mpirun -n 2 --oversubscribe .venv/bin/python benchmarks/bench_nonlinear.py P.h5 --json nl.jsonl

Reads a packing, builds for the 'normal' and 'stokes' models (the paper's
eta = 0.158, B = 1e-4, dt = 0.005) a :class:`granmpi.dynamics.NonlinearIntegrator`
and a linear :class:`granmpi.dynamics.Integrator` with the matrix-free contact
H (what ``granmpi md`` uses), and two noiseless nonlinear runs from thermal
velocities at T = B / eta: ``nve`` (no damping: the system of a LAMMPS
``fix nve`` step) and ``normal_noiseless`` (contact force and normal dashpot:
LAMMPS's ``gran/hooke``); warms each up, then times ``--batch`` steps of
each in ``--reps`` interleaved rounds (order rotating), the largest time over
the ranks between barriers; prints medians per step and the ratios
nonlinear / linear, and appends one JSON line to ``--json``. ``--smoke``:
one round of two steps each.
"""

import time

import numpy as np
from mpi4py import MPI

import harness  # benchmarks/ is the script's folder

from granmpi.dynamics import Integrator
from granmpi.io import read_packing
from granmpi.dynamics import NonlinearIntegrator
from granmpi.operators import contact_hessian, damping_operator


def main():
    ap = harness.parser(__doc__.splitlines()[0])
    ap.add_argument("packing")
    ap.add_argument("--rounds", "--reps", dest="reps", type=int, default=7,
                    help="interleaved rounds (default 7)")
    ap.add_argument("--batch", type=int, default=20, help="steps per timing (default 20)")
    ap.add_argument("--json", help="append the record (a JSON line) to this file")
    args = ap.parse_args()
    if args.smoke:
        args.reps, args.batch = 1, 2
    comm = MPI.COMM_WORLD
    p = read_packing(comm, args.packing)
    H = contact_hessian(p)
    objs, runners = [], {}
    for model in ("normal", "stokes"):
        d = damping_operator(model, H, p)
        lin = Integrator(H, d, 1.0, 0.005, 1e-4, 0, p.offset, len(p.positions), limit=1.0)
        nl = NonlinearIntegrator(p, model, 0.005, 1e-4, 0)
        objs += [lin, d, nl]
        runners[f"linear_{model}"], runners[f"nonlinear_{model}"] = lin, nl
    # without noise, from thermal velocities at T = B / eta (what LAMMPS runs): NVE (no
    # damping at all) and the normal model's contact force and dashpot (LAMMPS gran/hooke)
    rng = np.random.default_rng(4928)
    v0 = rng.normal(0.0, np.sqrt(1e-4 / 0.158), (p.n, 3))
    v0 -= v0.mean(axis=0)
    v0 = v0[p.offset:p.offset + len(p.positions)].ravel()
    for name, model in (("nve", "stokes"), ("normal_noiseless", "normal")):
        nl = NonlinearIntegrator(p, model, 0.005, 0.0, 0, eta_s=0.0)
        nl.restore(dict(u=np.zeros_like(v0), v=v0, step=0))
        objs.append(nl)
        runners[f"nonlinear_{name}"] = nl
    for r in runners.values():
        for _ in range(args.batch):
            r.step()
    times = harness.interleaved({k: r.step for k, r in runners.items()}, args.reps,
                                batch={k: args.batch for k in runners}, comm=comm)
    med = {k: float(np.median(v)) for k, v in times.items()}
    rec = dict(N=p.n, ranks=comm.Get_size(), reps=args.reps, batch=args.batch,
               seconds=med, ratio_normal=med["nonlinear_normal"] / med["linear_normal"],
               ratio_stokes=med["nonlinear_stokes"] / med["linear_stokes"],
               ratio_nve_vs_normal=med["nonlinear_nve"] / med["nonlinear_normal"],
               rebuilds={k: runners[k].rebuilds for k in runners if k.startswith("non")},
               date=time.strftime("%Y-%m-%d %H:%M"), revision=harness.revision(),
               load=harness.loadavg())
    if comm.Get_rank() == 0:
        print(f"N = {p.n}, {comm.Get_size()} ranks: " + ", ".join(
            f"{k} {1e3 * v:.3f} ms" for k, v in med.items())
            + f"; nonlinear / linear: normal {rec['ratio_normal']:.2f}, "
              f"stokes {rec['ratio_stokes']:.2f}")
        harness.append_record(args.json, rec)
    for o in reversed(objs):
        o.destroy()
    H.destroy()


if __name__ == "__main__":
    main()

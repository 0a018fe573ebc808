#!/usr/bin/env python3
"""The inner solves of ``granmpi modes --method sinvert-cg``, timed alone.

    mpirun -n P .venv/bin/python benchmarks/bench_sinvert_solves.py PACKING.h5 \\
        --solves 10 --json out.jsonl

Builds the Hessian and the SLEPc spectral transformation exactly as
``granmpi modes --method sinvert-cg`` does (``granmpi.modes._configure``:
shift-and-invert at the same target, CG with GAMG to the same relative
tolerance ``modes.INNER_RTOL``), sets it up (the GAMG hierarchy), and applies
it to ``--solves`` random vectors orthogonal to the translations: each
application is one solve of (H - sigma I) x = b, the operation a Krylov-Schur
iteration of the eigensolver repeats. Prints (and appends as one JSON line)
the set-up time, the median time per solve, the CG iterations per solve, the
largest true relative residual and the peak memory of this rank.

Its use is strong scaling at sizes where the whole eigensolve is too long to
run on every rank count: the solves are most of the eigensolver's time
(``docs/benchmarks/scale-512000.md``), and the same solves on 1 and 2 ranks
are the same work (the iteration counts are reported to show it).
"""

import argparse
import json
import os
import resource
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


from harness import shown  # noqa: E402 (benchmarks/ is the script's folder)



def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("packing")
    ap.add_argument("--solves", type=int, default=10)
    ap.add_argument("--json", help="append the result as one JSON line")
    args = ap.parse_args()

    import petsc4py
    petsc4py.init(sys.argv[:1])
    from mpi4py import MPI
    from petsc4py import PETSc
    from slepc4py import SLEPc

    from granmpi import modes
    from granmpi.io import read_packing
    from granmpi.operators import assemble_hessian, translation_vectors

    comm = MPI.COMM_WORLD
    t0 = time.perf_counter()
    packing = read_packing(comm, args.packing)
    H = assemble_hessian(packing)
    t_assemble = time.perf_counter() - t0
    eps = SLEPc.EPS().create(comm)
    eps.setOperators(H)
    eps.setProblemType(SLEPc.EPS.ProblemType.HEP)
    # as lowest_modes(method="sinvert-cg") with its defaults (nev 50, tol 1e-10, zero_tol 1e-9)
    modes._configure(eps, "sinvert-cg", 50, 1e-10, None, modes._zero_threshold(H, 1e-9))
    translations = translation_vectors(H)
    eps.setDeflationSpace(translations)
    st = eps.getST()
    ksp = st.getKSP()
    comm.Barrier()
    t0 = time.perf_counter()
    eps.setUp()  # builds (H - sigma I) and the GAMG hierarchy
    comm.Barrier()
    t_setup = time.perf_counter() - t0
    shift = st.getShift()
    b, x, r = (H.createVecRight() for _ in range(3))
    rng = np.random.default_rng(1)
    lo, hi = H.getOwnershipRange()
    times, its, res = [], [], []
    for s in range(args.solves):
        full = rng.standard_normal(H.getSize()[0])  # the same vectors on any rank count
        b.setArray(full[lo:hi])
        for t in translations:
            b.axpy(-b.dot(t), t)
        comm.Barrier()
        t0 = time.perf_counter()
        st.apply(b, x)
        comm.Barrier()
        times.append(time.perf_counter() - t0)
        its.append(ksp.getIterationNumber())
        H.mult(x, r)  # (H - sigma I) x - b
        r.axpy(-shift, x)
        r.axpy(-1.0, b)
        res.append(r.norm() / b.norm())
    rss = comm.allreduce(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, op=MPI.MAX)
    result = dict(packing=shown(os.path.abspath(args.packing)), n=packing.n, ranks=comm.Get_size(),
                  assemble_s=t_assemble, setup_s=t_setup, solve_s_median=float(np.median(times)),
                  solve_s=times, cg_iterations=its, max_relative_residual=max(res),
                  inner_rtol=modes.INNER_RTOL, shift=shift, peak_rss_kib_max_rank=rss,
                  petsc=".".join(map(str, PETSc.Sys.getVersion())))
    if comm.Get_rank() == 0:
        print(json.dumps(result), flush=True)
        if args.json:
            with open(args.json, "a") as f:
                f.write(json.dumps(result) + "\n")
    for v in (b, x, r, *translations):
        v.destroy()
    eps.destroy()
    H.destroy()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

#!/usr/bin/env python3
"""Force evaluations of other minimisers against granmpi's FIRE, from the same random starts.

    .venv/bin/python benchmarks/bench_minimizers.py -n 8000 --seeds 1 2 3 \\
        --methods fire lbfgs:10 lbfgs:30 --json docs/benchmarks/minimizers.jsonl
    .venv/bin/python benchmarks/bench_minimizers.py -n 2000 --seeds 1 \\
        --methods fire pfire:1.0:0.1 pfire:0.5:0.1 pfire:2.0:0.1 pfire:1.0:1.0

The question here: whether another minimiser needs far fewer force evaluations than
FIRE on these packings (phi = 0.74 from uniformly random positions). This
counts them; it does not time them (the other methods here run on numpy and
scipy in one process, and their cost per evaluation is not granmpi's):

- ``fire``: granmpi's FIRE 2.0 (``granmpi.packing.make_packing``'s first
  minimisation, the same start), one force evaluation an iteration;
- ``lbfgs:M``: scipy's L-BFGS-B with M correction pairs (Moré-Thuente line
  search on the energy, ``gtol`` 1e-14). Its line search compares energies, so
  it stops near a largest force of 1e-8, where energy changes fall below the
  energy's rounding: compare the counts to reach 1e-8;
- ``pfire:DTMAX:C``: FIRE on the preconditioned force P^-1 F (Packwood et al.,
  J. Chem. Phys. 144, 164109, 2016): P the graph Laplacian of the pairs in
  contact plus C times the identity, rebuilt every 20 steps and factored
  exactly (SuperLU): the best case of such a preconditioner, whatever a
  distributed solve would cost. DTMAX is its largest time step;
- ``freeze``: FIRE (the same loop, no preconditioner, time step up to 0.5) that
  also stops every particle whose own power F_i . v_i is negative: local
  dissipation where FIRE's global power test lets regions climb while the
  rest descends;
- ``npfire``: that loop with neither, a check of it against ``fire``.

Prints, for each method and seed, the evaluations to reach a largest force of
1e-2, 1e-4, 1e-6, 1e-8 and 1e-13 (-1: not reached).
"""

import argparse
import json
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from mpi4py import MPI
from scipy.optimize import minimize
from scipy.spatial import cKDTree

from granmpi import minimize as gmin
from granmpi.packing import box_for, make_packing, random_start

MARKS = (1e-2, 1e-4, 1e-6, 1e-8, 1e-13)


class Harmonic:
    """Energy and forces of harmonic spheres (diameter 1, k = 1) in a periodic cube,
    by a k-d tree each call (independent of granmpi's pair lists)."""

    def __init__(self, n, side):
        self.n, self.side = n, side
        self.largest = []  # the largest force of every evaluation

    def __call__(self, x, cutoff=1.0):
        x = np.mod(x.reshape(-1, 3), self.side)
        p = cKDTree(x, boxsize=self.side).query_pairs(cutoff, output_type="ndarray")
        d = x[p[:, 0]] - x[p[:, 1]]
        d -= self.side * np.rint(d / self.side)
        r = np.sqrt((d * d).sum(axis=1))
        overlap = np.maximum(1.0 - r, 0.0)
        w = (overlap / r)[:, None] * d
        f = np.empty((self.n, 3))
        for c in range(3):
            f[:, c] = (np.bincount(p[:, 0], w[:, c], self.n)
                       - np.bincount(p[:, 1], w[:, c], self.n))
        self.largest.append(float(np.sqrt((f * f).sum(axis=1)).max()))
        return 0.5 * float((overlap * overlap).sum()), f, p, r


def run_fire(n, seed):
    largest = []
    exact_sum = gmin.exact_sum

    def traced(comm, terms, **kw):
        out = exact_sum(comm, terms, **kw)
        if kw.get("return_max"):
            largest.append(float(np.sqrt(out[1][2])))
        return out

    gmin.exact_sum = traced
    try:
        make_packing(MPI.COMM_SELF, n, 0.74, seed)
    finally:
        gmin.exact_sum = exact_sum
    return largest


def run_lbfgs(n, seed, m):
    side = box_for(n, 0.74, 1.0)
    _, x0 = random_start(MPI.COMM_SELF, n, np.full(3, side), seed)
    model = Harmonic(n, side)

    def fun(flat):
        e, f, _, _ = model(flat)
        return e, -f.ravel()

    minimize(fun, x0.ravel(), jac=True, method="L-BFGS-B",
             options=dict(maxcor=m, gtol=1e-14, ftol=0.0, maxiter=10**6, maxfun=10**6))
    return model.largest


def run_numpy_fire(n, seed, dt_max, c_stab=None, freeze=False, every=20, max_iter=200000):
    """FIRE 2.0 in numpy (granmpi's parameters), on P^-1 F if ``c_stab`` is given."""
    side = box_for(n, 0.74, 1.0)
    _, x = random_start(MPI.COMM_SELF, n, np.full(3, side), seed)
    model = Harmonic(n, side)
    v = np.zeros_like(x)
    dt, alpha, n_pos = 0.1 * dt_max, 0.1, 0
    _, f, p, r = model(x)
    for it in range(max_iter):
        if model.largest[-1] < 1e-13:
            break
        if c_stab is not None and it % every == 0:
            c = r < 1.0
            a, b = p[c, 0], p[c, 1]
            w = sp.coo_matrix((np.ones(2 * len(a)), (np.r_[a, b], np.r_[b, a])),
                              shape=(n, n)).tocsr()
            lu = spla.splu((sp.diags(np.asarray(w.sum(axis=1)).ravel() + c_stab) - w).tocsc())
        g = lu.solve(f) if c_stab is not None else f
        if freeze:
            v[(f * v).sum(axis=1) < 0.0] = 0.0
        if (f * v).sum() > 0:
            n_pos += 1
            if n_pos > 5:
                dt, alpha = min(dt * 1.1, dt_max), alpha * 0.99
        else:
            n_pos, dt, alpha = 0, max(dt * 0.5, 0.002), 0.1
            x -= 0.5 * dt * v
            v[:] = 0.0
        v += dt * g
        vn, gn = np.sqrt((v * v).sum()), np.sqrt((g * g).sum())
        if gn > 0:
            v = (1.0 - alpha) * v + alpha * vn / gn * g
        x += dt * v
        _, f, p, r = model(x)
    return model.largest


def marks(largest):
    a = np.asarray(largest)
    return {f"{m:g}": int(np.argmax(a < m)) if (a < m).any() else -1 for m in MARKS}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("-n", type=int, default=8000)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--methods", nargs="+", default=["fire", "lbfgs:10", "lbfgs:30"])
    ap.add_argument("--json", help="append one line per run to this file")
    args = ap.parse_args()
    for seed in args.seeds:
        for method in args.methods:
            name, *opts = method.split(":")
            t = time.perf_counter()
            if name == "fire":
                largest = run_fire(args.n, seed)
            elif name == "lbfgs":
                largest = run_lbfgs(args.n, seed, int(opts[0]))
            elif name == "pfire":
                largest = run_numpy_fire(args.n, seed, float(opts[0]), float(opts[1]))
            elif name == "npfire":
                largest = run_numpy_fire(args.n, seed, 0.5)
            elif name == "freeze":
                largest = run_numpy_fire(args.n, seed, 0.5, freeze=True)
            else:
                raise SystemExit(f"unknown method {method!r}: fire, npfire, lbfgs:M, pfire:DTMAX:C or freeze")
            rec = dict(N=args.n, seed=seed, method=method, evaluations=len(largest),
                       smallest=min(largest), first_below=marks(largest),
                       seconds=time.perf_counter() - t)
            print(json.dumps(rec), flush=True)
            if args.json:
                with open(args.json, "a") as out:
                    out.write(json.dumps(rec) + "\n")


if __name__ == "__main__":
    main()

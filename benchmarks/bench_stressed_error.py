#!/usr/bin/env python3
"""Speed against error of the reduced Lyapunov sampler, against the dense Lyapunov solution.

    .venv/bin/python benchmarks/bench_stressed_error.py p1000.h5 --ns 16 32 64 128 256 512 \\
        --samples 300 --out docs/benchmarks/stressed-error.jsonl

One process, one rank (the reference is dense). The reference: the
stationary covariance of ``m u'' + Gamma u' + K u = F^R`` (normal damping,
the paper's eta_n and B), the Lyapunov equation of order 2 (3N - 3) solved
in the eigenbasis of the stressed K (:func:`granmpi.lyapunov.modal_lyapunov`,
its residual recorded) (``--cache PREFIX`` keeps
it in PREFIX_{kap,E,S}.npy). For each n: K_l of the lowest ``--modes`` modes
and S_v of the lowest shell from the sampler's exact quadratic forms, Psi
(the mean cosine between touching particles' velocities, paper eq. 16)
from ``--samples`` samples of the sampler and of the reference (its
Cholesky factor), the estimate the sampler records (the larger of twice
the change from n/2 to n and the complement's share), the set-up time
(n CG solves with Gamma) and the time per sample.
S_v's plane waves are those of the lowest shell, |n|^2 = 1
(:func:`granmpi.modes.planewaves.plane_wave_block`). Inputs: ``granmpi pack -n 1000
--seed 2 -o p1000.h5``. ``--smoke``: n = 8 and 16, 4 modes, 3 samples.
"""

import os
import time

import numpy as np

import harness  # benchmarks/ is the script's folder

B, ETA = 1e-4, 0.158


def reference(K, damping, cache, restart=20):
    from granmpi.lyapunov import modal_lyapunov
    from granmpi.operators import to_dense

    if cache and os.path.exists(cache + "_S.npy"):
        return (np.load(cache + "_kap.npy"), np.load(cache + "_E.npy"),
                np.load(cache + "_S.npy"), dict(seconds=0.0, cached=True))
    t = time.perf_counter()
    kap, E = np.linalg.eigh(to_dense(K))
    kap, E = kap[3:], E[:, 3:]
    g = E.T @ to_dense(damping.matrix) @ E
    eig_seconds = time.perf_counter() - t
    S, info = modal_lyapunov(kap, g, 1.0, B, restart=restart)
    info.update(seconds=time.perf_counter() - t, eigh_seconds=eig_seconds)
    print(f"[bench] reference: {info}", flush=True)
    if cache:
        np.save(cache + "_kap.npy", kap)
        np.save(cache + "_E.npy", E)
        np.save(cache + "_S.npy", S)
    return kap, E, S, info


def main():
    ap = harness.parser(__doc__.splitlines()[0], out=True)
    ap.add_argument("packing")
    ap.add_argument("--ns", type=int, nargs="+", default=[16, 32, 64, 128, 256])
    ap.add_argument("--modes", type=int, default=20, help="K_l of the lowest this many modes")
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--relax", type=float, nargs="+", default=[0.0],
                    help="relaxation times of the sampler (0: none), each with every n")
    ap.add_argument("--cache", default=None)
    ap.add_argument("--restart", type=int, default=20,
                    help="GMRES restart of the reference's Lyapunov solve (memory: restart + 12 "
                         "blocks of (3N)^2 doubles)")
    args = ap.parse_args()
    if args.smoke:
        args.ns, args.modes, args.samples = [8, 16], 4, 3

    from mpi4py import MPI

    from granmpi.exact import ESTIMATE_FACTOR
    from granmpi.io import read_packing
    from granmpi.noise import normal_forces
    from granmpi.observables import PsiCalculator
    from granmpi.operators import assemble_hessian, damping_operator
    from granmpi.modes.planewaves import plane_wave_block
    from granmpi.reduced import ReducedSampler, relative_change

    comm = MPI.COMM_SELF
    p = read_packing(comm, args.packing)
    K = assemble_hessian(p, stressed=True)
    damping = damping_operator("normal", K, p, eta_n=ETA)
    kap, E, S, ref_info = reference(K, damping, args.cache, args.restart)
    r = len(kap)
    cvv = E @ S[r:, r:] @ E.T
    m = args.modes
    waves = plane_wave_block(p.positions, p.box, 18)  # the lowest shell: 3 vectors x 6
    waves_mf = waves.reshape(-1, 3, waves.shape[1]) - waves.reshape(-1, 3, waves.shape[1]).mean(0)
    waves_mf = waves_mf.reshape(waves.shape)
    exact_kl = 0.5 * np.einsum("al,ab,bl->l", E[:, :m], cvv, E[:, :m])
    exact_sv = np.einsum("ac,ab,bc->", waves_mf, cvv, waves_mf) / (3 * p.n)
    align = PsiCalculator(p)
    vec = K.createVecLeft()

    def psi_of(v):
        vec.setArray(v)
        return float(np.mean(align.sample(vec)))

    L = np.linalg.cholesky(S[r:, r:] + 1e-14 * np.abs(S).max() * np.eye(r))
    psi_ref = np.mean([psi_of(E @ (L @ normal_forces(99, s, np.arange(-(-r // 3))).ravel()[:r]))
                       for s in range(args.samples)])
    rev = harness.revision()
    rows = []
    for n, relax in ((n, relax) for n in args.ns for relax in args.relax):
        t = time.perf_counter()
        s = ReducedSampler(p, K, damping, kap[:n], E[:, :n].T, B, 7, eta_n=ETA, need_u=False,
                           relax_time=relax)
        setup = time.perf_counter() - t
        full, half, rest = s.quadratic(np.hstack([E[:, :m], waves]), complement=True)
        share = max(float(np.max(np.abs(rest[:m] / full[:m]))),
                    abs(rest[m:].sum() / full[m:].sum()))
        kl, sv = 0.5 * full[:m], full[m:].sum() / (3 * p.n)
        kl_h, sv_h = 0.5 * half[:m], half[m:].sum() / (3 * p.n)
        t = time.perf_counter()
        psi = []
        for i in range(args.samples):
            s.sample(i)
            psi.append(psi_of(s.v.getArray(readonly=True)))
        per_sample = (time.perf_counter() - t) / args.samples
        s.destroy()
        row = dict(n=n, relax_time=relax, kl_error=float(np.max(np.abs(kl / exact_kl - 1))),
                   sv_error=float(sv / exact_sv - 1), psi=float(np.mean(psi)),
                   psi_reference=float(psi_ref), psi_error=float(np.mean(psi) / psi_ref - 1),
                   change=relative_change(np.append(kl, sv), np.append(kl_h, sv_h)),
                   complement_share=share,
                   estimate=max(share, ESTIMATE_FACTOR * relative_change(np.append(kl, sv),
                                                                         np.append(kl_h, sv_h))),
                   setup_seconds=setup, seconds_per_sample=per_sample)
        rows.append(row)
        print(harness.append_record(None, row), flush=True)
    record = dict(revision=rev, packing=os.path.basename(args.packing), n_particles=p.n,
                  modes=m, samples=args.samples, reference=ref_info,
                  exact_kl=exact_kl.tolist(), exact_sv=float(exact_sv), rows=rows)
    harness.append_record(args.out, record)


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""The reduced Lyapunov sampler against a long stressed DPD-VV run of the same packing.

    .venv/bin/granmpi pack -n 16000 --seed 1 -o p16000.h5
    .venv/bin/granmpi modes p16000.h5 --hessian-model stressed --nev 300 --store-vectors
    cp p16000.h5 md16000.h5
    .venv/bin/granmpi md md16000.h5 --hessian-model stressed --model normal --dt 0.1 \\
        --steps 50000 --sv-every 50 --psi-every 50
    .venv/bin/python benchmarks/bench_stressed_md.py md16000.h5 --ns 64 128 300 \\
        --samples 100 --out docs/benchmarks/stressed-md.jsonl

The DPD-VV run (``/results/normal/md``, the stored modes of K) gives K_l
averaged over the lowest, middle and highest third of the stored modes, S_v
at the lowest shell and Psi, each with its blocking error; its K_l carry
DPD-VV's time-step bias (below 3e-4 at omega_max dt = 0.26). For each n
(at most the stored modes) the reduced sampler gives the same averages of
its expected K_l and S_v, and Psi from ``--samples`` samples. S_v's plane
waves are those of the lowest shell, |n|^2 = 1
(:func:`granmpi.modes.planewaves.plane_wave_block`). ``--smoke``: the smallest n
given (at most 8), no relaxation, 2 samples. ``--relax-dt``: the relaxation's DPD-VV
steps (default 0.1, the sampler's); the step's bias on Psi is measured this way.
``--relax-gap``: the chain's gaps (``ReducedSampler(relax_gap=...)``). Besides the
expected values of the reduced solution, each row holds the samples' own means of
S_v(q_1) and of the K_l thirds over their DPD-VV values, with errors from batch
means (``--batch`` samples a batch: a chain's samples are correlated).
"""

import os
import time

import numpy as np

import harness  # benchmarks/ is the script's folder


def thirds(values):
    return [float(np.mean(part)) for part in np.array_split(np.asarray(values), 3)]


def main():
    ap = harness.parser(__doc__.splitlines()[0], out=True)
    ap.add_argument("file")
    ap.add_argument("--ns", type=int, nargs="+", default=[64, 128, 300])
    ap.add_argument("--samples", type=int, default=100)
    ap.add_argument("--relax", type=float, nargs="+", default=[0.0, 30.0],
                    help="relaxation times of the sampler, each with every n")
    ap.add_argument("--relax-dt", type=float, nargs="+", default=[0.1],
                    help="DPD-VV steps of the relaxation, each with every relaxation time > 0")
    ap.add_argument("--relax-gap", type=float, nargs="+", default=[0.0],
                    help="the chain's gaps (0: independent draws), each with every relaxation "
                         "time > 0")
    ap.add_argument("--batch", type=int, default=10,
                    help="samples per batch for the sample means' errors")
    args = ap.parse_args()
    if args.smoke:
        args.ns, args.relax, args.samples = [min(8, *args.ns)], [0.0], 2

    import h5py
    from mpi4py import MPI

    from granmpi.io import read_mode_vectors, read_packing
    from granmpi.observables import PsiCalculator
    from granmpi.operators import assemble_hessian, damping_operator
    from granmpi.modes.planewaves import plane_wave_block

    comm = MPI.COMM_WORLD
    with h5py.File(args.file, "r") as f:
        g = f["results/normal/md"]
        a = dict(g.attrs)
        k_md, k_err = g["kinetic_energy"][()], g["kinetic_energy_err"][()]
        exact = np.flatnonzero(g["sv_exact_shell"][()]) if "sv_exact_shell" in g else [0]
        md = dict(K_thirds=thirds(k_md),
                  K_thirds_err=[float(np.sqrt(np.sum(e**2)) / len(e))
                                for e in np.array_split(k_err, 3)],
                  sv_low=float(g["sv"][exact[0]]), sv_low_err=float(g["sv_err"][exact[0]]),
                  psi=float(a["psi_mean"]), psi_err=float(a["psi_mean_err"]),
                  B=float(a["B"]), dt=float(a["dt"]), steps=int(a["production_steps"]))
    p = read_packing(comm, args.file)
    lo = p.offset
    kappa, vectors = read_mode_vectors(comm, args.file, lo, lo + len(p.positions))
    K = assemble_hessian(p, stressed=True)
    damping = damping_operator("normal", K, p, eta_n=float(a["eta_n"]))
    waves = plane_wave_block(p.positions, p.box, 18)  # the lowest shell: 3 vectors x 6
    align = PsiCalculator(p)

    from granmpi.reduced import ReducedSampler

    rows = []
    runs = [(n, relax, dt, gap) for n in args.ns for relax in args.relax
            for dt in (args.relax_dt if relax > 0 else args.relax_dt[:1])
            for gap in (args.relax_gap if relax > 0 else [0.0])]
    columns = np.hstack([vectors.T, waves])
    for n, relax, dt, gap in runs:
        t = time.perf_counter()
        s = ReducedSampler(p, K, damping, kappa[:n], vectors[:n], md["B"], 11,
                           eta_n=float(a["eta_n"]), need_u=False, relax_time=relax,
                           relax_dt=dt, relax_gap=gap)
        setup = time.perf_counter() - t
        full, half = s.quadratic(columns)
        m = len(kappa)
        kl = 0.5 * full[:m]
        sv = full[m:].sum() / (3 * p.n)
        t = time.perf_counter()
        psi, sv_samples, k_samples = [], [], []
        for i in range(args.samples):
            s.sample(i)
            psi.append(float(comm.allreduce(align.sample(s.v).sum())) / p.n)
            proj = np.array(comm.allreduce(columns.T @ s.v.getArray(readonly=True)))
            k_samples.append(thirds(0.5 * proj[:m] ** 2))
            sv_samples.append(float((proj[m:] ** 2).sum()) / (3 * p.n))
        per = (time.perf_counter() - t) / args.samples
        s.destroy()

        def batched(values):  # mean and its error from batch means (samples may be a chain)
            values = np.asarray(values, dtype=np.float64)
            b = max(1, min(args.batch, len(values) // 2))
            means = values[:len(values) // b * b].reshape(-1, b, *values.shape[1:]).mean(axis=1)
            return values.mean(axis=0), means.std(axis=0, ddof=1) / np.sqrt(len(means))

        sv_mean, sv_err = batched(sv_samples)
        k_mean, k_err = batched(k_samples)
        psi_mean, psi_err = batched(psi)
        row = dict(n=n, relax_time=relax, relax_dt=dt, relax_gap=gap, K_thirds=thirds(kl),
                   sv_low=float(sv), psi=float(psi_mean), psi_err=float(psi_err),
                   K_ratio=[x / y for x, y in zip(thirds(kl), md["K_thirds"])],
                   sv_ratio=float(sv) / md["sv_low"], psi_ratio=float(psi_mean) / md["psi"],
                   psi_ratio_err=float(psi_err) / md["psi"],
                   sv_samples_ratio=float(sv_mean) / md["sv_low"],
                   sv_samples_ratio_err=float(sv_err) / md["sv_low"],
                   K_samples_ratio=[float(x / y) for x, y in zip(k_mean, md["K_thirds"])],
                   K_samples_ratio_err=[float(x / y) for x, y in zip(k_err, md["K_thirds"])],
                   batch=args.batch, samples=args.samples,
                   setup_seconds=setup, seconds_per_sample=per)
        rows.append(row)
        if comm.Get_rank() == 0:
            print(harness.append_record(None, row), flush=True)
    if comm.Get_rank() == 0:
        harness.append_record(args.out, dict(revision=harness.revision(),
                                             file=os.path.basename(args.file), n=p.n,
                                             modes=len(kappa), md=md, rows=rows))
        print(harness.append_record(None, md))


if __name__ == "__main__":
    main()

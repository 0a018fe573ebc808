#!/usr/bin/env python3
"""The stressed K under normal damping against the paper's H: cost of a sample and of a path.

    # one exact sample: the unstressed normal sampler (CG with H) against the reduced
    # Lyapunov sampler of K (n modes of K given; velocities only, with the displacements,
    # and with both and the relaxation of --relax time units),
    # interleaved rounds in one process; K's modes timed separately
    mpirun -n 2 .venv/bin/python benchmarks/bench_stressed.py sample p16000.h5 --modes 128 \\
        --rounds 5 --out docs/benchmarks/stressed-sample-16000.json

    # the whole path per packing: granmpi modes + granmpi sample, unstressed and stressed,
    # one after the other on copies of the packing (wall time of each command)
    .venv/bin/python benchmarks/bench_stressed.py path p64000.h5 --ranks 2 --nev 50 \\
        --samples 100 --out docs/benchmarks/stressed-path-64000.json

    # one exact Stokes sample of K (u and v): K^(-1/2) by Lanczos against the same with
    # the lowest modes of K given (exact on their span, a Chebyshev series beyond), and
    # the unstressed Stokes sampler (CG with H), interleaved rounds in one process
    .venv/bin/python benchmarks/bench_stressed.py stokes p16000.h5 --modes 30 --rounds 3 \
        --out docs/benchmarks/stressed-stokes.jsonl

Inputs: ``granmpi pack -n 16000 --seed 1 -o p16000.h5`` (and 64000). Every record
is one JSON line appended to ``--out``: the git revision, the load average
before and after, the times. ``--smoke``: 8 modes, one round, a short relaxation
(``sample``); one rank, 4 modes, 2 samples (``path``).
"""

import json
import os
import shutil
import sys
import tempfile
import time

import harness  # benchmarks/ is the script's folder


def _load():
    """The load averages as the records hold them: three strings."""
    return [f"{x:.2f}" for x in harness.loadavg()]


def _sampling(sampler):
    """One sample with ``sampler`` per call, each with the next sample index."""
    index = [0]  # the sampler's own sample counter

    def one():
        sampler.sample(index[0])
        index[0] += 1
    return one


def _packing_and_modes(comm, args):
    """(packing, H, K, the args.modes lowest modes of K, their seconds)."""
    from granmpi.io import read_packing
    from granmpi.modes import lowest_modes
    from granmpi.operators import assemble_hessian

    p = read_packing(comm, args.packing)
    H, K = assemble_hessian(p), assemble_hessian(p, stressed=True)
    t = time.perf_counter()
    modes = lowest_modes(comm, K, args.modes, positions=p.positions, box=p.box)
    return p, H, K, modes, time.perf_counter() - t


def sample_cost(args):
    import numpy as np
    from mpi4py import MPI

    from granmpi.operators import damping_operator, destroying
    from granmpi.reduced import ReducedSampler
    from granmpi.sampling import ExactSampler

    comm = MPI.COMM_WORLD
    if args.smoke:
        args.modes, args.rounds, args.relax = 8, 1, 1.0
    load_before = _load()
    p, H, K, modes, t_modes = _packing_and_modes(comm, args)
    with destroying(H, K), damping_operator("normal", H, p) as d_h, \
            damping_operator("normal", K, p) as d_k:
        plain = ExactSampler(p, H, d_h, 1e-4, 1)
        t = time.perf_counter()
        reduced = {key: ReducedSampler(p, K, d_k, modes.eigenvalues, modes.vectors, 1e-4, 1,
                                       eta_n=0.158, need_u=need_u, relax_time=relax)
                   for key, need_u, relax in (("stressed_v", False, 0.0),
                                              ("stressed_uv", True, 0.0),
                                              ("stressed_relaxed", True, args.relax))}
        t_setup = (time.perf_counter() - t) / len(reduced)
        samplers = dict(unstressed=plain, **reduced)

        # interleaved: each round samples with each, in turn
        times = harness.interleaved({name: _sampling(s) for name, s in samplers.items()},
                                    args.rounds, comm=comm)
        for s in samplers.values():
            s.destroy()
    record = dict(kind="sample", revision=harness.revision(), n=p.n, ranks=comm.Get_size(),
                  modes=args.modes, modes_method=modes.method, modes_seconds=t_modes,
                  reduced_setup_seconds=t_setup, rounds=args.rounds,
                  seconds={k: float(np.median(v)) for k, v in times.items()},
                  load_before=load_before, load_after=_load())
    record["ratio_v"] = record["seconds"]["stressed_v"] / record["seconds"]["unstressed"]
    record["ratio_uv"] = record["seconds"]["stressed_uv"] / record["seconds"]["unstressed"]
    record["relax_time"] = args.relax
    record["ratio_relaxed"] = (record["seconds"]["stressed_relaxed"]
                               / record["seconds"]["unstressed"])
    if comm.Get_rank() == 0:
        print(json.dumps(record, indent=1))
        harness.append_record(args.out, record)


def stokes_cost(args):
    import numpy as np
    from mpi4py import MPI

    from granmpi.operators import damping_operator, destroying
    from granmpi.sampling import ExactSampler

    comm = MPI.COMM_WORLD
    if args.smoke:
        args.modes, args.rounds = 4, 1
    load_before = _load()
    p, H, K, modes, t_modes = _packing_and_modes(comm, args)
    with destroying(H, K), damping_operator("stokes", H, p) as d_h, \
            damping_operator("stokes", K, p) as d_k:
        samplers = dict(
            unstressed=ExactSampler(p, H, d_h, 1e-4, 1),
            stressed_lanczos=ExactSampler(p, K, d_k, 1e-4, 1),
            stressed_series=ExactSampler(p, K, d_k, 1e-4, 1,
                                         modes=(modes.eigenvalues, modes.vectors)))

        times = harness.interleaved({name: _sampling(s) for name, s in samplers.items()},
                                    args.rounds, comm=comm)
        # the two routes to K^(-1/2) give the same u (same random numbers)
        a, b = samplers["stressed_lanczos"].u, samplers["stressed_series"].u
        ua, ub = a.getArray(readonly=True), b.getArray(readonly=True)
        num = comm.allreduce(float(((ua - ub) ** 2).sum()))
        den = comm.allreduce(float((ua ** 2).sum()))
        diff = (num / den) ** 0.5
        its = {k: float(np.mean(s.iterations)) for k, s in samplers.items() if s.iterations}
        for s in samplers.values():
            s.destroy()
    record = dict(kind="stokes", revision=harness.revision(), n=p.n, ranks=comm.Get_size(),
                  modes=args.modes, modes_method=modes.method, modes_seconds=t_modes,
                  kappa_n=float(modes.eigenvalues[-1]), rounds=args.rounds,
                  seconds={k: float(np.median(v)) for k, v in times.items()},
                  iterations=its, u_relative_difference=diff,
                  load_before=load_before, load_after=_load())
    record["speedup"] = (record["seconds"]["stressed_lanczos"]
                         / record["seconds"]["stressed_series"])
    if comm.Get_rank() == 0:
        print(json.dumps(record, indent=1))
        harness.append_record(args.out, record)


def _timed(cmd):
    print("[bench]", " ".join(cmd), flush=True)
    proc = harness.run(cmd)
    if proc["rc"] != 0:
        print(proc["stderr"][-3000:], file=sys.stderr)
        raise SystemExit(f"failed: {' '.join(cmd)}")
    return proc["wall"]


def path_cost(args):
    if args.smoke:
        args.ranks, args.nev, args.samples = 1, 4, 2
    work = tempfile.mkdtemp(prefix="granmpi-bench-stressed-")
    granmpi = harness.mpirun(args.ranks) + [sys.executable, "-m", "granmpi"]
    load_before = _load()
    out = {}
    for hessian in ("unstressed", "stressed"):
        copy = os.path.join(work, f"{hessian}.h5")
        shutil.copyfile(args.packing, copy)
        modes = _timed(granmpi + ["modes", copy, "--nev", str(args.nev), "--store-vectors",
                                  "--force",
                                  "--hessian-model", hessian])
        sample = _timed(granmpi + ["sample", copy, "--model", "normal", "--samples",
                                   str(args.samples), "--hessian-model", hessian]
                        + (["--reduced-tol", str(args.reduced_tol), "--reduced-relax",
                            str(args.reduced_relax), "--reduced-gap", str(args.reduced_gap)]
                           if hessian == "stressed" else []))
        import h5py

        with h5py.File(copy, "r") as f:
            a = f["results/normal/exact"].attrs
            extra = {k: (a[k].item() if hasattr(a[k], "item") else a[k])
                     for k in ("reduced_n", "reduced_error_estimate") if k in a}
        out[hessian] = dict(modes=modes, sample=sample, total=modes + sample, **extra)
    shutil.rmtree(work, ignore_errors=True)
    record = dict(kind="path", revision=harness.revision(), packing=os.path.basename(args.packing),
                  ranks=args.ranks, nev=args.nev, samples=args.samples,
                  reduced_tol=args.reduced_tol, reduced_relax=args.reduced_relax,
                  reduced_gap=args.reduced_gap, seconds=out,
                  ratio=out["stressed"]["total"] / out["unstressed"]["total"],
                  load_before=load_before, load_after=_load())
    print(json.dumps(record, indent=1))
    harness.append_record(args.out, record)


def main():
    ap = harness.parser(__doc__.splitlines()[0], smoke=False)
    sub = ap.add_subparsers(dest="what", required=True)
    a = harness.add_common(sub.add_parser("sample"), out="", rounds=5)
    a.add_argument("packing")
    a.add_argument("--modes", type=int, default=128)
    a.add_argument("--relax", type=float, default=30.0, help="the relaxed sampler's time")
    c = harness.add_common(sub.add_parser("stokes"), out="", rounds=3)
    c.add_argument("packing")
    c.add_argument("--modes", type=int, default=30)
    b = harness.add_common(sub.add_parser("path"), out="")
    b.add_argument("packing")
    b.add_argument("--ranks", type=int, default=2)
    b.add_argument("--nev", type=int, default=50)
    b.add_argument("--samples", type=int, default=100)
    b.add_argument("--reduced-tol", type=float, default=0.01)
    b.add_argument("--reduced-relax", type=float, default=30.0)
    b.add_argument("--reduced-gap", type=float, default=0.0)
    args = ap.parse_args()
    dict(sample=sample_cost, stokes=stokes_cost, path=path_cost)[args.what](args)


if __name__ == "__main__":
    main()

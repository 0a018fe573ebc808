#!/usr/bin/env python3
"""Speed against error: DPD-VV at seven time steps against the exact sampler (normal model).

For packings of N = 2000 and 16000 (``--sizes``) in the normal damping model
at the paper's parameters (eta_n = 0.158, B = 1e-4, m = k = 1), this finds,
for DPD-VV at dt in {0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.4} and for the
exact sampler, the wall time needed to bring the relative statistical error
of K_l of the ten lowest modes and of S_v at the lowest q shell to 5 %, and
the systematic error against the exact values. It writes a markdown table
(``--out``) and a figure (``--figure``: error against wall time, one curve
per method, and the speed-up against N).

DPD-VV cannot be run to 5 % at the paper's dt (some 10^7 steps at N = 2000,
10^8 at N = 16000), so the script measures what can be measured and
extrapolates the rest with exact formulas; the results file says which is
which:

- measured, side by side and interleaved in one MPI job per N (``measure``):
  the wall time of one bare DPD-VV step, of one step with the observables at
  md's default cadences (K_l, energies and contact check every 10 steps, S_v
  and Psi every 500; whole 500-step cycles), of one exact sample with and
  without the observables, and the set-up costs (Hessian, SLEPc lambda_max
  for the stability limit, sampler with GAMG, expected S_v of the lowest
  shell). Which dt granmpi refuses (InputError above the stability limit) is
  tried there too;
- exact: the steps a DPD-VV run needs. Equilibration is five of the slowest
  relaxation times of the ten modes (md's default). For production, v_l is a
  stationary Gaussian, so Var(K_l) = 2 K_l^2 and the relative error of the
  mean after n samples is sqrt(4 tau_l / n), tau_l the integrated
  autocorrelation time of v_l^2 in samples. It follows from the DPD-VV map of
  the mode (:func:`granmpi.theory.dpdvv_step_matrices`): Cov(v_{n+k}, v_n) =
  (M^k S)_vv = sum_i a_i mu_i^k for k >= 1 (mu_i the eigenvalues of M), so
  tau = 1/2 + sum_{i,j} a_i a_j r_ij / (1 - r_ij) / S_vv^2 with r_ij = (mu_i
  mu_j)^s for a sample every s steps. In continuous time it is exactly
  m / (2 gamma_l) (the squared correlation function of a damped oscillator
  integrates to that), whatever lambda_l: 5 % needs 800 relaxation times
  m / gamma_l of the slowest of the ten modes, the same 800 as the exact
  sampler's 2 / 0.05^2 independent samples;
- S_v at the lowest shell: its per-sample variance is measured from the exact
  samples; its integrated autocorrelation time (a sum over all modes) is
  measured by blocking in a DPD-VV run at N = 2000 (S_v of that shell only,
  every 5 steps, 30000 time units) and scaled to larger N by lambda_1(2000) /
  lambda_1(N), the ratio of the slowest modes' times;
- systematic error of DPD-VV: K_l(dt) / K_l(0) - 1 from
  :func:`granmpi.theory.dpdvv_kinetic_energy` (a closed form, checked against
  it, is used for speed); for S_v, (1 / N n_q) sum_a w_a^T (2 / m) [K_dt(H) -
  K_0(H)] w_a over the plane waves w_a of the shell, by Lanczos quadrature
  (the function is smooth on the spectrum; the same quadrature of K_0 is
  checked against the CG expected value); for the exact sampler, the change
  of the same samples between the CG tolerance 1e-10 and 1e-13 (or 1e-12
  where GAMG-CG cannot reach 1e-13).

Checks that are run, at N = 2000 (``--md-check-max``): ``granmpi md`` at the
largest stable dt with the default cadences and exactly the production length
predicted for 5 % (its error bars, blocking tau and wall time against the
prediction); the S_v run above at dt = 0.2 (also a second dt for the tau of
K_l); in both, the DPD-VV kinetic energy per particle against the exact
sampler's, where the bias (1 to 2 %, from the same formula over the whole
spectrum by stochastic Lanczos quadrature) is resolvable. At every N,
``granmpi sample`` (800 samples up to N = 2000, 200 above: ``--exact-samples``)
against the expected values. Packings and modes are kept in ``--work`` and
reused (a packing with 10 stored eigenvectors is not remade).

Run from the repository root (on 2 cores: about 13 minutes, plus 6 for the
N = 16000 packing and its modes when they are not in the work directory;
under 2 GB)::

    export OMP_NUM_THREADS=1
    .venv/bin/python benchmarks/bench_speed_error.py --work speed-error \
        --sizes 2000 16000 --ranks 2
    # the table and figure again from the saved JSON, without running anything:
    .venv/bin/python benchmarks/bench_speed_error.py report speed-error/speed-error.json

``measure`` (run by the above under ``mpirun``) can be used alone:
``mpirun -n 2 .venv/bin/python benchmarks/bench_speed_error.py measure P.h5 --json out.json``;
The theory, the analysis of the record and the report are in
``speed_error_analysis.py``. ``measure --smoke`` times one round of a few
steps and samples, with short quadratures (seconds on a packing of a few
hundred particles with 10 stored modes).
"""

import argparse
import datetime
import json
import math
import os
import platform
import shlex
import subprocess
import sys
import time

import numpy as np

import harness  # benchmarks/ is the script's folder
from speed_error_analysis import (B, DTS, ETA, LANCZOS_STEPS, PAPER_DT, PSI_EVERY, SAMPLE_EVERY,
                                  SLQ_STEPS, SLQ_VECTORS, SV_EVERY, analyse_size, kinetic_bias,
                                  report, shown)

ROOT = harness.ROOT

CHECK_TOLS = (1e-13, 1e-12, 1e-11)  # tight CG tolerances for the systematic-error check


def loadavg():
    """The load averages as this benchmark's records hold them: one string."""
    return " ".join(f"{x:.2f}" for x in harness.loadavg())


# ------------------------------------------------------------------ measure (under mpirun)

def lanczos(comm, H, start, n, steps):
    """Gauss quadrature nodes and weights of x^T f(H) x, x = ``start`` (mean-free, local rows)."""
    from scipy.linalg import eigh_tridiagonal

    from granmpi.sampling import mean_free

    q, w = H.createVecs()
    prev = q.duplicate()
    x = start.copy()
    nrm2 = comm.allreduce(float(x @ x))
    q.setArray(x / math.sqrt(nrm2))
    alpha, beta = [], []
    b = 0.0
    for j in range(steps):
        H.mult(q, w)
        if j:
            w.axpy(-b, prev)
        a = w.dot(q)
        w.axpy(-a, q)
        arr = w.getArray()
        mean_free(comm, arr, n)   # keep the translations out (rounding)
        alpha.append(a)
        b = w.norm()
        if b <= 1e-13 * abs(a) or j == steps - 1:
            break
        beta.append(b)
        prev.setArray(q.getArray(readonly=True))
        q.setArray(w.getArray(readonly=True) / b)
    for v in (q, w, prev):
        v.destroy()
    theta, vecs = eigh_tridiagonal(np.array(alpha), np.array(beta[:len(alpha) - 1]))
    return theta, nrm2 * vecs[0] ** 2


def measure(args):
    from mpi4py import MPI

    from granmpi.dynamics import Integrator, largest_eigenvalue, limit_from_spectrum
    from granmpi.errors import ConvergenceError, InputError
    from granmpi.exact import expected_sv
    from granmpi.io import read_mode_vectors, read_packing
    from granmpi.observables import Observers
    from granmpi.operators import assemble_hessian, damping_operator
    from granmpi.sampling import ExactSampler, mean_free

    comm = MPI.COMM_WORLD
    lanczos_steps, slq_vectors, slq_steps, equilibration = (
        (20, 2, 20, 20) if args.smoke else (LANCZOS_STEPS, SLQ_VECTORS, SLQ_STEPS, 2000))
    rank = comm.Get_rank()
    out = dict(packing=shown(os.path.abspath(args.packing)), n_ranks=comm.Get_size(),
               load_before=loadavg(), rounds=args.rounds)

    def say(*a):
        if rank == 0:
            print("[measure]", *a, flush=True)

    t = time.perf_counter()
    p = read_packing(comm, args.packing)
    lo, n_own = p.offset, len(p.positions)
    lam, vectors = read_mode_vectors(comm, args.packing, lo, lo + n_own)
    out["read_seconds"] = time.perf_counter() - t
    n, m, k = p.n, p.attrs["mass"], p.attrs["spring_constant"]
    c = ETA / k
    out.update(n=int(n), box=[float(x) for x in p.box], eigenvalues=[float(x) for x in lam],
               n_contacts=int(p.n_contacts))
    setup = {}
    t = time.perf_counter()
    H = assemble_hessian(p)
    damping = damping_operator("normal", H, p, eta_n=ETA)
    comm.Barrier()
    setup["hessian"] = time.perf_counter() - t
    t = time.perf_counter()
    lam_max = max(largest_eigenvalue(H, "granmpi_stability_hessian_"), 0.0)
    limit = limit_from_spectrum(m, lam_max, damping.scale, damping.hessian_factor)
    comm.Barrier()
    setup["stability_limit"] = time.perf_counter() - t
    out.update(lam_max=lam_max, stability_limit=limit)
    say(f"N = {n}: lambda_max {lam_max:.6g}, DPD-VV limit {limit:.6g}")

    # which dt does granmpi refuse?
    refused = {}
    for dt in DTS:
        try:
            Integrator(H, damping, m, dt, B, 0, lo, n_own, limit=limit).destroy()
        except InputError as exc:
            refused[str(dt)] = str(exc)
    out["refused"] = refused
    try:   # what granmpi says just above the limit
        Integrator(H, damping, m, 1.02 * limit, B, 0, lo, n_own, limit=limit).destroy()
        out["refused_example"] = "accepted"
    except InputError as exc:
        out["refused_example"] = str(exc)

    every_md = (SAMPLE_EVERY, SV_EVERY, PSI_EVERY)
    t = time.perf_counter()
    integ = Integrator(H, damping, m, PAPER_DT, B, 1, lo, n_own, limit=limit)
    obs_md = Observers(comm, p, vectors, ("modes", "energy", "sv", "psi"), 2 * math.pi, 10, 64,
                       every_md)
    comm.Barrier()
    setup["md_integrator_observers"] = time.perf_counter() - t
    t = time.perf_counter()
    sampler = ExactSampler(p, H, damping, B, 2, 1e-10)
    obs_ex = Observers(comm, p, vectors, ("modes", "energy", "sv", "psi"), 2 * math.pi, 10, 64,
                       (1, 1, 1))
    comm.Barrier()
    setup["sampler_observers"] = time.perf_counter() - t
    waves = obs_md.waves
    out.update(n_wave_vectors=int(len(waves.n)), sv_q1=float(waves.q[0]),
               sv_n1=int(waves.counts[0]))

    # equilibrate a little so that the observed states are typical (cost is state-independent)
    integ.run(equilibration)
    tick = [0]
    index = [0]

    def bare():
        for _ in range(args.cycle):
            integ.step()

    def observed():
        for _ in range(args.cycle):
            integ.step()
            tick[0] += 1
            obs_md.sample(integ.u, integ.v, tick[0])

    first = harness.timed(lambda: (sampler.sample(0), obs_ex.sample(sampler.u, sampler.v, 1)),
                          comm=comm)
    index[0] = 1
    per_round = int(min(20, max(2, math.ceil(args.exact_seconds / max(first, 1e-3)))))
    per_round = comm.bcast(per_round, root=0)

    def exact():
        for _ in range(per_round):
            sampler.sample(index[0])
            index[0] += 1
            obs_ex.sample(sampler.u, sampler.v, index[0])

    def exact_bare():
        for _ in range(per_round):
            sampler.sample(index[0])
            index[0] += 1

    ops = dict(step_bare=bare, step_observed=observed, exact_sample_observed=exact,
               exact_sample_bare=exact_bare)
    count = dict(step_bare=args.cycle, step_observed=args.cycle,
                 exact_sample_observed=per_round, exact_sample_bare=per_round)

    def progress(r, times):
        say(f"round {r + 1}/{args.rounds}: " + ", ".join(
            f"{k_} {v[-1] / count[k_] * 1e3:.3f} ms" for k_, v in times.items()))

    times = harness.interleaved(ops, args.rounds, comm=comm, progress=progress)
    times = {k_: [x / count[k_] for x in v] for k_, v in times.items()}
    out["unit_seconds"] = {k_: float(np.median(v)) for k_, v in times.items()}
    out["unit_seconds_all"] = times
    out["exact_first_sample_seconds"] = first
    out["cg_iterations_mean"] = float(np.mean(sampler.iterations))
    out["setup_seconds"] = setup

    # expected S_v of the lowest shell (what the exact sampler's systematic check needs)
    t = time.perf_counter()
    sv_exp = expected_sv(p, H, damping, B, waves, [0], 1e-10)[0]
    comm.Barrier()
    out["expected_sv_lowest_seconds"] = time.perf_counter() - t
    out["sv_expected_lowest"] = float(sv_exp)

    # CG tolerance: the same samples with a tight tolerance
    one = Observers(comm, p, vectors, ("modes", "sv"), 2 * math.pi, 1, 1, (1, 1, 1))
    for tol in CHECK_TOLS:   # GAMG-CG may stop as 'indefinite' at the tightest ones
        tight = ExactSampler(p, H, damping, B, 2, tol)
        diff_k, diff_sv = [], []
        try:
            for i in range(args.cg_check):
                vals = []
                for s in (sampler, tight):
                    s.sample(i)
                    vals.append((one.modes.sample(s.v.getArray(readonly=True)),
                                 one.sv.sample(s.v.getArray(readonly=True))[0]))
                diff_k.append(float(np.max(np.abs(vals[0][0] / vals[1][0] - 1))))
                diff_sv.append(float(abs(vals[0][1] / vals[1][1] - 1)))
        except ConvergenceError as exc:
            say(f"CG check at rtol {tol:g} failed ({exc}); trying a looser one")
            continue
        finally:
            tight.destroy()
        out["cg_tolerance_check"] = dict(samples=args.cg_check, tight_rtol=tol,
                                         max_rel_diff_K=max(diff_k),
                                         max_rel_diff_sv=max(diff_sv))
        break
    one.destroy()

    # S_v of DPD-VV at each dt, lowest shell: Lanczos quadrature of K_dt - K_0
    t = time.perf_counter()
    nodes = []
    for nv in waves.n[waves.group == 0]:
        arg = 2.0 * np.pi * (p.positions / np.asarray(p.box)) @ nv.astype(np.float64)
        for part in (np.cos(arg), np.sin(arg)):
            for a in range(3):
                w = np.zeros((n_own, 3))
                w[:, a] = part
                w = w.ravel()
                mean_free(comm, w, n)
                nodes.append(lanczos(comm, H, w, n, lanczos_steps))
    scale = 2.0 / (m * n * waves.counts[0])
    sv0_lanczos = scale * sum(float(wt @ (B / (2 * c * th))) for th, wt in nodes)
    bias = {}
    for dt in DTS:
        if str(dt) in refused:
            continue
        bias[str(dt)] = scale * sum(float(wt @ kinetic_bias(th, c, m, dt)) for th, wt in nodes)
    out["sv_lanczos"] = dict(steps=lanczos_steps, sv0=sv0_lanczos,
                             sv0_vs_cg=sv0_lanczos / sv_exp - 1,
                             bias={k_: v / sv_exp for k_, v in bias.items()},
                             seconds=time.perf_counter() - t)

    # kinetic energy per particle: stochastic Lanczos quadrature of tr (K_dt - K_0) / tr K_0
    rng = np.random.default_rng(12345)
    ratios = {str(dt): [] for dt in DTS if str(dt) not in refused}
    for _ in range(slq_vectors):
        z = rng.choice([-1.0, 1.0], size=3 * n)[3 * lo:3 * (lo + n_own)].copy()
        mean_free(comm, z, n)
        th, wt = lanczos(comm, H, z, n, slq_steps)
        k0 = float(wt @ (B / (2 * c * th)))
        for dt in ratios:
            ratios[dt].append(float(wt @ kinetic_bias(th, c, m, float(dt))) / k0)
    out["ke_slq"] = {dt: dict(mean=float(np.mean(v)), err=float(np.std(v, ddof=1)
                                                                 / math.sqrt(len(v))))
                     for dt, v in ratios.items()}
    out["load_after"] = loadavg()
    for obj in (obs_md, obs_ex, sampler, integ, damping, H):
        obj.destroy()
    if rank == 0:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
        print(f"[measure] wrote {args.json}", flush=True)


# ------------------------------------------------------------------ orchestration

def granmpi_exe():
    exe = os.path.join(ROOT, ".venv", "bin", "granmpi")
    return exe if os.path.exists(exe) else "granmpi"


class Runner:
    def __init__(self, work, ranks, log):
        self.work, self.ranks, self.log = work, ranks, log
        self.commands = []

    def mpirun(self, args, what):
        cmd = ["mpirun", "-n", str(self.ranks), "--oversubscribe"] + list(args)
        text = " ".join(shlex.quote(a) for a in cmd)
        before = loadavg()
        print(f"$ {text}", flush=True)
        t = time.perf_counter()
        env = dict(os.environ, OMP_NUM_THREADS="1")
        with open(self.log, "a") as log:
            log.write(f"\n$ {text}\n")
            log.flush()
            proc = subprocess.run(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        wall = time.perf_counter() - t
        self.commands.append(dict(what=what, command=shown(text, self.work), wall=wall,
                                  load=f"{before} / {loadavg()}", status=proc.returncode))
        if proc.returncode:
            raise RuntimeError(f"{what} failed (status {proc.returncode}); see {self.log}")
        return wall


def has_vectors(path, nev):
    import h5py

    if not os.path.exists(path):
        return False
    try:
        with h5py.File(path, "r") as f:
            return "modes/eigenvectors" in f and len(f["modes/eigenvalues"]) >= nev
    except OSError:
        return False


def provenance(path):
    """How the packing and its modes were made (the commands stored in the file)."""
    import h5py

    with h5py.File(path, "r") as f:
        return dict(pack=str(f.attrs.get("command", "")), pack_ranks=int(f.attrs.get("n_ranks", 0)),
                    created=str(f.attrs.get("created", "")),
                    pack_seconds=float(f["packing"].attrs.get("minimization_seconds", math.nan)),
                    modes=str(f["modes"].attrs.get("command", "")),
                    modes_seconds=float(json.loads(f["modes"].attrs["settings"]).get(
                        "seconds", math.nan)) if "settings" in f["modes"].attrs else math.nan)


def read_results(path, group):
    import h5py

    with h5py.File(path, "r") as f:
        g = f[group]
        data = {k: g[k][()] for k in g if not hasattr(g[k], "items")}
        attrs = {k: g.attrs[k] for k in g.attrs}
    clean = lambda x: x.tolist() if hasattr(x, "tolist") else x  # noqa: E731
    return {"data": {k: clean(v) for k, v in data.items()},
            "attrs": {k: clean(v) for k, v in attrs.items()}}


def copy_packing(src, dst):
    """A copy of the packing with its modes and without results (runs write /results)."""
    import h5py

    tmp = dst + ".tmp"
    with h5py.File(src, "r") as f, h5py.File(tmp, "w") as g:
        for key, value in f.attrs.items():
            g.attrs[key] = value
        for key in f:
            if key != "results":
                f.copy(key, g)
    os.replace(tmp, dst)


def run_all(args):
    os.makedirs(args.work, exist_ok=True)
    log = os.path.join(args.work, "speed-error.log")
    runner = Runner(args.work, args.ranks, log)
    gr, py = granmpi_exe(), harness.python()
    script = os.path.abspath(__file__)
    started = time.perf_counter()
    record = dict(date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                  host=platform.node(), nproc=os.cpu_count(), ranks=args.ranks,
                  load_start=loadavg(), sizes={}, argv=" ".join(
                      shlex.quote(shown(a, args.work)) for a in [
                          sys.executable if sys.executable.startswith(ROOT + os.sep) else "python",
                          script] + sys.argv[1:]),
                  commit=harness.revision(), dirty=harness.dirty())
    if args.exact_samples is None:
        samples = {N: 800 if N <= 2000 else 200 for N in args.sizes}
    elif min(args.exact_samples) < 64:
        raise SystemExit("--exact-samples: at least 64 (the blocking error bars need them)")
    elif len(args.exact_samples) == 1:
        samples = {N: args.exact_samples[0] for N in args.sizes}
    elif len(args.exact_samples) == len(args.sizes):
        samples = dict(zip(args.sizes, args.exact_samples))
    else:
        raise SystemExit("--exact-samples: one value, or one per size")
    for N in args.sizes:
        entry = record["sizes"][str(N)] = {}
        path = os.path.join(args.work, f"p{N}.h5")
        if not has_vectors(path, 10):
            if not os.path.exists(path):
                entry["pack_seconds"] = runner.mpirun(
                    [gr, "pack", "-n", str(N), "--seed", str(args.seed), "-o", path],
                    f"packing N = {N}")
            entry["modes_seconds"] = runner.mpirun(
                [gr, "modes", path, "--nev", "10", "--store-vectors", "--force"], f"modes N = {N}")
        entry["provenance"] = provenance(path)
        mjson = os.path.join(args.work, f"measure-{N}.json")
        runner.mpirun([py, script, "measure", path, "--json", mjson, "--rounds", str(args.rounds)],
                      f"unit costs N = {N}")
        with open(mjson) as f:
            entry["measure"] = json.load(f)
        # the exact sampler, end to end (lowest shell exact: its expected value only)
        ex = os.path.join(args.work, f"exact-{N}.h5")
        copy_packing(path, ex)
        runner.mpirun([gr, "sample", ex, "--model", "normal", "--samples", str(samples[N]),
                       "--sv-shells", "1", "--expected-sv", "shells", "--seed", "1",
                       "--force"],
                      f"exact sampler N = {N}")
        entry["exact"] = read_results(ex, "results/normal/exact")
    # DPD-VV runs: the tau of S_v (every size up to --sv-check-max), end to end (small sizes)
    for N in args.sizes:
        entry = record["sizes"][str(N)]
        path = os.path.join(args.work, f"p{N}.h5")
        meas = entry["measure"]
        stable = [dt for dt in DTS if str(dt) not in meas["refused"]]
        if N <= args.sv_check_max:
            # (b) S_v of the lowest shell only, every 5 steps; dt = 0.2 where the end-to-end
            # run (at the largest stable dt) is made too, so two dt are checked; else the largest
            dt_b = 0.2 if (0.2 in stable and N <= args.md_check_max) else stable[-1]
            q1 = meas["sv_q1"] * (1 + 1e-6)
            mdb = os.path.join(args.work, f"md-sv-{N}.h5")
            copy_packing(path, mdb)
            steps_b = int(round(args.sv_check_time / dt_b / 1000)) * 1000
            runner.mpirun([gr, "md", mdb, "--model", "normal", "--dt", str(dt_b), "--steps",
                           str(steps_b), "--observe", "modes,energy,sv", "--sv-every", "5",
                           "--sv-shells", "1", "--q-max", repr(q1), "--seed", "3", "--force"],
                          f"DPD-VV, tau of S_v(q_1), N = {N}, dt = {dt_b}")
            entry["md_sv"] = read_results(mdb, "results/normal/md")
            entry["md_sv_dt"] = dt_b
        if N <= args.md_check_max:
            # (a) end to end at the largest stable dt, default cadences, predicted length
            dt_a = stable[-1]
            plan = analyse_size(record, N)
            steps_a = args.full_steps or plan["dpdvv"][str(dt_a)]["production_steps"]
            mda = os.path.join(args.work, f"md-{N}.h5")
            copy_packing(path, mda)
            runner.mpirun([gr, "md", mda, "--model", "normal", "--dt", str(dt_a), "--steps",
                           str(steps_a), "--seed", "4", "--force"],
                          f"DPD-VV end to end, N = {N}, dt = {dt_a}")
            entry["md_full"] = read_results(mda, "results/normal/md")
            entry["md_full_dt"] = dt_a
    record["commands"] = runner.commands
    record["total_seconds"] = time.perf_counter() - started
    record["load_end"] = loadavg()
    with open(args.json_out, "w") as f:
        json.dump(record, f, indent=1, default=float)
    print(f"wrote {args.json_out}")
    report(record, args.out, args.figure)


# ------------------------------------------------------------------ command line

def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "measure":
        p = argparse.ArgumentParser(prog="bench_speed_error.py measure")
        p.add_argument("packing")
        p.add_argument("--json", required=True)
        p.add_argument("--rounds", type=int, default=7)
        p.add_argument("--cycle", type=int, default=SV_EVERY,
                       help="steps per timing (a whole S_v/Psi cadence, default 500)")
        p.add_argument("--exact-seconds", type=float, default=1.0,
                       help="exact samples per timing: enough for about this long")
        p.add_argument("--cg-check", type=int, default=4,
                       help="samples compared between CG tolerances 1e-10 and 1e-13")
        harness.add_common(p)
        args = p.parse_args(argv[1:])
        if args.smoke:
            args.rounds, args.cycle, args.exact_seconds, args.cg_check = 1, 10, 0.0, 1
        sys.path.insert(0, ROOT)
        return measure(args)
    if argv and argv[0] == "report":
        p = argparse.ArgumentParser(prog="bench_speed_error.py report")
        p.add_argument("json")
        p.add_argument("--out", default=os.path.join(ROOT, "docs", "benchmarks", "speed-error.md"))
        p.add_argument("--figure", default=os.path.join(ROOT, "docs", "benchmarks",
                                                        "speed-error.png"))
        args = p.parse_args(argv[1:])
        with open(args.json) as f:
            return report(json.load(f), args.out, args.figure)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", default="speed-error", help="work directory (kept, reused)")
    p.add_argument("--sizes", type=int, nargs="+", default=[2000, 16000])
    p.add_argument("--ranks", type=int, default=2)
    p.add_argument("--seed", type=int, default=1, help="packing seed")
    p.add_argument("--rounds", type=int, default=7, help="interleaved timing rounds")
    p.add_argument("--exact-samples", type=int, nargs="+", default=None,
                   help="samples of the end-to-end granmpi sample run, one value for all N "
                   "or one per size (default 800 up to N = 2000 and 200 above: 800 at "
                   "N = 16000 would add 10 minutes)")
    p.add_argument("--md-check-max", type=int, default=2000,
                   help="run the granmpi md checks for sizes up to this")
    p.add_argument("--sv-check-max", type=int, default=2000,
                   help="measure the autocorrelation time of S_v(q_1) in an md run for sizes "
                   "up to this (larger ones scale the largest measurement)")
    p.add_argument("--sv-check-time", type=float, default=30000.0,
                   help="production time (units sqrt(m/k)) of the md runs measuring S_v's tau")
    p.add_argument("--full-steps", type=int, default=0,
                   help="production steps of the end-to-end md check (default 0: the "
                   "predicted length for 5 %%; smaller only to test the script)")
    p.add_argument("--out", default=os.path.join(ROOT, "docs", "benchmarks", "speed-error.md"))
    p.add_argument("--figure", default=os.path.join(ROOT, "docs", "benchmarks",
                                                    "speed-error.png"))
    p.add_argument("--json-out", default=None, help="all numbers (default WORK/speed-error.json)")
    args = p.parse_args(argv)
    args.work = os.path.abspath(args.work)
    args.json_out = args.json_out or os.path.join(args.work, "speed-error.json")
    return run_all(args)


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""Cost of one DPD-VV step: against one product with H, and against serial scipy.

Three subcommands (from the repository root; full commands for the recorded
results in ``docs/benchmarks/md.md``)::

    # N = 512000 stand-in: the 64000 packing tiled 2 x 2 x 2 (once; 15 s)
    .venv/bin/python benchmarks/bench_md.py tile g_64000_1.h5 \\
        -o tiled_512000.npy        # prints the granmpi pack command to run

    # measurements: one JSON line per invocation, appended to --json
    mpirun -n 1 .venv/bin/python benchmarks/bench_md.py run P.h5 --json md.jsonl
    mpirun -n 2 --oversubscribe .venv/bin/python benchmarks/bench_md.py run P.h5 --json md.jsonl

    # the results tables, from all the JSON lines
    .venv/bin/python benchmarks/bench_md.py report md.jsonl --head notes.md --out docs/benchmarks/md.md

``run`` reads the packing, assembles H (PETSc, as ``granmpi`` does), builds one
:class:`granmpi.dynamics.Integrator` per damping model ('stokes', 'normal';
the paper's eta = 0.158, B = 1e-4, dt = 0.005, mass 1) and times, side by
side in one process, in ``--reps`` interleaved rounds (the order of the
operations rotates every round), ``--batch`` or more calls per timing (enough
for 20 ms) between barriers, the largest time over the ranks; medians are
reported:

- ``hmult``: one bare ``H.mult``; ``hmultadd``: one bare ``H.multAdd(x, 0, y)``
  (the same product, faster with this PETSc);
- ``step_stokes``, ``step_normal``: one ``Integrator.step``;
- ``cmult``, ``cmultadd``, ``cstep_stokes``, ``cstep_normal``: the same with
  the matrix-free ``operators.contact_hessian`` (what ``granmpi md`` uses by
  default) in place of the assembled H;
- ``parts_stokes``, ``parts_normal``: the same step, the integrator's own
  methods called in the order of ``step()`` on a twin integrator, with a clock
  between them and timers around ``H.mult``, ``normal_forces`` and the mean
  (checked bitwise against ``Integrator.step``): where the time goes;
- ``noise``: ``noise.normal_forces`` for this rank's particles, and
  ``noise_before``, an older implementation loaded from ``--noise-before FILE``;
  ``words_philox``, ``words_pcg64dxsm``: the raw words it needs from numpy's
  Philox and, for comparison, from PCG64DXSM;
- the operations of a step alone, hot in cache, on Vecs of the same layout:
  ``axpby`` (a kick), ``maxpy`` (the previous kick), ``axpy``, ``waxpy``, ``draw_*`` (the integrator's whole random
  force draw) and its pieces ``mean`` (the integrator's mean removal) and
  ``write`` (amplitude times the numbers into the Vec);
- with ``--variants``: ``variant_<model>_<name>``, one step of prototype
  variants of the integrator (``prototype_integrators``: suggested changes to
  granmpi/dynamics.py, measured here, not adopted there);
- on one rank only (skip with ``--no-scipy``): ``scipy_step_stokes``,
  ``scipy_step_normal`` (the same DPD-VV step in serial numpy/scipy.sparse,
  class ScipyDPDVV below, with H as a scipy CSR matrix from
  ``H.getValuesCSR()`` and the same normal numbers) and ``scipy_matvec``.
  Before timing, 20 steps of both implementations from rest are compared.

On two ranks ``report`` compares with the serial scipy time of the one-rank
run of the same N nearest in time. Cost of one ``run``: 15 s at N = 64000,
about 2 minutes and 4 GB at N = 512000 on one rank (most of it assembling H
and the stability limit). The 1-minute load average before and after is
recorded: on a loaded machine the timings mean little.
"""

import argparse
import datetime
import importlib.util
import itertools
import json
import math
import os
import platform
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


from harness import shown  # noqa: E402 (benchmarks/ is the script's folder)


ETA, B, DT, MASS, SEED = 0.158, 1e-4, 0.005, 1.0, 2024
MODELS = ("stokes", "normal")
TARGET_SECONDS = 0.02  # each timed batch lasts at least this long


# ------------------------------------------------------------------- scipy

class ScipyDPDVV:
    """The DPD-VV step of the paper notes in serial numpy + scipy.sparse.

    Same operations as granmpi's Integrator ('stokes': one product H u per
    step, reused in step 5; 'normal': two products H (u + eta/k v)), the same
    normal numbers (``noise.normal_forces``); in the normal model the mean
    random force is removed with a plain numpy mean (granmpi's is an exact,
    rank-independent sum). In-place numpy operations, preallocated buffers.
    """

    def __init__(self, H, model, eta, mass, dt, B, seed, k=1.0):
        from granmpi.noise import normal_forces

        self._normal_forces = normal_forces
        self.H, self.model = H, model
        self.scale = eta if model == "stokes" else 0.0
        self.factor = eta / k if model == "normal" else 0.0
        self.h, self.dt, self.seed = dt / (2.0 * mass), dt, seed
        self.amplitude = math.sqrt(2.0 * B / dt)
        n3 = H.shape[0]
        self.gid = np.arange(n3 // 3)
        self.u, self.v = np.zeros(n3), np.zeros(n3)
        self.g, self.w, self.tmp = np.empty(n3), np.empty(n3), np.empty(n3)
        self.q = None
        self.step_count = 0
        self.fr = self._draw(0)
        self._forces(new_u=True)

    def _draw(self, j):
        z = self._normal_forces(self.seed, j, self.gid)
        if self.model == "normal":
            z -= z.mean(axis=0)
        z *= self.amplitude
        return z.ravel()

    def _forces(self, new_u):
        """g = H u + Gamma v."""
        if self.model == "normal":
            np.multiply(self.v, self.factor, out=self.w)
            self.w += self.u
            self.g = self.H @ self.w
            return
        if new_u:
            self.q = self.H @ self.u
        np.multiply(self.v, self.scale, out=self.g)
        self.g += self.q

    def _kick(self):  # v += h (F^R - g)
        np.subtract(self.fr, self.g, out=self.tmp)
        self.tmp *= self.h
        self.v += self.tmp

    def step(self):
        self._kick()                                # 1
        np.multiply(self.v, self.dt, out=self.tmp)  # 2
        self.u += self.tmp
        self.step_count += 1
        self.fr = self._draw(self.step_count)       # 3
        self._forces(new_u=True)
        self._kick()                                # 4
        self._forces(new_u=False)                   # 5


# ------------------------------------------------------------------- a step in parts

class _TimedMat:
    """A Mat stand-in that forwards everything and times ``mult``, ``multAdd`` (for the breakdown)."""

    def __init__(self, mat, clock):
        self._mat, self._clock, self.seconds = mat, clock, 0.0

    def mult(self, x, y):
        t = self._clock()
        self._mat.mult(x, y)
        self.seconds += self._clock() - t

    def multAdd(self, x, b, y):
        t = self._clock()
        self._mat.multAdd(x, b, y)
        self.seconds += self._clock() - t

    def __getattr__(self, name):
        return getattr(self._mat, name)


class _Timed:
    """A function wrapper that adds up the seconds spent in it."""

    def __init__(self, function, clock):
        self.function, self._clock, self.seconds = function, clock, 0.0

    def __call__(self, *args, **kwargs):
        t = self._clock()
        try:
            return self.function(*args, **kwargs)
        finally:
            self.seconds += self._clock() - t


def instrumented_step(integ, acc, timers):
    """Integrator.step, operation by operation, with a clock between them.

    Calls the integrator's own private methods in the order of ``step()``;
    ``timers`` are the _Timed/_TimedMat wrappers put into granmpi.dynamics
    (normal_forces, the mean) and into the integrator (H), so their time is
    known inside ``_draw`` and ``_forces``. ``check_instrumented`` makes sure
    the result is bitwise that of Integrator.step. ``acc`` collects seconds
    per part: kick (both axpby/axpy), axpy, noise, mean, write (the rest of
    the draw), hmult (all products with H, MatMultAdd), forces (the rest of
    _forces: the waxpy of the normal model).
    """
    clock = time.perf_counter
    for t in timers.values():
        t.seconds = 0.0
    t0 = clock()
    integ._kick()                               # 1
    t1 = clock()
    integ.u.axpy(integ.dt, integ.v)             # 2
    t2 = clock()
    integ.step_count += 1                       # 3
    integ._draw(integ.step_count)
    t3 = clock()
    integ._forces(new_u=True)
    t4 = clock()
    integ._kick()                               # 4
    t5 = clock()
    integ._forces(new_u=False)                  # 5
    t6 = clock()
    noise, mean, hmult = (timers[k].seconds if k in timers else 0.0
                          for k in ("noise", "mean", "hmult"))
    for name, value in (("kick", (t1 - t0) + (t5 - t4)), ("axpy", t2 - t1), ("noise", noise),
                        ("mean", mean), ("write", (t3 - t2) - noise - mean), ("hmult", hmult),
                        ("forces", (t4 - t3) + (t6 - t5) - hmult), ("total", t6 - t0)):
        acc.setdefault(name, []).append(value)


def install_timers(dynamics, integ):
    """Wrap dynamics.normal_forces, dynamics' mean function and integ.H with timers."""
    clock = time.perf_counter
    timers = {"noise": _Timed(dynamics.normal_forces, clock)}
    dynamics.normal_forces = timers["noise"]
    for name in ("row_means", "_mean_rows", "_exact_mean"):  # whichever the integrator uses
        if hasattr(dynamics, name):
            timers["mean"] = _Timed(getattr(dynamics, name), clock)
            setattr(dynamics, name, timers["mean"])
    timers["hmult"] = integ.H = _TimedMat(integ.H, clock)
    return timers


def remove_timers(dynamics, timers):
    dynamics.normal_forces = timers["noise"].function
    for name in ("row_means", "_mean_rows", "_exact_mean"):
        if "mean" in timers and hasattr(dynamics, name):
            setattr(dynamics, name, timers["mean"].function)


def check_instrumented(dynamics, make, n_steps=3):
    """Bitwise: instrumented_step == Integrator.step on two fresh integrators."""
    a, b = make(), make()
    try:
        timers = install_timers(dynamics, b)
        try:
            for _ in range(n_steps):
                a.step()
                instrumented_step(b, {}, timers)
        finally:
            remove_timers(dynamics, timers)
        same = all(np.array_equal(x.getArray(), y.getArray())
                   for x, y in ((a.u, b.u), (a.v, b.v), (a._d, b._d), (a._nfr, b._nfr)))
        return bool(a.comm.allreduce(int(same), op=__import__("mpi4py").MPI.MIN))
    finally:
        a.destroy()
        b.destroy()


# ------------------------------------------------------------------- prototypes

def prototype_integrators(dynamics, noise):
    """Variants of Integrator for ``run --variants`` (measured, not adopted).

    ``previous``: the integrator before the fused step (commit 8f2337c): +F^R
    in its Vec, g = H u + Gamma v with MatMult (plus a waxpy), kicks
    ``v += h (F^R - g)`` with maxpy; ``fused_pcg``: the current integrator with
    the noise's words from PCG64DXSM (seeded ad hoc: timing only, not a usable
    mapping).
    """

    def noise_pcg(seed, step, gid):
        g0, n = int(gid[0]), len(gid)
        bitgen = np.random.PCG64DXSM(seed + 7919 * step)
        w0 = 3 * g0 // 2
        bitgen.advance(w0)
        m = (3 * (g0 + n) + 1) // 2 - w0
        out = np.empty(2 * m)
        noise._box_muller(bitgen.random_raw(m), out)
        skip = 3 * g0 - 2 * w0
        return out[skip:skip + 3 * n].reshape(n, 3)

    class Previous(dynamics.Integrator):
        def _draw(self, step):
            z = noise.normal_forces(self.seed, step, self._gid)
            if self.remove_mean_force:
                z -= dynamics.row_means(self.comm, z, self.n_total)
            with self._nfr as out:  # +F^R here
                np.multiply(z.reshape(-1), self._amplitude, out=out)

        def _forces(self, new_u):  # _d holds g = H u + Gamma v
            d, u, v, g, w = self.damping, self.u, self.v, self._d, self._w
            if self._path == "fused":
                w.waxpy(d.hessian_factor, v, u)
                self.H.mult(w, g)
                if d.scale:
                    g.axpy(d.scale, v)
                return
            if not hasattr(self, "_hu"):
                self._hu = self.u.duplicate()
            if new_u:
                self.H.mult(u, self._hu)
            g.waxpy(d.scale, v, self._hu)

        def _kick(self):
            self.v.maxpy([self._h, -self._h], [self._nfr, self._d])

        def destroy(self):
            if hasattr(self, "_hu"):
                self._hu.destroy()
            super().destroy()

    class FusedPCG(dynamics.Integrator):
        def _draw(self, step):
            saved = dynamics.normal_forces
            dynamics.normal_forces = noise_pcg
            try:
                super()._draw(step)
            finally:
                dynamics.normal_forces = saved

    return {"previous": Previous, "fused_pcg": FusedPCG}


# ------------------------------------------------------------------- tile

def cmd_tile(args):
    import h5py

    with h5py.File(args.packing, "r") as f:
        x, box = f["packing/positions"][...], f["packing/box"][...]
    if not np.allclose(box, box[0]):
        raise SystemExit("tile: the box is not a cube")
    m = args.factor
    shifts = np.array(list(itertools.product(range(m), repeat=3)), dtype=float) * box
    tiled = np.concatenate([x + s for s in shifts])
    np.save(args.output, tiled)
    side = float(m * box[0])
    out_h5 = os.path.splitext(args.output)[0] + ".h5"
    print(f"wrote {args.output}: {len(tiled)} positions ({m}^3 copies of {len(x)}), "
          f"box {side!r}")
    print(f"next: .venv/bin/granmpi pack --from {args.output} --box {side!r} -o {out_h5}")


# ------------------------------------------------------------------- run

def _load_function(path, name):
    spec = importlib.util.spec_from_file_location("granmpi._noise_before", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # relative imports resolve inside granmpi
    return getattr(module, name)


def cmd_run(args):
    import petsc4py

    petsc4py.init(sys.argv[:1])
    from mpi4py import MPI
    from petsc4py import PETSc

    from granmpi import dynamics
    from granmpi.io import read_packing
    from granmpi.noise import normal_forces
    from granmpi.operators import assemble_hessian, contact_hessian, damping_operator

    comm = MPI.COMM_WORLD
    rank, size = comm.Get_rank(), comm.Get_size()
    load_before = os.getloadavg()
    say = (lambda *a: print("[bench_md]", *a, flush=True)) if rank == 0 else (lambda *a: None)

    t0 = time.perf_counter()
    packing = read_packing(comm, args.packing)
    H = assemble_hessian(packing)
    k = float(packing.attrs["spring_constant"])
    say(f"N = {packing.n} on {size} rank(s): read + assembled H in {time.perf_counter() - t0:.1f} s")
    lam = max(dynamics.largest_eigenvalue(H), 0.0)
    dampings, integs, limits = {}, {}, {}
    for model in MODELS:
        d = damping_operator(model, H, packing, eta_s=ETA, eta_n=ETA)
        limits[model] = dynamics.limit_from_spectrum(MASS, lam, d.scale, d.hessian_factor)
        dampings[model] = d
        integs[model] = dynamics.Integrator(H, d, MASS, DT, B, SEED, packing.offset,
                                            len(packing.positions), limit=limits[model])
    C = contact_hessian(packing)  # md's default: the matrix-free H
    cdampings = {m: damping_operator(m, C, packing, eta_s=ETA, eta_n=ETA) for m in MODELS}
    cintegs = {m: dynamics.Integrator(C, cdampings[m], MASS, DT, B, SEED, packing.offset,
                                      len(packing.positions), limit=limits[m]) for m in MODELS}
    say(f"lambda_max = {lam:.6g}; stability limits " +
        ", ".join(f"{m} {limits[m]:.4g}" for m in MODELS))
    gid = packing.gid
    n_total = packing.n

    # Vecs of the integrator's layout for the parts of a step
    x, y = H.createVecs()
    fr, g, q, v = (x.duplicate() for _ in range(4))
    z0 = normal_forces(7, 0, gid)
    for vec, s in ((x, 1), (fr, 2), (g, 3), (q, 4), (v, 5)):
        vec.setArray(normal_forces(7, s, gid).ravel())
    amplitude, h = math.sqrt(2.0 * B / DT), DT / (2.0 * MASS)
    step_index = itertools.count(1)

    mean_function = getattr(dynamics, "row_means", None) or getattr(dynamics, "_mean_rows")

    def write():  # what the integrator does with the numbers (at the time of writing)
        with fr as out:
            np.multiply(z0.reshape(-1), -amplitude, out=out)

    zero = x.duplicate()
    zero.set(0.0)
    ops = {
        "hmult": lambda: H.mult(x, y),
        "hmultadd": lambda: H.multAdd(x, zero, y),
        "step_stokes": integs["stokes"].step,
        "step_normal": integs["normal"].step,
        "cmult": lambda: C.mult(x, y),
        "cmultadd": lambda: C.multAdd(x, zero, y),
        "cstep_stokes": cintegs["stokes"].step,
        "cstep_normal": cintegs["normal"].step,
        "noise": lambda: normal_forces(SEED, next(step_index), gid),
        "maxpy": lambda: v.maxpy([h, -h], [fr, g]),
        "axpby": lambda: v.axpby(-h, 1.0 - h * ETA, g),
        "axpy": lambda: x.axpy(DT, v),
        "waxpy": lambda: g.waxpy(ETA, v, q),
        "draw_stokes": lambda: integs["stokes"]._draw(next(step_index)),
        "draw_normal": lambda: integs["normal"]._draw(next(step_index)),
        "mean": lambda: mean_function(comm, z0, n_total),
        "write": write,
    }
    # the raw 64-bit words the noise needs (1.5 per particle), from numpy's Philox (used)
    # and from PCG64DXSM (a faster generator, for comparison only)
    n_words = (3 * len(gid) + 1) // 2
    philox, dxsm = np.random.Philox(1), np.random.PCG64DXSM(1)
    ops["words_philox"] = lambda: philox.random_raw(n_words)
    ops["words_pcg64dxsm"] = lambda: dxsm.random_raw(n_words)
    if args.noise_before:
        before = _load_function(args.noise_before, "normal_forces")
        ops["noise_before"] = lambda: before(SEED, next(step_index), gid)
    # the steps operation by operation, on twins of the integrators
    parts = {m: {} for m in MODELS}
    twins, instrumented_ok, timers = {}, {}, {}
    for model in MODELS:
        def make(model=model):
            return dynamics.Integrator(H, dampings[model], MASS, DT, B, SEED, packing.offset,
                                       len(packing.positions), limit=limits[model])
        instrumented_ok[model] = check_instrumented(dynamics, make)
        if instrumented_ok[model]:
            twins[model] = make()
        else:
            say(f"{model}: the instrumented step no longer matches Integrator.step: "
                "no breakdown (update instrumented_step)")

    def parts_op(model):
        def op():
            t = timers[model] = install_timers(dynamics, twins[model])
            try:
                instrumented_step(twins[model], parts[model], t)
            finally:
                remove_timers(dynamics, t)
                twins[model].H = H
        return op

    for model in twins:
        ops["parts_" + model] = parts_op(model)

    variants, variant_diff = {}, {}
    if args.variants:
        from granmpi import noise as noise_module

        classes = prototype_integrators(dynamics, noise_module)
        for model in MODELS:
            ref = dynamics.Integrator(H, dampings[model], MASS, DT, B, SEED, packing.offset,
                                      len(packing.positions), limit=limits[model])
            for name, cls in classes.items():
                it = variants[f"{model}_{name}"] = cls(
                    H, dampings[model], MASS, DT, B, SEED, packing.offset,
                    len(packing.positions), limit=limits[model])
                ops[f"variant_{model}_{name}"] = it.step
            for _ in range(20):
                ref.step()
                for name in classes:
                    variants[f"{model}_{name}"].step()
            for name in ("previous",):
                d = comm.allreduce(float(np.abs(variants[f"{model}_{name}"].u.getArray()
                                                - ref.u.getArray()).max()), op=MPI.MAX)
                scale = comm.allreduce(float(np.abs(ref.u.getArray()).max()), op=MPI.MAX)
                variant_diff[f"{model}_{name}"] = d / scale
            ref.destroy()
        say("variants against Integrator after 20 steps (relative difference of u): " +
            ", ".join(f"{k} {v:.1e}" for k, v in variant_diff.items()))

    validation = {}
    scipy_ok = size == 1 and not args.no_scipy
    if scipy_ok:
        import scipy.sparse as sp

        t1 = time.perf_counter()
        indptr, cols, vals = H.getValuesCSR()
        Hs = sp.csr_matrix((vals, cols, indptr), shape=H.getSize())
        say(f"scipy CSR from H.getValuesCSR(): {Hs.nnz} nonzeros, {time.perf_counter() - t1:.1f} s")
        ref = {m: ScipyDPDVV(Hs, m, ETA, MASS, DT, B, SEED, k) for m in MODELS}
        def differs(integ, r):  # largest relative difference of u and v
            return max(np.abs(integ.u.getArray() - r.u).max() / np.abs(r.u).max(),
                       np.abs(integ.v.getArray() - r.v).max() / np.abs(r.v).max())

        for m in MODELS:  # 20 steps from rest: scipy, granmpi with each H
            for _ in range(20):
                ref[m].step()
                integs[m].step()
                cintegs[m].step()
            validation[m] = differs(integs[m], ref[m])
            validation["contacts_" + m] = differs(cintegs[m], ref[m])
            say(f"{m}: granmpi vs scipy after 20 steps, largest relative difference "
                f"{validation[m]:.2e} (assembled H), {validation['contacts_' + m]:.2e} (contact H)")
        xs = normal_forces(7, 1, gid).ravel()
        ops["scipy_step_stokes"] = ref["stokes"].step
        ops["scipy_step_normal"] = ref["normal"].step
        ops["scipy_matvec"] = lambda: Hs @ xs

    # batch sizes from one warm-up call each (the largest time over the ranks)
    names = list(ops)
    batch = {}
    for name in names:
        comm.Barrier()
        t = time.perf_counter()
        ops[name]()
        t = comm.allreduce(time.perf_counter() - t, op=MPI.MAX)
        batch[name] = int(min(1000, max(args.batch, math.ceil(TARGET_SECONDS / max(t, 1e-6)))))
    times = {name: [] for name in names}
    t_loop = time.perf_counter()
    for rep in range(args.reps):
        order = names[rep % len(names):] + names[:rep % len(names)]
        for name in order:
            f, m = ops[name], batch[name]
            comm.Barrier()
            t = time.perf_counter()
            for _ in range(m):
                f()
            comm.Barrier()
            times[name].append((time.perf_counter() - t) / m)
    say(f"{args.reps} interleaved rounds in {time.perf_counter() - t_loop:.1f} s")
    # largest over ranks, per round (barriers make them nearly equal)
    local = np.array([times[n] for n in names])
    worst = np.empty_like(local)
    comm.Allreduce(local, worst, op=MPI.MAX)
    # the local noise time alone (no barrier spread): median over rounds, max over ranks
    result = dict(
        packing=shown(os.path.abspath(args.packing)), label=args.label, n=int(packing.n), ranks=size,
        n_own_max=comm.allreduce(len(gid), op=MPI.MAX),
        date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        host=platform.node(), cpus=os.cpu_count(), load_before=load_before,
        load_after=os.getloadavg(), reps=args.reps, batch=batch,
        median_ms={n: float(np.median(worst[i])) * 1e3 for i, n in enumerate(names)},
        q1_ms={n: float(np.percentile(worst[i], 25)) * 1e3 for i, n in enumerate(names)},
        q3_ms={n: float(np.percentile(worst[i], 75)) * 1e3 for i, n in enumerate(names)},
        products_per_step={m: integs[m].products_per_step for m in MODELS},
        stability_limit=limits, lambda_max=lam, validation=validation,
        petsc=".".join(map(str, PETSc.Sys.getVersion())), numpy=np.__version__,
        mat_type=H.getType(), hessian_nnz=int(H.getInfo()["nz_used"]) if size == 1 else None,
        noise_before=args.noise_before)
    parts_ms = {}
    for m in MODELS:
        names_m = sorted(parts[m])  # the same on every rank
        local = np.array([np.median(parts[m][p]) if parts[m][p] else 0.0 for p in names_m])
        worst_m = np.empty_like(local)
        comm.Allreduce(local, worst_m, op=MPI.MAX)
        parts_ms[m] = {p: float(t) * 1e3 for p, t in zip(names_m, worst_m)}
    result["parts_ms"] = parts_ms
    result["variant_difference"] = variant_diff
    for it in variants.values():
        it.destroy()
    zero.destroy()
    result["instrumented_matches_step"] = instrumented_ok
    for m in MODELS:
        if m in twins:
            twins[m].destroy()
        for obj in (integs[m], dampings[m], cintegs[m], cdampings[m]):
            obj.destroy()
    C.destroy()
    for vec in (x, y, fr, g, q, v):
        vec.destroy()
    H.destroy()
    if rank == 0:
        med = result["median_ms"]
        for name in names:
            say(f"  {name:18s} {med[name]:9.3f} ms   (x{batch[name]} per timing)")
        for m in MODELS:
            say(f"  step_{m} / hmult = {med['step_' + m] / med['hmult']:.3f}")
            if parts_ms.get(m):
                say(f"  {m} step in parts (ms): " +
                    ", ".join(f"{p} {t:.3f}" for p, t in parts_ms[m].items()))
        if args.json:
            with open(args.json, "a") as f:
                f.write(json.dumps(result) + "\n")
            say(f"appended to {args.json}")


# ------------------------------------------------------------------- report

def _fmt(x, digits=2):
    return "—" if x is None else f"{x:.{digits}f}"


def cmd_report(args):
    runs = [json.loads(line) for line in open(args.jsonl) if line.strip()]
    if args.last:
        runs = runs[-args.last:]
    def when(r):
        return datetime.datetime.fromisoformat(r["date"]).timestamp()

    def serial_for(r):
        """The 1-rank run with scipy of the same N nearest in time (itself on 1 rank)."""
        cands = [c for c in runs if c["ranks"] == 1 and c["n"] == r["n"]
                 and "scipy_step_stokes" in c["median_ms"]]
        return min(cands, key=lambda c: abs(when(c) - when(r))) if cands else None

    lines = [
        "| N | packing | ranks | H.mult [ms] | H.multAdd [ms] | stokes step [ms] | stokes / H.mult "
        "| stokes / H.multAdd | normal step [ms] | normal / H.mult | normal / H.multAdd "
        "| noise [ms] | noise / H.mult | scipy stokes step [ms] | speed-up stokes "
        "| scipy normal step [ms] | speed-up normal | load before / after |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    verdicts = []
    for r in runs:
        m = r["median_ms"]
        ref = r if "scipy_step_stokes" in r["median_ms"] else serial_for(r)
        sc_s = ref["median_ms"]["scipy_step_stokes"] if ref else None
        sc_n = ref["median_ms"]["scipy_step_normal"] if ref else None
        rs, rn = m["step_stokes"] / m["hmult"], m["step_normal"] / m["hmult"]
        ras, ran = m["step_stokes"] / m["hmultadd"], m["step_normal"] / m["hmultadd"]
        up_s = sc_s / m["step_stokes"] if sc_s else None
        up_n = sc_n / m["step_normal"] if sc_n else None
        lines.append(
            f"| {r['n']} | {r.get('label') or os.path.basename(r['packing'])} | {r['ranks']} "
            f"| {m['hmult']:.2f} | {m['hmultadd']:.2f} | {m['step_stokes']:.2f} | {rs:.3f} "
            f"| {ras:.3f} | {m['step_normal']:.2f} | {rn:.3f} | {ran:.3f} | {m['noise']:.3f} | {m['noise'] / m['hmult']:.3f} | {_fmt(sc_s)} "
            f"| {_fmt(up_s)} | {_fmt(sc_n)} | {_fmt(up_n)} "
            f"| {r['load_before'][0]:.2f} / {r['load_after'][0]:.2f} |")
        verdict = (f"- N = {r['n']}, {r['ranks']} rank(s): stokes {rs:.3f} H.mult (goal <= 1.2: "
                   f"{'met' if rs <= 1.2 else 'missed'}), normal {rn:.3f} (goal <= 2.4: "
                   f"{'met' if rn <= 2.4 else 'missed'}); against one H.multAdd: stokes {ras:.3f} "
                   f"({'met' if ras <= 1.2 else 'missed'}), normal {ran:.3f} "
                   f"({'met' if ran <= 2.4 else 'missed'})")
        if r["ranks"] == 2 and up_s:
            verdict += (f"; {up_s:.2f} (stokes) and {up_n:.2f} (normal) times faster than serial "
                        f"scipy (goal >= 3: {'met' if min(up_s, up_n) >= 3 else 'missed'})")
        verdicts.append(verdict)
    # the matrix-free contact Hessian (granmpi md's default)
    contact = ["| N | ranks | assembled H.mult [ms] | contact H.mult [ms] | assembled / contact "
               "| stokes step [ms] | / contact mult | / assembled mult | speed-up over scipy "
               "| normal step [ms] | / contact mult | / assembled mult | speed-up over scipy |",
               "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    cverdicts = []
    for r in runs:
        m = r["median_ms"]
        if "cmult" not in m:
            continue
        ref = r if "scipy_step_stokes" in m else serial_for(r)
        cells, ups = [], []
        for model in MODELS:
            st = m["cstep_" + model]
            up = ref["median_ms"]["scipy_step_" + model] / st if ref else None
            ups.append(up)
            cells.append(f"{st:.2f} | {st / m['cmult']:.3f} | {st / m['hmult']:.3f} | {_fmt(up)}")
        contact.append(f"| {r['n']} | {r['ranks']} | {m['hmult']:.2f} | {m['cmult']:.2f} "
                       f"| {m['hmult'] / m['cmult']:.2f} | " + " | ".join(cells) + " |")
        rs, rn = m["cstep_stokes"] / m["hmult"], m["cstep_normal"] / m["hmult"]
        v = (f"- N = {r['n']}, {r['ranks']} rank(s), contact H: stokes step {rs:.3f} assembled "
             f"H.mult (goal <= 1.2: {'met' if rs <= 1.2 else 'missed'}), normal {rn:.3f} (goal "
             f"<= 2.4: {'met' if rn <= 2.4 else 'missed'}); in contact products "
             f"{m['cstep_stokes'] / m['cmult']:.3f} and {m['cstep_normal'] / m['cmult']:.3f}")
        if r["ranks"] == 2 and ups[0]:
            v += (f"; {ups[0]:.2f} (stokes) and {ups[1]:.2f} (normal) times faster than serial "
                  f"scipy (goal >= 3: {'met' if min(ups) >= 3 else 'missed'})")
        cverdicts.append(v)
    # a step, operation by operation, inside the step
    groups = [("2 kicks", ("kick", "maxpy", "maxpy_2")), ("axpy", ("axpy",)),
              ("noise", ("noise",)), ("mean removal", ("mean", "exact_mean", "subtract")),
              ("write F^R", ("write", "scale_copy", "set_array")),
              ("rest of forces (waxpy)", ("forces", "waxpy", "waxpy_2")),
              ("products with H", ("hmult", "hmult_2"))]
    parts = ["| N | ranks | model | " + " | ".join(g for g, _ in groups)
             + " | sum | all but the products | all but the products / one H.mult |",
             "|---:|---:|---|" + "---:|" * (len(groups) + 3)]
    for r in runs:
        for model, p in r.get("parts_ms", {}).items():
            if not p:
                continue
            vals = [sum(p.get(k, 0.0) for k in keys) for _, keys in groups]
            rest = p["total"] - vals[-1]
            parts.append(f"| {r['n']} | {r['ranks']} | {model} | "
                         + " | ".join(f"{x:.3f}" for x in vals)
                         + f" | {p['total']:.2f} | {rest:.3f} | {rest / r['median_ms']['hmult']:.3f} |")
    hot_names = ("hmultadd", "noise", "noise_before", "words_philox", "words_pcg64dxsm", "mean",
                 "draw_stokes", "draw_normal", "maxpy", "axpby", "axpy", "waxpy", "write", "scipy_matvec")
    hot = ["| N | ranks | " + " | ".join(hot_names) + " | noise before / after |",
           "|---:|---:|" + "---:|" * (len(hot_names) + 1)]
    for r in runs:
        m = r["median_ms"]
        gain = m["noise_before"] / m["noise"] if "noise_before" in m else None
        hot.append(f"| {r['n']} | {r['ranks']} | "
                   + " | ".join(_fmt(m.get(k), 3) for k in hot_names) + f" | {_fmt(gain)} |")
    out = ["## Results (generated by `bench_md.py report`)", "",
           "Medians over the interleaved rounds, ms per call, the largest over the ranks. "
           "Speed-up: serial scipy step (on 2 ranks: from the 1-rank run of the same N nearest "
           "in time) / granmpi step.",
           ""] + lines + [
           "", "### The matrix-free contact Hessian (`granmpi md`'s default)", "",
           "`operators.contact_hessian`: products straight from each particle's contacts "
           "(a PETSc 'python' Mat), the same rounds as above. 'stokes/normal step': "
           "`Integrator.step` with it; speed-up: the serial scipy step (CSR) / this step.", ""
           ] + contact + [
           "", "### A step, operation by operation", "",
           "The integrator's own methods called in the order of `Integrator.step` on a twin "
           "integrator (checked bitwise against `Integrator.step`), a clock between them and "
           "timers around the products with H (MatMultAdd), `normal_forces` and the mean; "
           "medians over all replayed steps, ms. 'write F^R': the rest of the draw "
           "(subtracting the mean, -amplitude times the numbers into the Vec); 'rest of "
           "forces': `_forces` without its products. 'stokes' has one product per step, "
           "'normal' two.", ""] + parts + [
           "", "### Operations alone (hot caches)", "",
           "Each timed alone in the same rounds, ms per call: `noise` is `normal_forces` for "
           "this rank's particles (`noise_before`: the previous implementation), `words_*` the "
           "1.5 raw 64-bit words per particle it needs from numpy's Philox (used) or PCG64DXSM "
           "(not used; for comparison), `draw_*` the integrator's whole random-force draw, "
           "`scipy_matvec` one scipy CSR product.", ""] + hot
    var_runs = [r for r in runs if any(k.startswith("variant_") for k in r["median_ms"])]
    if var_runs:
        out += ["", "### Integrator variants, measured (prototypes in this script)", "",
                "Step time of each variant / one bare H.mult (and / one bare H.multAdd(x, 0, y), "
                "the fastest product with H here), same rounds. current: `Integrator.step` (the "
                "fused step); previous: the integrator before it (MatMult, +F^R, maxpy kicks); "
                "fused_pcg: current with the noise's words from PCG64DXSM (timing only). "
                "Largest relative difference of u from `Integrator` after 20 steps: "
                + "; ".join(f"N = {r['n']}, {r['ranks']} rank(s): " + ", ".join(
                    f"{k} {v:.0e}" for k, v in r.get("variant_difference", {}).items())
                    for r in var_runs) + ".", "",
                "| N | ranks | H.multAdd / H.mult | model | current | previous | fused_pcg "
                "| current / H.multAdd | previous / current |",
                "|---:|---:|---:|---|---:|---:|---:|---:|---:|"]
        for r in var_runs:
            m = r["median_ms"]
            for model in MODELS:
                cur = m["step_" + model]
                cells = [cur] + [m.get(f"variant_{model}_{v}") for v in ("previous", "fused_pcg")]
                gain = cells[1] / cur if cells[1] else None
                out.append(f"| {r['n']} | {r['ranks']} | {m['hmultadd'] / m['hmult']:.3f} | {model} | "
                           + " | ".join(_fmt(c / m["hmult"] if c else None, 3) for c in cells)
                           + f" | {cur / m['hmultadd']:.3f} | {_fmt(gain, 3)} |")
    vals = [r for r in runs if r.get("validation")]
    if vals:
        out += ["", "granmpi against the scipy step after 20 steps from rest (largest relative "
                "difference of u, v): " + "; ".join(
                    f"N = {r['n']}: " + ", ".join(f"{k} {v:.1e}" for k, v in r["validation"].items())
                    for r in vals) + "."]
    out += ["", "Runs: " + "; ".join(
        f"N = {r['n']} on {r['ranks']} rank(s) at {r['date']}, {r['reps']} rounds" for r in runs)
        + f". PETSc {runs[0]['petsc']}, numpy {runs[0]['numpy']}, Hessian "
        + ", ".join(sorted({r["mat_type"] for r in runs})) + " (block size 3)."]
    text = "\n".join(out) + "\n"
    if args.out:
        head = open(args.head).read().rstrip() + "\n\n" if args.head else ""
        with open(args.out, "w") as f:
            f.write(head + text)
    print(text)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("run", help="measure (under mpirun)")
    p.add_argument("packing")
    p.add_argument("--reps", type=int, default=15, help="interleaved rounds (default 15)")
    p.add_argument("--batch", type=int, default=3,
                   help="least calls per timing (default 3; more for fast operations)")
    p.add_argument("--json", help="append the results as one JSON line to this file")
    p.add_argument("--label", help="label of the packing in the report")
    p.add_argument("--no-scipy", action="store_true", help="skip the scipy reference")
    p.add_argument("--noise-before", metavar="FILE",
                   help="also time normal_forces from this older noise.py")
    p.add_argument("--variants", action="store_true",
                   help="also time prototype variants of the integrator (suggested changes)")
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("tile", help="tile a cubic packing m x m x m into a .npy")
    p.add_argument("packing")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--factor", type=int, default=2)
    p.set_defaults(func=cmd_tile)
    p = sub.add_parser("report", help="markdown tables from the JSON lines")
    p.add_argument("jsonl")
    p.add_argument("--out", help="write the results file (after --head)")
    p.add_argument("--head", help="text to put before the generated tables")
    p.add_argument("--last", type=int, default=0,
                   help="only the last LAST runs of the file (default: all)")
    p.set_defaults(func=cmd_report)
    args = ap.parse_args()
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())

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
    .venv/bin/python benchmarks/bench_md.py report md.jsonl --head notes.md \\
        --out docs/benchmarks/md.md

``run`` reads the packing, assembles H (PETSc, as ``granmpi`` does), builds one
:class:`granmpi.dynamics.Integrator` per damping model ('stokes', 'normal';
the paper's eta = 0.158, B = 1e-4, dt = 0.005, mass 1) and times, side by
side in one process, in ``--rounds`` interleaved rounds (the order of the
operations rotating every round), ``--batch`` or more calls per timing (enough
for 20 ms) between barriers, the largest time over the ranks; medians are
reported. Everything goes through granmpi's public API:

- ``hmult``: one bare ``H.mult``; ``hmultadd``: one bare ``H.multAdd(x, 0, y)``
  (the same product, faster with this PETSc);
- ``step_stokes``, ``step_normal``: one ``Integrator.step``;
- ``cmult``, ``cmultadd``, ``cstep_stokes``, ``cstep_normal``: the same with
  the matrix-free ``operators.contact_hessian`` (what ``granmpi md`` uses by
  default) in place of the assembled H;
- ``noise``: ``noise.normal_forces`` for this rank's particles;
  ``words_philox``, ``words_pcg64dxsm``: the raw words it needs from numpy's
  Philox and, for comparison, from PCG64DXSM;
- the operations of a step alone, hot in cache, on Vecs of the same layout:
  ``axpby`` (a kick), ``maxpy`` (the kick of an older integrator), ``axpy``,
  ``waxpy``, ``draw_*`` (the integrator's random-force draw, rebuilt from the
  public ``noise.normal_forces`` and ``parallel.row_means``: the integrator's
  own draw is not public) and its pieces ``mean`` (``parallel.row_means``) and
  ``write`` (amplitude times the numbers into the Vec);
- on one rank only (skip with ``--no-scipy``): ``scipy_step_stokes``,
  ``scipy_step_normal`` (the same DPD-VV step in serial numpy/scipy.sparse,
  class ScipyDPDVV below, with H as a scipy CSR matrix from
  ``H.getValuesCSR()`` and the same normal numbers) and ``scipy_matvec``.
  Before timing, 20 steps of both implementations from rest are compared.

The records of ``docs/benchmarks/md.md`` also hold a step timed operation by
operation inside ``Integrator.step`` (``parts_ms``) and prototype integrators
(``variant_*``, ``noise_before``): those timed the integrator's private
methods and were removed after commit 8d0656c; ``report`` still shows them
where a record has them. A step's cost is now the public ``step`` timed whole.

On two ranks ``report`` compares with the serial scipy time of the one-rank
run of the same N nearest in time. Cost of one ``run``: 15 s at N = 64000,
about 2 minutes and 4 GB at N = 512000 on one rank (most of it assembling H
and the stability limit). The 1-minute load average before and after is
recorded: on a loaded machine the timings mean little. ``run --smoke``: two
rounds, one call per timing (seconds on a packing of a few hundred particles).
"""

import datetime
import itertools
import math
import os
import platform
import sys
import time

import numpy as np

import harness  # benchmarks/ is the script's folder
from harness import shown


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

def cmd_run(args):
    import petsc4py

    petsc4py.init(sys.argv[:1])
    from mpi4py import MPI
    from petsc4py import PETSc

    from granmpi import dynamics
    from granmpi.io import read_packing
    from granmpi.noise import normal_forces
    from granmpi.operators import assemble_hessian, contact_hessian, damping_operator
    from granmpi.parallel import row_means

    comm = MPI.COMM_WORLD
    rank, size = comm.Get_rank(), comm.Get_size()
    if args.smoke:
        args.reps, args.batch = 2, 1
    load_before = harness.loadavg()
    say = (lambda *a: print("[bench_md]", *a, flush=True)) if rank == 0 else (lambda *a: None)

    t0 = time.perf_counter()
    packing = read_packing(comm, args.packing)
    H = assemble_hessian(packing)
    k = float(packing.attrs["spring_constant"])
    say(f"N = {packing.n} on {size} rank(s): read + assembled H in "
        f"{time.perf_counter() - t0:.1f} s")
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

    # Vecs of the integrator's layout for the operations of a step
    x, y = H.createVecs()
    fr, g, q, v = (x.duplicate() for _ in range(4))
    z0 = normal_forces(7, 0, gid)
    for vec, s in ((x, 1), (fr, 2), (g, 3), (q, 4), (v, 5)):
        vec.setArray(normal_forces(7, s, gid).ravel())
    amplitude, h = math.sqrt(2.0 * B / DT), DT / (2.0 * MASS)
    step_index = itertools.count(1)

    def write(z=z0):  # -amplitude times the numbers into the Vec, as the integrator does
        with fr as out:
            np.multiply(z.reshape(-1), -amplitude, out=out)

    def draw(remove_mean):  # the integrator's random-force draw, from its public pieces
        z = normal_forces(SEED, next(step_index), gid)
        if remove_mean:
            mean = row_means(comm, z, n_total)
            for a in range(3):
                z[:, a] -= mean[a]
        write(z)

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
        "draw_stokes": lambda: draw(integs["stokes"].remove_mean_force),
        "draw_normal": lambda: draw(integs["normal"].remove_mean_force),
        "mean": lambda: row_means(comm, z0, n_total),
        "write": write,
    }
    # the raw 64-bit words the noise needs (1.5 per particle), from numpy's Philox (used)
    # and from PCG64DXSM (a faster generator, for comparison only)
    n_words = (3 * len(gid) + 1) // 2
    philox, dxsm = np.random.Philox(1), np.random.PCG64DXSM(1)
    ops["words_philox"] = lambda: philox.random_raw(n_words)
    ops["words_pcg64dxsm"] = lambda: dxsm.random_raw(n_words)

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
    batch = harness.batch_sizes(ops, least=args.batch,
                                target=0.0 if args.smoke else TARGET_SECONDS, comm=comm)
    t_loop = time.perf_counter()
    times = harness.interleaved(ops, args.reps, batch=batch, comm=comm)
    say(f"{args.reps} interleaved rounds in {time.perf_counter() - t_loop:.1f} s")
    worst = [times[n] for n in names]  # the largest over the ranks, per round
    result = dict(
        packing=shown(os.path.abspath(args.packing)), label=args.label, n=int(packing.n),
        ranks=size,
        n_own_max=comm.allreduce(len(gid), op=MPI.MAX),
        date=harness.now(), host=platform.node(), cpus=os.cpu_count(), load_before=load_before,
        load_after=harness.loadavg(), reps=args.reps, batch=batch,
        median_ms={n: float(np.median(worst[i])) * 1e3 for i, n in enumerate(names)},
        q1_ms={n: float(np.percentile(worst[i], 25)) * 1e3 for i, n in enumerate(names)},
        q3_ms={n: float(np.percentile(worst[i], 75)) * 1e3 for i, n in enumerate(names)},
        products_per_step={m: integs[m].products_per_step for m in MODELS},
        stability_limit=limits, lambda_max=lam, validation=validation,
        petsc=".".join(map(str, PETSc.Sys.getVersion())), numpy=np.__version__,
        mat_type=H.getType(), hessian_nnz=int(H.getInfo()["nz_used"]) if size == 1 else None,
        revision=harness.revision())
    zero.destroy()
    for m in MODELS:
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
        if args.json:
            harness.append_record(args.json, result)
            say(f"appended to {args.json}")


# ------------------------------------------------------------------- report

def _fmt(x, digits=2):
    return "—" if x is None else f"{x:.{digits}f}"


def cmd_report(args):
    runs = harness.read_records(args.jsonl)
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
            f"| {ras:.3f} | {m['step_normal']:.2f} | {rn:.3f} | {ran:.3f} | {m['noise']:.3f} "
            f"| {m['noise'] / m['hmult']:.3f} | {_fmt(sc_s)} "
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
                         + f" | {p['total']:.2f} | {rest:.3f} "
                           f"| {rest / r['median_ms']['hmult']:.3f} |")
    hot_names = ("hmultadd", "noise", "noise_before", "words_philox", "words_pcg64dxsm", "mean",
                 "draw_stokes", "draw_normal", "maxpy", "axpby", "axpy", "waxpy", "write",
                 "scipy_matvec")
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
                out.append(f"| {r['n']} | {r['ranks']} | {m['hmultadd'] / m['hmult']:.3f} "
                           f"| {model} | "
                           + " | ".join(_fmt(c / m["hmult"] if c else None, 3) for c in cells)
                           + f" | {cur / m['hmultadd']:.3f} | {_fmt(gain, 3)} |")
    vals = [r for r in runs if r.get("validation")]
    if vals:
        out += ["", "granmpi against the scipy step after 20 steps from rest (largest relative "
                "difference of u, v): " + "; ".join(
                    f"N = {r['n']}: "
                    + ", ".join(f"{k} {v:.1e}" for k, v in r["validation"].items())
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
    ap = harness.parser(__doc__.splitlines()[0], smoke=False)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = harness.add_common(sub.add_parser("run", help="measure (under mpirun)"))
    p.add_argument("packing")
    p.add_argument("--rounds", "--reps", dest="reps", type=int, default=15,
                   help="interleaved rounds (default 15)")
    p.add_argument("--batch", type=int, default=3,
                   help="least calls per timing (default 3; more for fast operations)")
    p.add_argument("--json", help="append the results as one JSON line to this file")
    p.add_argument("--label", help="label of the packing in the report")
    p.add_argument("--no-scipy", action="store_true", help="skip the scipy reference")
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

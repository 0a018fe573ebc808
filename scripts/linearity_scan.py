"""Linearity scan: the full equation of motion against both linearisations, over B.

    mpirun -n 2 .venv/bin/python scripts/linearity_scan.py run -n 500 --seed 1 \\
        --model normal --B 1e-8 1e-6 1e-4 --steps 100000 -o scan.json
    .venv/bin/python scripts/linearity_scan.py report scan*.json --figure fig.png

``run`` makes (or reuses, in the ``--work`` folder) a packing with its
``--nev`` lowest modes of H and of K stored (``--nev 0``: every mode, dense),
runs ``granmpi md`` with the same noise seed linearly once per packing
(unstressed H, the paper's, and stressed K) and nonlinearly (eq. 1) for each
B, each on its own copy of the file, and appends one record per (N, seed,
model, B) to the JSON file. The linear runs start from u = v = 0 and are
linear in the noise amplitude sqrt(B): with the same noise, the trajectory
at B is sqrt(B / B_lin) times the one at B_lin, so K_l, S_v and the kinetic
energy scale exactly with B and Psi does not depend on it; the linear
records of every B are the run at ``--linear-B`` rescaled (``--linear-each``
runs them at every B instead, the check of this). Observables: K_l
averaged over the low, middle and high thirds of the stored modes, S_v at
the lowest shell, Psi, the kinetic energy per particle, contact statistics,
each with its error bar. ``report`` prints the ratios nonlinear / linear
(both linearisations), with error bars from the two runs' errors added in
quadrature (an overestimate: the runs share their noise), and B* per
observable: the smallest B from which on the ratio stays more than 5 %
away from 1 beyond twice its error. Costs: N = 500, normal model, 1e5
production steps: about 1 min per B on one core.
"""

import argparse
import json
import math
import os
import shutil
import sys

import numpy as np

OBS = ("K_low", "K_mid", "K_high", "sv_low", "kinetic", "psi")
KINDS = ("unstressed", "stressed", "nonlinear")
PHI = 0.74          # the paper's packing fraction, and a record's without one
NOISE_SEED = 7      # the noise seed of a record without one
THRESHOLDS = (0.05,)
# the hop-rate laws: points where more than this fraction of the particles hop in a quench
# interval are saturated (left out); the size and run length their linear B is quoted for
SATURATED = 0.05
TARGET_N, TARGET_TIME = 512000, 1e4
HOP_KEYS = ("hops", "hop_time", "hop_rate", "hop_rate_err", "hop_rate_upper", "hop_quenches",
            "hop_quench_every", "hop_distance", "hop_transitions", "transition_rate",
            "displaced_from_R", "hop_max_displacement_max")


def _key(rec):
    """What identifies a record: packing (N, phi, seed), noise seed, model, B, dt."""
    return (rec["N"], rec.get("phi", PHI), rec["seed"], rec.get("noise_seed", NOISE_SEED),
            rec["model"], rec["B"], rec.get("dt", 0.005))


def _save(comm, path, records):
    """Write the records atomically on rank 0; every rank returns once the file is there."""
    if comm.Get_rank() == 0:
        with open(path + ".tmp", "w") as f:
            json.dump(records, f, indent=1)
        os.replace(path + ".tmp", path)
    comm.Barrier()


def _summary(out):
    data, a = out["data"], out["attrs"]
    rec = {}
    k, ke = np.asarray(data["kinetic_energy"]), np.asarray(data["kinetic_energy_err"])
    for name, part in zip(("K_low", "K_mid", "K_high"), np.array_split(np.arange(len(k)), 3)):
        rec[name] = (float(k[part].mean()), float(np.sqrt((ke[part] ** 2).sum()) / len(part)))
    exact = np.flatnonzero(np.asarray(data["sv_exact_shell"]))
    rec["sv_low"] = (float(data["sv"][exact[0]]), float(data["sv_err"][exact[0]]))
    rec["kinetic"] = (a["kinetic_energy_per_particle"], a["kinetic_energy_per_particle_err"])
    rec["psi"] = (a["psi_mean"], a["psi_mean_err"])
    for key in ("contacts_open_fraction_mean", "contacts_opened_fraction", "rearranged",
                "rms_displacement", "new_contacts_per_contact", "quench_max_displacement",
                "wall_seconds", "equil_steps", "steps") + HOP_KEYS:
        if key in a:
            rec[key] = a[key].item() if hasattr(a[key], "item") else a[key]
    for key in ("hops_by_distance", "hop_ladder"):
        if key in data:
            rec[key] = np.asarray(data[key]).tolist()
    return rec


def run(args):
    from mpi4py import MPI

    from granmpi.io import write_modes, write_packing
    from granmpi.log import get_logger
    from granmpi.dynamics import EXIT_INTERRUPTED, MDConfig, checkpoint_path, run_md
    from granmpi.modes import lowest_modes
    from granmpi.operators import assemble_hessian, destroying
    from granmpi.packing import make_packing

    comm = MPI.COMM_WORLD
    log = get_logger(comm)
    os.makedirs(args.work, exist_ok=True)
    tag = f"N{args.n}" + (f"_phi{args.phi:g}" if args.phi != PHI else "") + f"_s{args.seed}"
    files = {kind: os.path.join(args.work, f"{tag}_{kind}.h5")
             for kind in ("unstressed", "stressed")}
    packing = None
    for kind, stressed in (("unstressed", False), ("stressed", True)):
        path = files[kind]
        if not os.path.exists(path):
            if packing is None:
                packing = make_packing(comm, args.n, args.phi, seed=args.seed)
            write_packing(comm, path[:-3] + ".part.h5", packing, force=True)
            with destroying(assemble_hessian(packing, stressed=stressed)) as H:
                if args.nev == 0:
                    modes = lowest_modes(comm, H, "all", method="dense")
                else:
                    modes = lowest_modes(comm, H, min(args.nev, 3 * packing.n - 3),
                                         method="auto")
            write_modes(comm, path[:-3] + ".part.h5", modes, store_vectors=True,
                        hessian="stressed" if stressed else "unstressed")
            comm.Barrier()
            if comm.Get_rank() == 0:
                os.replace(path[:-3] + ".part.h5", path)
    records = []
    if comm.Get_rank() == 0 and os.path.exists(args.output):
        with open(args.output) as f:
            records = json.load(f)
    records = comm.bcast(records)

    def one(kind, B, noise_seed):
        """One md run on its own copy of the packing; resumed from its checkpoint if a
        killed invocation left one."""
        on_k = kind == "stressed" and args.stressed_modes == "stressed"
        src = files["stressed" if on_k else "unstressed"]
        path = os.path.join(args.work, f"run_{tag}_{args.model}_{B:g}_{kind}"
                                       f"{'' if on_k else '_Hmodes'}_noise{noise_seed}.h5")
        dynamics = "nonlinear" if kind == "nonlinear" else "linear"
        ckpt = checkpoint_path(path, args.model, "nonlinear" if kind == "nonlinear" else "md")
        resume = os.path.exists(path) and os.path.exists(ckpt)
        if comm.Get_rank() == 0 and not resume:
            shutil.copyfile(src, path)
        comm.Barrier()
        cfg = MDConfig(model=args.model, B=B, dt=args.dt, steps=args.steps, equil=args.equil,
                       sample_every=args.sample_every, sv_every=args.sv_every,
                       psi_every=args.sv_every, q_max=args.q_max, seed=noise_seed,
                       hessian_model="stressed" if kind == "stressed" else "unstressed",
                       dynamics=dynamics,
                       quench_every=args.quench_every if kind == "nonlinear" else 0,
                       hop_distance=args.hop_distance)
        log.info("scan: N = %d, phi = %g, seed %d, noise seed %d, %s model, B = %g, %s%s",
                 args.n, args.phi, args.seed, noise_seed, args.model, B, kind,
                 " (resumed)" if resume else "")
        result = run_md(comm, path, cfg, log, resume=resume, force=not resume)
        if result is None:  # interrupted: the checkpoint stays for the next invocation
            raise SystemExit(EXIT_INTERRUPTED)
        out = _summary(result)
        out["modes"] = "stressed" if on_k else "unstressed"
        comm.Barrier()
        if comm.Get_rank() == 0:
            os.remove(path)
        return out

    if args.redo_stressed:
        # the stressed linear run again, projected on the modes of H (those of the others)
        lin = one("stressed", args.linear_B, args.noise_seeds[0])
        for rec in records:
            if (rec["N"], rec.get("phi", PHI), rec["seed"], rec["model"], rec.get("dt"),
                    rec.get("noise_seed", NOISE_SEED)) == (args.n, args.phi, args.seed,
                                                           args.model, args.dt,
                                                           args.noise_seeds[0]):
                if rec["stressed"].get("modes", "stressed") == "stressed":
                    rec["stressed_on_K_modes"] = rec["stressed"]
                rec["stressed"] = _rescaled(lin, rec["B"] / args.linear_B)
                rec["stressed"]["rescaled_from_B"] = args.linear_B
        _save(comm, args.output, records)
        return
    kinds = ("nonlinear",) if args.nonlinear_only else tuple(args.kinds)
    for noise_seed in args.noise_seeds:
        here = dict(N=args.n, phi=args.phi, seed=args.seed, noise_seed=noise_seed,
                    model=args.model, dt=args.dt)
        done = {_key(r) for r in records if all(k in r for k in kinds)}
        todo = [B for B in args.B if _key(dict(here, B=B)) not in done]
        if not todo:
            continue
        # the linear runs: from -o's records of this packing and noise, or --linear-from
        linear = linear_from([r for r in records if r.get("noise_seed", NOISE_SEED)
                              == noise_seed and r.get("phi", PHI) == args.phi],
                             args.n, args.seed, args.model, args.dt, kinds, args.linear_B)
        if args.linear_from:
            with open(args.linear_from) as f:
                given = [r for r in json.load(f) if r.get("noise_seed", NOISE_SEED) == noise_seed
                         and r.get("phi", PHI) == args.phi]
            linear.update(linear_from(given, args.n, args.seed, args.model, args.dt, kinds,
                                      args.linear_B))
            if not linear:
                raise SystemExit(f"{args.linear_from}: no linear run of N = {args.n}, phi = "
                                 f"{args.phi:g}, seed {args.seed}, noise seed {noise_seed}, "
                                 f"{args.model} model, dt = {args.dt}")
        if not (args.linear_each or args.nonlinear_only):  # the rest once, rescaled to every B
            for kind in KINDS[:2]:
                if kind in kinds and kind not in linear:
                    linear[kind] = one(kind, args.linear_B, noise_seed)
        for B in todo:
            rec = dict(here, B=B, steps=args.steps, nev=args.nev)
            for kind in kinds:
                if kind in linear:
                    rec[kind] = _rescaled(linear[kind], B / args.linear_B)
                    rec[kind].setdefault("rescaled_from_B", args.linear_B)
                else:
                    rec[kind] = one(kind, B, noise_seed)
            records = [r for r in records if _key(r) != _key(rec)] + [rec]
            _save(comm, args.output, records)


def linear_from(records, n, seed, model, dt, kinds, linear_B):
    """The linear runs of ``kinds`` in a scan's records of this packing, model and dt, as
    records at ``linear_B`` (exactly rescaled; the last record of each kind wins)."""
    linear = {}
    for rec in records:
        if (rec["N"], rec["seed"], rec["model"], rec.get("dt")) == (n, seed, model, dt):
            for kind in KINDS[:2]:
                if kind in kinds and kind in rec:
                    linear[kind] = _rescaled(rec[kind], linear_B / rec["B"])
                    linear[kind].setdefault("rescaled_from_B", rec["B"])
    return linear


def _rescaled(rec, factor):
    """A linear run's record at factor times its B (quadratic observables scale, Psi not)."""
    out = dict(rec)
    for key in ("K_low", "K_mid", "K_high", "sv_low", "kinetic"):
        out[key] = (rec[key][0] * factor, rec[key][1] * factor)
    return out


def _ratio(a, b):
    (x, ex), (y, ey) = a, b
    r = x / y
    return r, abs(r) * math.hypot(ex / x if x else 0.0, ey / y if y else 0.0)


QUAD = ("K_low", "K_mid", "K_high", "sv_low", "kinetic")


def combine(recs, o, ref):
    """Ratio nonlinear / ref of observable o over packings: mean and its error.

    The error is the larger of the propagated one (each packing's error bars
    of the two runs added in quadrature, over n packings) and the scatter of
    the packings' ratios (standard error), so that neither the sampling error
    nor packing-to-packing variation is hidden.
    """
    recs = [r for r in recs if ref in r]
    if not recs:
        return math.nan, math.nan
    if o.startswith("K_") and ref == "stressed" and any(
            r["stressed"].get("modes", "stressed") == "stressed" and r.get("nev", 300) != 0
            for r in recs):
        return math.nan, math.nan  # K_l of the stressed run on other modes than the nonlinear's
    q = np.array([_ratio(r["nonlinear"][o], r[ref][o]) for r in recs])
    n = len(q)
    err = math.sqrt((q[:, 1] ** 2).sum()) / n
    if n > 1:
        err = max(err, float(q[:, 0].std(ddof=1)) / math.sqrt(n))
    return float(q[:, 0].mean()), err


def combine_psi(recs, kind):
    recs = [r for r in recs if kind in r]
    if not recs:
        return math.nan, math.nan
    x = np.array([r[kind]["psi"] for r in recs])
    n = len(x)
    err = math.sqrt((x[:, 1] ** 2).sum()) / n
    if n > 1:
        err = max(err, float(x[:, 0].std(ddof=1)) / math.sqrt(n))
    return float(x[:, 0].mean()), err


def departs(recs, o, ref, threshold=0.05):
    """Whether nonlinear / ref departs from 1 by more than ``threshold`` beyond twice its
    error (Psi: the difference beyond twice its error exceeds threshold (|Psi_ref| + 0.2),
    at 5 % that is 5 % of the linear value plus 0.01).

    None where the ratio is not defined (K_l on different mode sets)."""
    if o == "psi":
        (a, ea), (b, eb) = combine_psi(recs, "nonlinear"), combine_psi(recs, ref)
        if math.isnan(b):
            return None
        return abs(a - b) - 2 * math.hypot(ea, eb) > threshold * (abs(b) + 0.2)
    q, e = combine(recs, o, ref)
    if math.isnan(q):
        return None
    return abs(q - 1) - 2 * e > threshold


def b_star(by_b, o, ref, threshold=0.05):
    """The smallest B from which on (scanning down from the largest) the ratio departs."""
    star = None
    for B in sorted(by_b, reverse=True):
        off = departs(by_b[B], o, ref, threshold)
        if off is None:
            return "n/a"
        if not off:
            break
        star = B
    return star


def hop_rate(recs):
    """Hops per particle and unit time of the nonlinear runs at one B: (rate, error, bound,
    hops, exposure N T). With hops: the mean of the runs' rates, its error the larger of
    their standard error and the Poisson error of the pooled count; without: rate 0
    and the 95 % bound -ln(0.05) / (N T) of the pooled exposure. None without quenches."""
    runs = [r["nonlinear"] for r in recs if r["nonlinear"].get("hop_quenches")]
    if not runs:
        return None
    hops = sum(x["hops"] for x in runs)
    exposure = sum(r["N"] * r["nonlinear"]["hop_time"] for r in recs
                   if r["nonlinear"].get("hop_quenches"))
    if not hops:
        return 0.0, math.nan, -math.log(0.05) / exposure, 0, exposure
    rates = np.array([x["hop_rate"] for x in runs])
    err = math.sqrt(hops) / exposure  # Poisson, of the pooled count
    if len(rates) > 1:  # runs that agree by chance do not make the error smaller than that
        err = max(err, float(rates.std(ddof=1)) / math.sqrt(len(rates)))
    return float(rates.mean()), err, math.nan, hops, exposure


def _weighted_line(x, y, sigma):
    """y = intercept + slope x by least squares with errors ``sigma``: ((intercept, slope),
    their covariance)."""
    design = np.column_stack([np.ones_like(x), x]) / sigma[:, None]
    coef, *_ = np.linalg.lstsq(design, y / sigma, rcond=None)
    return coef, np.linalg.pinv(design.T @ design)


def hop_laws(points, n_target, t_target):
    """Two laws of the hop rate r against B, fitted by weighted least squares in ln r
    (weights (r / error)^2) to ``points`` (B, rate, error) with hops counted: activated,
    r = A exp(-E / B) (hops over barriers E in units of B), and a power law,
    r = c B^alpha. For each, ``B_linear``: the B below which a packing of ``n_target``
    particles expects fewer than one hop in a run of ``t_target`` time units,
    n_target t_target r(B) = 1. None for fewer than two points, or when the fitted rate
    does not grow with B (E <= 0 or alpha <= 0: the hops are not activated by the noise
    over the B given, and no law extrapolates them)."""
    pts = [(B, r, e) for B, r, e in points if r > 0]
    if len({B for B, _, _ in pts}) < 2:
        return None
    B, r, e = (np.array(x, dtype=np.float64) for x in zip(*pts))
    sigma = np.where(e > 0, e / r, 1.0)  # the error of ln r; 1 where none is known
    exposure = math.log(n_target * t_target)

    def spread(grad, cov):  # the error of ln B_linear, to first order
        return float(np.sqrt(max(grad @ cov @ grad, 0.0)))

    (a, slope), cov = _weighted_line(1.0 / B, np.log(r), sigma)  # ln r = ln A - E / B
    E, d = -slope, a + exposure
    act = dict(A=math.exp(a), E=E, B_linear=E / d if d > 0 else math.nan,
               ln_err=spread(np.array([-1.0 / d, -1.0 / E]), cov) if d > 0 else math.nan)
    (c, alpha), cov = _weighted_line(np.log(B), np.log(r), sigma)  # ln r = ln c + alpha ln B
    ln_b = -(exposure + c) / alpha
    power = dict(c=math.exp(c), alpha=alpha, B_linear=math.exp(ln_b),
                 ln_err=spread(np.array([-1.0 / alpha, -ln_b / alpha]), cov))
    if not (E > 0 and alpha > 0):
        return None
    return dict(activated=act, power=power, points=len(pts))


def bstar_laws(stars, phi=PHI):
    """B*(N) = b N^beta per (reference, threshold, observable) over the sizes at ``phi``
    with a B*: weighted least squares in ln B*, each point's sigma the scan's resolution,
    gap / sqrt(12) with gap = ln(B* / the B scanned below it) (B* lies in between); a size
    whose B* is the smallest B scanned (it departs at every B) gives a bound only. Returns
    {(ref, threshold, observable): dict(beta, beta_err, b, sizes)} for two sizes or more."""
    out = {}
    for s in stars:
        below = [B for B in s["B_scanned"] if B < (s["B_star"] or 0.0)]
        if s["phi"] != phi or not s["B_star"] or not below:
            continue  # none, n/a, or departing at every B scanned: a bound, not a point
        gap = math.log(s["B_star"] / max(below))
        out.setdefault((s["ref"], s["threshold"], s["observable"]), []).append(
            (s["N"], s["B_star"], gap / math.sqrt(12.0)))
    laws = {}
    for key, pts in out.items():
        if len({n for n, _, _ in pts}) < 2:
            continue
        n, b, sigma = (np.array(x, dtype=np.float64) for x in zip(*sorted(pts)))
        coef, cov = _weighted_line(np.log(n), np.log(b), sigma)
        laws[key] = dict(beta=float(coef[1]), beta_err=float(np.sqrt(cov[1, 1])),
                         b=float(np.exp(coef[0])), sizes=[int(x) for x in n], cov=cov.tolist())
    return laws


def _law_lines(by_b, hops, n_target, t_target):
    """The report's lines on the hop-rate laws of one (N, phi): fitted on the B with hops
    whose rate is not saturated (fewer than SATURATED of the particles hop in a quench
    interval, where one quench sees at most one move a particle)."""
    points, left = [], []
    for B, h in hops.items():
        if h is None or not h[3]:
            continue
        recs = [r["nonlinear"] for r in by_b[B] if r["nonlinear"].get("hop_quenches")]
        interval = float(np.mean([x["hop_time"] / x["hop_quenches"] for x in recs]))
        (left if h[0] * interval >= SATURATED else points).append((B, h[0], h[1]))
    laws = hop_laws(points, n_target, t_target)
    if laws is None:
        if len({B for B, r, _ in points if r > 0}) < 2:
            return []
        used = ", ".join(f"{B:.0e}: {r:.2g}" for B, r, _ in sorted(points))
        return [f"\nHop rates (B: rate) {used}: they do not grow with B, so no hop-rate "
                "law is fitted (the hops are not activated by the noise over these B)."]
    act, power = laws["activated"], laws["power"]
    used = ", ".join(f"{B:.0e}" for B, _, _ in points)
    out = ", ".join(f"{B:.0e}" for B, _, _ in left) or "none"
    return [f"\nHop-rate laws on B = {used} (saturated, left out: {out}): activated "
            f"r = {act['A']:.3g} exp(-{act['E']:.3g} / B), power r = {power['c']:.3g} "
            f"B^{power['alpha']:.2f}. A packing of {n_target} particles expects fewer than "
            f"one hop in {t_target:g} time units below B = {act['B_linear']:.2g} "
            f"(x/ {math.exp(act['ln_err']):.2g}, activated) or {power['B_linear']:.2g} "
            f"(x/ {math.exp(power['ln_err']):.2g}, power law); the factors from the rates' "
            "errors only."]


def merged(records):
    """Records of one packing, noise seed, model, B and dt from separate invocations
    (``--kinds``) joined."""
    out = {}
    for r in records:
        key = _key(r)
        if key in out:
            out[key].update({k: v for k, v in r.items() if k in KINDS or k not in out[key]})
        else:
            out[key] = dict(r)
    return list(out.values())


def grouped(records):
    """{(N, phi, model, dt): {B: records}}: every packing and noise seed of a point together."""
    groups = {}
    for r in records:
        key = (r["N"], r.get("phi", PHI), r["model"], r.get("dt", 0.005))
        groups.setdefault(key, {}).setdefault(r["B"], []).append(r)
    return dict(sorted(groups.items()))


def report(args):
    records = []
    for path in args.files:
        with open(path) as f:
            records += json.load(f)
    records = merged(records)
    lines = []
    partial = [r for r in records if "nonlinear" not in r]
    if partial:  # linear runs whose nonlinear partner is not made (yet)
        lines.append(f"({len(partial)} records without a nonlinear run left out: "
                     + ", ".join(f"N = {r['N']} seed {r['seed']} {r['model']} B = {r['B']:g}"
                                 for r in partial) + ")\n")
        records = [r for r in records if "nonlinear" in r]
    alone = [r for r in records if "unstressed" not in r]
    groups = grouped([r for r in records if "unstressed" in r])
    thresholds = tuple(getattr(args, "thresholds", None) or THRESHOLDS)
    stars_out = []
    for (n, phi, model, dt), by_b in groups.items():
        seeds = sorted({r["seed"] for recs in by_b.values() for r in recs})
        noises = sorted({r.get("noise_seed", NOISE_SEED) for recs in by_b.values() for r in recs})
        where = f"N = {n}, " + (f"phi = {phi:g}, " if phi != PHI else "")
        lines.append(f"\n### {where}{model} model, dt = {dt:g} (packing seeds {seeds}, noise "
                     f"seeds {noises})\n")
        lines.append("| B | runs | open (mean) | opened once | rearranged | rms \\|r - R\\| | "
                     + " | ".join(f"{o} nl/str" for o in QUAD)
                     + " | Psi unstr / str / nl | K_low nl/unstr | sv_low nl/unstr |")
        lines.append("|" + "---|" * (6 + len(QUAD) + 3))
        for B in sorted(by_b):
            recs = by_b[B]
            nl = [r["nonlinear"] for r in recs]
            mean = lambda key: float(np.mean([x[key] for x in nl]))  # noqa: E731
            cells = [f"{B:.0e}", str(len(recs)), f"{mean('contacts_open_fraction_mean'):.3f}",
                     f"{mean('contacts_opened_fraction'):.2f}",
                     f"{sum(bool(x['rearranged']) for x in nl)}/{len(nl)}",
                     f"{mean('rms_displacement'):.2g}"]
            cells += [_fmt(*combine(recs, o, "stressed")) for o in QUAD]
            cells.append(" / ".join(f"{combine_psi(recs, k)[0]:.3f}" for k in KINDS)
                         .replace("nan", "n/a"))
            cells += [_fmt(*combine(recs, o, "unstressed")) for o in ("K_low", "sv_low")]
            lines.append("| " + " | ".join(cells) + " |")
        for ref in ("stressed", "unstressed"):
            for threshold in thresholds:
                stars = []
                for o in OBS:
                    star = b_star(by_b, o, ref, threshold)
                    stars.append(f"{o}: " + ("none" if star is None else star
                                             if isinstance(star, str) else f"{star:.0e}"))
                    stars_out.append(dict(N=n, phi=phi, model=model, dt=dt, ref=ref,
                                          threshold=threshold, observable=o,
                                          B_star=star if not isinstance(star, str) else None,
                                          B_scanned=sorted(by_b)))
                lines.append(f"\nB* against the {ref} linearisation "
                             f"({threshold:.0%}): " + ", ".join(stars))
        hops = {B: hop_rate(recs) for B, recs in sorted(by_b.items())}
        if any(h is not None for h in hops.values()):
            distance = next(r["nonlinear"]["hop_distance"] for recs in by_b.values()
                            for r in recs if r["nonlinear"].get("hop_quenches"))
            ladder = next((r["nonlinear"]["hop_ladder"] for recs in by_b.values()
                           for r in recs if "hop_ladder" in r["nonlinear"]), [])
            lines.append(f"\n| B | runs | hops (> {distance:g} sigma) | particle-time N T | "
                         "hops per particle and unit time | transitions | largest move "
                         "[sigma] | " + " | ".join(f"> {d:g}" for d in ladder) + " |")
            lines.append("|---|---|---|---|---|---|---|" + "---|" * len(ladder))
            for B, h in hops.items():
                if h is None:
                    continue
                rate, err, bound, count, exposure = h
                recs = [r for r in by_b[B] if r["nonlinear"].get("hop_quenches")]
                moves = sum(r["nonlinear"]["hop_transitions"] for r in recs)
                top = max(r["nonlinear"].get("hop_max_displacement_max", math.nan)
                          for r in recs)
                cell = f"< {bound:.2g} (95 %)" if count == 0 else f"{rate:.3g} ± {err:.2g}"
                rungs = [sum(r["nonlinear"]["hops_by_distance"][i] for r in recs
                             if "hops_by_distance" in r["nonlinear"]) for i in range(len(ladder))]
                lines.append(f"| {B:.0e} | {len(recs)} | {count} | {exposure:.3g} | {cell} | "
                             f"{moves} | {top:.2g} | " + " | ".join(map(str, rungs)) + " |")
            lines += _law_lines(by_b, hops, getattr(args, "target_n", TARGET_N),
                                getattr(args, "target_time", TARGET_TIME))
    laws = bstar_laws(stars_out)
    if laws:
        target = getattr(args, "target_n", TARGET_N)
        lines.append(f"\n### B*(N) = b N^beta (phi = {PHI:g})\n")
        lines.append(f"| reference | threshold | observable | sizes | beta | B* at {target} |")
        lines.append("|---|---|---|---|---|---|")
        for (ref, threshold, o), fit in sorted(laws.items()):
            at = np.array([1.0, math.log(target)])
            factor = math.exp(math.sqrt(at @ np.array(fit["cov"]) @ at))
            lines.append(f"| {ref} | {threshold:.0%} | {o} | {', '.join(map(str, fit['sizes']))} "
                         f"| {fit['beta']:.2f} ± {fit['beta_err']:.2f} | "
                         f"{fit['b'] * target ** fit['beta']:.1g} (x/ {factor:.2g}) |")
    if getattr(args, "stars", None):
        with open(args.stars, "w") as f:
            json.dump(stars_out, f, indent=1)
    if getattr(args, "bstar_figure", None):
        _bstar_figure(stars_out, args.bstar_figure)
    if alone:
        lines.append("\n### Nonlinear runs against the same runs at another dt\n")
        lines.append("| N | seed | B | dt | " + " | ".join(OBS)
                     + " | open (mean) | rms \\|r - R\\| |")
        lines.append("|" + "---|" * (4 + len(OBS) + 2))
        for r in alone:
            same = [x for x in records if "unstressed" in x and x["N"] == r["N"]
                    and x["seed"] == r["seed"] and x["model"] == r["model"] and x["B"] == r["B"]]
            for x in same + [r]:
                nl = x["nonlinear"]
                lines.append(f"| {x['N']} | {x['seed']} | {x['B']:.0e} | {x.get('dt', 0.005):g} | "
                             + " | ".join(f"{nl[o][0]:.4g} ± {nl[o][1]:.2g}" for o in OBS)
                             + f" | {nl['contacts_open_fraction_mean']:.3f} | "
                             f"{nl['rms_displacement']:.2f} |")
    text = "\n".join(lines)
    print(text)
    if args.figure:
        _figure(groups, args.figure)
    if getattr(args, "hop_figure", None):
        _hop_figure(groups, args.hop_figure)


def _fmt(x, e):
    return "n/a" if math.isnan(x) else f"{x:.3f} ± {e:.3f}"


def _figure(groups, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # one panel per (N, model): the B of every dt with linear runs (the main dt first)
    panels, dts = {}, {}
    for (n, phi, model, dt), by_b in sorted(groups.items(), key=lambda kv: -kv[0][3]):
        if not any("stressed" in r for recs in by_b.values() for r in recs):
            continue  # a nonlinear-only check (dt): in the tables, not in the figure
        panel = panels.setdefault((n, phi, model), {})
        for b, recs in by_b.items():
            if b not in panel:
                panel[b] = recs
                dts.setdefault((n, phi, model), {}).setdefault(dt, []).append(b)
    keys = list(panels)
    fig, axes = plt.subplots(1, len(keys), figsize=(4.6 * len(keys), 3.8), squeeze=False,
                             sharey=True)
    for ax, key in zip(axes[0], keys):
        n, phi, model = key
        by_b = panels[key]
        B = np.array(sorted(by_b))
        for o, mark in zip(QUAD, "osd^v"):
            q = np.array([combine(by_b[b], o, "stressed") for b in B])
            ax.errorbar(B, q[:, 0], q[:, 1], marker=mark, ms=4, capsize=2,
                        label=f"{o}, nl / stressed")
        q = np.array([combine(by_b[b], "K_low", "unstressed") for b in B])
        ax.errorbar(B, q[:, 0], q[:, 1], marker="x", ls=":", color="k", capsize=2,
                    label="K_low, nl / unstressed")
        ax.axhspan(0.95, 1.05, color="0.9")
        ax.axvline(1e-4, color="0.5", ls="--", lw=0.8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("B")
        seeds = len({r["seed"] for recs in by_b.values() for r in recs})
        steps = dts[key]
        other = "".join(f"; B = {', '.join(f'{b:g}' for b in sorted(bs))} at dt = {dt:g}"
                        for dt, bs in sorted(steps.items())[:-1]) if len(steps) > 1 else ""
        where = f"N = {n}" + (f", phi = {phi:g}" if phi != PHI else "")
        ax.set_title(f"{where}, {model}, {seeds} packing{'s' if seeds > 1 else ''}{other}",
                     fontsize=9)
    axes[0][0].set_ylabel("nonlinear / linear")
    axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _bstar_figure(stars, path):
    """B* against N (phi = 0.74, against the stressed linearisation), one line per
    observable and threshold; where even the largest B scanned does not depart, B* lies
    above the scan: drawn open at the largest B scanned, a lower bound."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 3.8))
    mine = [s for s in stars if s["ref"] == "stressed" and s["phi"] == PHI]
    for (o, threshold), mark in zip(sorted({(s["observable"], s["threshold"]) for s in mine}),
                                    "osd^v<>ph*XD"):
        pts = sorted((s["N"], s["B_star"], max(s["B_scanned"])) for s in mine
                     if (s["observable"], s["threshold"]) == (o, threshold))
        line = ax.plot([n for n, b, _ in pts if b], [b for _, b, _ in pts if b], marker=mark,
                       ms=4, ls="-" if threshold >= 0.05 else "--", label=f"{o}, {threshold:.0%}")
        low = [(n, lo) for n, b, lo in pts if b is None]
        if low:
            ax.plot(*zip(*low), marker=mark, mfc="none", ls="none", color=line[0].get_color())
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("N")
    ax.set_ylabel("B* (eq. 1 against the stressed linearisation)")
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _hop_figure(groups, path):
    """Hops per particle and unit time against B, one line per (N, phi, model); 95 % bounds
    (no hop seen) as open triangles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 3.8))
    for (n, phi, model, dt), by_b in groups.items():
        pts = [(B, hop_rate(recs)) for B, recs in sorted(by_b.items())]
        pts = [(B, h) for B, h in pts if h is not None]
        if not pts:
            continue
        label = f"N = {n}" + (f", phi = {phi:g}" if phi != PHI else "") + f", {model}"
        seen = [(B, h) for B, h in pts if h[3]]
        # on a log axis an error as large as the rate is drawn down to 10 % of it
        low = [min(h[1], 0.9 * h[0]) for _, h in seen]
        line = ax.errorbar([B for B, _ in seen], [h[0] for _, h in seen],
                           [low, [h[1] for _, h in seen]], marker="o", ms=4, capsize=2,
                           label=label)
        bound = [(B, h[2]) for B, h in pts if not h[3]]
        if bound:
            ax.plot([B for B, _ in bound], [b for _, b in bound], "v", mfc="none",
                    color=line[0].get_color())
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("B")
    ax.set_ylabel("hops per particle per unit time")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="what", required=True)
    r = sub.add_parser("run")
    r.add_argument("-n", type=int, default=500)
    r.add_argument("--seed", type=int, default=1)
    r.add_argument("--phi", type=float, default=PHI, help="packing fraction")
    r.add_argument("--noise-seeds", type=int, nargs="+", default=[NOISE_SEED],
                   help="noise seeds: each is a run of every kind at every B")
    r.add_argument("--quench-every", type=int, default=0,
                   help="steps between the nonlinear run's FIRE quenches that count hops")
    r.add_argument("--hop-distance", type=float, default=0.05,
                   help="a hop: a quenched particle moved more than this, sigma")
    r.add_argument("--model", default="normal")
    r.add_argument("--B", type=float, nargs="+", required=True)
    r.add_argument("--steps", type=int, default=100_000)
    r.add_argument("--dt", type=float, default=0.005)
    r.add_argument("--equil", type=int, default=-1)
    r.add_argument("--nev", type=int, default=300, help="modes stored; 0: every mode (dense)")
    r.add_argument("--sample-every", type=int, default=10)
    r.add_argument("--linear-B", type=float, default=1e-4)
    r.add_argument("--linear-each", action="store_true")
    r.add_argument("--stressed-modes", choices=("unstressed", "stressed"), default="unstressed",
                   help="the modes the stressed linear run is projected on: those of H (the "
                        "other runs' modes, so every ratio compares the same K_l) or of K")
    r.add_argument("--redo-stressed", action="store_true",
                   help="only the stressed linear run (on --stressed-modes), replacing the "
                        "stressed records of -o for this N, seed, model and dt")
    r.add_argument("--kinds", nargs="+", choices=KINDS, default=list(KINDS),
                   help="the runs to make (records of separate invocations are merged by "
                        "report)")
    r.add_argument("--linear-from", metavar="JSON",
                   help="take the linear runs of --kinds from this scan output (same N, seed, "
                        "model and dt; they are linear in B, so rescaled exactly) instead of "
                        "running them again; a kind it lacks is run once, as without it")
    r.add_argument("--nonlinear-only", action="store_true",
                   help="no linear runs (a dt or length check of the nonlinear one)")
    r.add_argument("--sv-every", type=int, default=200)
    r.add_argument("--q-max", type=float, default=4.0)
    r.add_argument("--work", default="linearity-work")
    r.add_argument("-o", "--output", required=True)
    p = sub.add_parser("report")
    p.add_argument("files", nargs="+")
    p.add_argument("--figure")
    p.add_argument("--hop-figure", help="hop rate against B")
    p.add_argument("--thresholds", type=float, nargs="+", default=list(THRESHOLDS),
                   help="B* thresholds (relative departure beyond twice the error)")
    p.add_argument("--stars", help="write every B* as JSON here")
    p.add_argument("--bstar-figure", help="B* against N")
    p.add_argument("--target-n", type=int, default=TARGET_N,
                   help="the hop-rate laws' linear B: for a packing of this many particles")
    p.add_argument("--target-time", type=float, default=TARGET_TIME,
                   help="... and a run of this many time units")
    args = parser.parse_args(argv)
    (run if args.what == "run" else report)(args)


if __name__ == "__main__":
    sys.exit(main())

"""The cost of a job and of a campaign, from measured costs: one model for all of granmpi.

``granmpi jobs render`` prints it in the header of every campaign script
(:func:`cost_lines`), ``benchmarks/campaign_cost.py`` writes the tables of ``docs/campaign-cost.md``
with it from ``jobs/paper/*.toml``, and ``docs/cluster.md`` quotes it. Every
constant below is a measurement on one 2-core machine, 2 ranks (core-seconds
are wall seconds times 2), with the page that records it; costs between the
measured sizes follow power laws through the neighbouring points. Parallel
efficiency is taken as perfect (1 to 2 ranks measured 1.55 to 2.02,
``docs/benchmarks/scale-512000.md``), so wall time on R ranks is core-seconds / R.

No PETSc or MPI import: the command line calls it before PETSc starts.
"""

import math

from .params import ETA
from .theory import relaxation_time

__all__ = ["lambda_1", "pack_core_seconds", "modes_core_seconds", "md_steps",
           "sample_core_seconds", "sample_wall_hours", "md_samples", "campaign_core_hours",
           "cost_lines", "PARTS"]

# lambda_1, the lowest non-zero eigenvalue, at two sizes (docs/benchmarks/speed-error.md):
# lambda_1 ~ N^-0.637 (N = 512000: the law gives 1.53e-3, the eigensolve found 1.44e-3)
LAMBDA_1 = {2000: 0.0523, 16000: 0.0139}
# wall seconds on 2 ranks of one packing, `granmpi pack` (docs/benchmarks/packing.md: the
# median over 5 seeds at N = 8000 and 3 at 64000 at 6faf5d4; N = 512000 the mean of seeds
# 1 and 2, 665 and 633 s)
PACK_S = {8000: 4.18, 64000: 49.45, 512000: 649.0}
# wall seconds on 2 ranks of the 50 lowest modes by `auto` with the moduli: sinvert-checked
# at 8000 (the whole process), chebyshev at 64000 (modes-chebyshev-64000.md, the mean of
# 23.5 and 22.0 s) and 512000 (the stage with the assembly, modes-chebyshev-512000.md)
MODES_S = {8000: 4.25, 64000: 22.75, 512000: 363.1}
MODES_NEV = 50
DENSE_CORE_S_PER_N3 = 0.3e-9  # every mode (dense LAPACK), one core: 0.3 ns x (3N)^3
# core-microseconds per particle and DPD-VV step with every observable (K_l of 50 modes,
# energy and contact check every 10 steps, S_v and Psi every 500), the contact Hessian:
# 1000 steps at N = 511999 in 38.7 s (stokes) and 64.9 s (normal) on 2 ranks
# (docs/benchmarks/scale-512000.md); mixed as normal; tangential 3.5 / 1.95 of normal,
# the ratio of their products with H (docs/benchmarks/md.md)
_US = 1e6 * 2 / 511999 / 1000
STEP_CORE_US = dict(stokes=38.7 * _US, normal=64.9 * _US, mixed=64.9 * _US,
                    tangential=64.9 * _US * 3.5 / 1.95)
# core-microseconds per particle of one exact sample of the normal model with every
# observable: 23.1 s at N = 511999 on 2 ranks (scale-512000.md; two CG solves). Every
# model is priced at it (a Stokes sample is one solve: an upper bound)
SAMPLE_CORE_US = 23.1 * 2 / 511999 * 1e6
SOLVE_FRACTION = 0.5  # one CG solve of the expected S_v: half a sample
SOLVES_PER_VECTOR = 6  # expected S_v: 6 CG solves per wave vector (q and -q once)
PARTS = ("packing", "modes", "md", "exact")


def _power_law(points, n):
    xs = sorted(points)
    i = max(0, min(len(xs) - 2, sum(x <= n for x in xs) - 1))
    a, b = xs[i], xs[i + 1]
    return points[a] * (n / a) ** (math.log(points[b] / points[a]) / math.log(b / a))


def lambda_1(n):
    """The lowest non-zero eigenvalue of H at phi = 0.74 (a power law in N)."""
    return _power_law(LAMBDA_1, n)


def pack_core_seconds(n):
    return 2.0 * _power_law(PACK_S, n)


def modes_core_seconds(n, nev):
    """The modes stage: every mode (nev 0 or 'all') by LAPACK, else scaled with nev / 50."""
    if nev in (0, None, "all"):
        return DENSE_CORE_S_PER_N3 * (3.0 * n) ** 3
    return 2.0 * _power_law(MODES_S, n) * max(nev, 1) / MODES_NEV


def _box(n, phi):
    return (n * math.pi / 6.0 / phi) ** (1.0 / 3.0)


def _shell_vectors(shells):
    """Wave vectors n with 0 < |n|^2 <= the shells-th occupied |n|^2, n and -n once."""
    r = int(math.isqrt(4 * shells)) + 2
    counts = {}
    for a in range(-r, r + 1):
        for b in range(-r, r + 1):
            for c in range(-r, r + 1):
                m = a * a + b * b + c * c
                if m:
                    counts[m] = counts.get(m, 0) + 1
    occupied = sorted(counts)[:shells]
    return sum(counts[m] for m in occupied) // 2, occupied[-1]


def _expected_sv_vectors(job):
    ob, which = job["observe"], job["exact"]["expected_sv"]
    if which == "none":
        return 0
    if which == "lowest":
        return _shell_vectors(1)[0]
    vectors, last = _shell_vectors(ob["sv_shells"])
    if which == "all":
        step = 2.0 * math.pi / _box(job["packing"]["n"], job["packing"]["phi"])
        bins = max(0, math.ceil((ob["q_max"] - math.sqrt(last) * step) / step))
        vectors += bins * ob["sv_per_bin"]
    return vectors


def md_steps(job, model):
    """Equilibration plus production steps of one md run (equil -1: five of the slowest
    relaxation times, of the lowest mode lambda_1(N))."""
    md, ph = job["md"], job["physics"]
    if md["equil"] >= 0:
        return md["equil"] + md["steps"]
    lam = lambda_1(job["packing"]["n"])
    gamma = dict(stokes=ph["eta_s"], normal=ph["eta_n"] * lam,
                 mixed=ph["eta_s"] + ph["eta_n"] * lam, tangential=ph["eta_n"] * lam)[model]
    tau = float(relaxation_time([lam], [gamma])[0])
    if model == "stokes":
        tau = max(tau, 1.0 / (ph["eta_s"] or ETA))
    return int(math.ceil(5.0 * tau / md["dt"])) + md["steps"]


def sample_core_seconds(job, with_md=True):
    """Core-seconds of one sample (one seed) of ``job``, per part (``PARTS``)."""
    n = job["packing"]["n"]
    out = dict(packing=0.0 if job["packing"]["from"] else pack_core_seconds(n),
               modes=modes_core_seconds(n, job["modes"]["nev"]), md=0.0, exact=0.0)
    if with_md:
        for dynamics in job["md"]["dynamics"]:
            for model in job["md"]["models"]:
                out["md"] += md_steps(job, model) * n * STEP_CORE_US[model] * 1e-6
    ex = job["exact"]
    per_run = (ex["samples"] + SOLVE_FRACTION * SOLVES_PER_VECTOR * _expected_sv_vectors(job))
    out["exact"] = len(ex["models"]) * per_run * n * SAMPLE_CORE_US * 1e-6
    return out


def md_samples(job, samples, first_seed=0):
    """How many of the seeds first_seed .. first_seed + samples - 1 run the md models."""
    if not job["md"]["models"]:
        return 0
    limit = job["md"]["seeds"]
    if limit < 0:
        return samples
    return max(0, min(first_seed + samples, limit) - first_seed)


def campaign_core_hours(job, samples, first_seed=0):
    """Core-hours of ``samples`` seeds of ``job``, per part (``PARTS``)."""
    with_md = md_samples(job, samples, first_seed)
    full = sample_core_seconds(job, with_md=True)
    return {part: (full[part] * (with_md if part == "md" else samples)) / 3600.0
            for part in PARTS}


def sample_wall_hours(job, ranks, with_md=True):
    """Wall hours of one sample on ``ranks`` ranks (perfect scaling assumed)."""
    return sum(sample_core_seconds(job, with_md).values()) / 3600.0 / max(ranks, 1)


def cost_lines(job, samples, first, ranks, hours):
    """The ``Cost:`` lines of a campaign script's header (``granmpi jobs render``)."""
    runs_md = md_samples(job, samples, first)
    total = sum(campaign_core_hours(job, samples, first).values())
    lines = [f"about {sample_wall_hours(job, ranks, False):.2g} h per sample on {ranks} ranks"]
    if runs_md:
        which = "every seed" if runs_md == samples else f"{runs_md} of the seeds"
        lines[0] += (f" without md, {sample_wall_hours(job, ranks, True):.2g} h with md "
                     f"({which});")
    lines.append(f"{total:.3g} core-hours in all (granmpi/cost.py: measured costs, perfect "
                 "scaling assumed;")
    lines.append(f"docs/campaign-cost.md); {hours:g} h requested.")
    return "\n#           ".join(lines)

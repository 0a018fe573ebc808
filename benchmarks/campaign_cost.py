#!/usr/bin/env python3
"""The cost of the paper's full campaign, from costs measured on this machine.

    .venv/bin/python benchmarks/campaign_cost.py [--step-us US] > table.md

Prints the markdown tables of ``docs/campaign-cost.md``: per system size,
the core-hours of the DPD-VV path and of the exact path, and those of the
packings and modes that both paths need. The reasoning is in that file; the
inputs are the constants below, each with the measurement it comes from
(core-seconds are wall seconds times the 2 ranks of this machine).
"""

import argparse
import math

# sizes and samples (packings) of the paper: jobs/paper/N*.toml
SIZES = [1000, 2000, 4000, 8000, 16000, 32000, 64000, 128000, 256000, 512000]
SAMPLES = {n: (500 if n <= 128000 else 250) for n in SIZES}
DT, ETA_N, M, K = 0.005, 0.158, 1.0, 1.0
EQUIL_TAUS = 5.0

# lambda_1 at two sizes (docs/benchmarks/speed-error.md): lambda_1 ~ N^-0.637
LAMBDA_1 = {2000: 0.0523, 16000: 0.0139}
# one exact sample of the normal model with every observable (K_l of 50
# modes, energy, S_v to q 0.3, Psi): 23.1 s at N = 511999 on 2 ranks
# (docs/benchmarks/scale-512000.md; 1.005 s at N = 16000, 126 core-us per
# particle, docs/benchmarks/speed-error.md: the cost is linear in N)
EXACT_CORE_US_PER_PARTICLE = 23.1 * 2 / 511999 * 1e6
# wall seconds on 2 ranks for one packing (docs/benchmarks/packing.md,
# packing-512000-scaling.md) and for its 50 lowest modes by the default method
# (fifteenth session: at 8000 sinvert-checked, 4.25 s for the whole `granmpi modes`
# process; at 64000 chebyshev, 23.5 and 22.0 s, modes-chebyshev-64000.md; at 512000
# chebyshev, the stage with the assembly 363.1 s, modes-chebyshev-512000.md); power laws
# between the points
PACK_S = {8000: 7.41, 64000: 50.73, 512000: 986.2}
MODES_S = {8000: 4.25, 64000: 22.75, 512000: 363.1}


def lambda_1(n):
    (n0, l0), (n1, l1) = sorted(LAMBDA_1.items())
    slope = math.log(l1 / l0) / math.log(n1 / n0)
    return l0 * (n / n0) ** slope


def interpolate(points, n):
    """Power law through the two measured sizes around n (the end pair outside)."""
    xs = sorted(points)
    i = max(0, min(len(xs) - 2, sum(x <= n for x in xs) - 1))
    a, b = xs[i], xs[i + 1]
    slope = math.log(points[b] / points[a]) / math.log(b / a)
    return points[a] * (n / a) ** slope


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--step-us", type=float, required=True,
                    help="core-microseconds per particle and DPD-VV step, with the observables")
    args = ap.parse_args()
    rows = ["| N | samples | lambda_1 (scaled) | tau = m k / (eta_n lambda_1) | steps per tau "
            "| DPD-VV core-hours | exact core-hours | packings + modes core-hours |",
            "|---:|---:|---:|---:|---:|---:|---:|---:|"]
    total = dict(md=0.0, exact=0.0, common=0.0)
    for n in SIZES:
        s = SAMPLES[n]
        lam = lambda_1(n)
        tau = M * K / (ETA_N * lam)
        steps = tau / DT
        # (5 + samples) tau per model, two models
        md = 2 * (EQUIL_TAUS + s) * steps * n * args.step_us / 3.6e9
        exact = 2 * s * n * EXACT_CORE_US_PER_PARTICLE / 3.6e9
        common = s * 2 * (interpolate(PACK_S, n) + interpolate(MODES_S, n)) / 3600
        total["md"] += md
        total["exact"] += exact
        total["common"] += common
        rows.append(f"| {n} | {s} | {lam:.3g} | {tau:.3g} | {steps:.3g} | {md:.3g} "
                    f"| {exact:.3g} | {common:.3g} |")
    rows.append(f"| all | | | | | **{total['md']:.3g}** | **{total['exact']:.3g}** "
                f"| **{total['common']:.3g}** |")
    print("\n".join(rows))
    md_all, ex_all = total["md"] + total["common"], total["exact"] + total["common"]
    print(f"\nWith the packings and modes: DPD-VV path {md_all:.3g} core-hours, exact path "
          f"{ex_all:.3g}: a factor of {md_all / ex_all:.3g}. Without them: "
          f"{total['md'] / total['exact']:.3g}.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

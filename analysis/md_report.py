#!/usr/bin/env python3
"""Report and plot the md, exact and nonlinear results of granmpi files against the theory.

    python analysis/md_report.py out/demo.h5 [more.h5 ...] [--figure md.png]

For every /results/<model>/<method> group (md, exact, nonlinear; in that order
within a model): K_l of each stored mode against the
theory B / (2 gamma_l) (Stokes gamma = eta_s, normal eta_n lambda_l / k, mixed
their sum), its chi^2 per mode, S_v(q) against 3 B / (m eta_s) in the Stokes
model, the energies, Psi, the contact-opening check and the run lengths in
relaxation times. Needs only h5py, numpy, granmpi.theory (numpy only, no MPI
or PETSc) and, for --figure, matplotlib (Agg).
"""

import argparse
import sys

import h5py
import numpy as np

from granmpi.io.schema import MissingGenerationError, check_schema, result_groups
from granmpi.theory import kinetic_energy, sv_stokes

METHODS = ("md", "exact", "nonlinear")  # reported in this order within a model


def theory_k(model, lam, a):
    """The paper's K_l (granmpi.theory, numpy only), or None for non-commuting damping."""
    if model not in ("stokes", "normal", "mixed"):
        return None
    return kinetic_energy(model, lam, a["B"], a["eta_s"], a["eta_n"], a["spring_constant"])


def runs(path):
    """(model, method, datasets, attrs) of every md, exact and nonlinear result in a file."""
    with h5py.File(path, "r") as f:
        check_schema(f, path, ValueError, required=())  # MissingGenerationError: a copy alone
        for model, method, g in result_groups(f, METHODS):
            yield model, method, {k: g[k][()] for k in g}, dict(g.attrs)


def report(path, model, method, d, a):
    print(f"{path}: /results/{model}/{method}  ({a['n_ranks']} ranks, {a['wall_seconds']:.1f} s)")
    if method == "exact":
        kind = ("samples of one chain" if a.get("reduced_sampling") == "chain"
                else "independent samples")
        print(f"  {a['samples']} {kind} ({a['method']}), B = {a['B']:g}, "
              f"{a['seconds_per_sample']:.3g} s each, CG iterations {a['cg_iterations_mean']:.1f}")
    else:
        report_md_lengths(a)
    _report_observables(model, d, a)
    for line in str(a.get("warnings", "")).splitlines():
        print(f"  raised during the run: {line}")


def report_md_lengths(a):
    print(f"  dt = {a['dt']:g}, B = {a['B']:g}, equil {a['equil_steps']} + production "
          f"{a['production_steps']} steps = {a['equil_in_relaxation_times']:.2f} + "
          f"{a['production_in_relaxation_times']:.2f} relaxation times "
          f"(tau = {a['relaxation_time']:.4g}){'' if a['equilibrated'] else '  NOT EQUILIBRATED'}")


def _report_observables(model, d, a):
    print(f"  contacts opened: {a['contacts_opened_fraction']:.3g} (largest normal displacement "
          f"{a['max_normal_displacement_over_overlap']:.3g} x overlap)")
    if "kinetic_energy_per_particle" in a:
        print(f"  energy per particle: kinetic {a['kinetic_energy_per_particle']:.6g} +- "
              f"{a['kinetic_energy_per_particle_err']:.2g}, potential "
              f"{a['potential_energy_per_particle']:.6g} +- "
              f"{a['potential_energy_per_particle_err']:.2g}")
    if "kinetic_energy" in d:
        k, err, lam = d["kinetic_energy"], d["kinetic_energy_err"], d["mode_eigenvalues"]
        th = d.get("kinetic_energy_expected", theory_k(model, lam, a))
        good = d.get("kinetic_energy_reliable", np.ones(len(k), bool)).astype(bool)
        if th is not None:
            chi2 = np.nanmean(((k - th) / err)[good] ** 2) if good.any() else np.nan
            print(f"  K_l: {len(k)} modes, mean K_l / theory = {np.mean(k / th):.4f}, "
                  f"chi^2 per mode {chi2:.2f} over the {good.sum()} with reliable error bars")
        else:
            print(f"  K_l: {len(k)} modes, {k.min():.4g} .. {k.max():.4g}")
        if "kinetic_energy_felt" in d:  # modes of the stressed K: which per-mode law holds
            ref = d.get("kinetic_energy_expected", k)
            for name, law in (("felt damping B / (2 e^T Gamma e)", d["kinetic_energy_felt"]),
                              ("paper's law with K's eigenvalues", d["kinetic_energy_naive"])):
                if np.all(np.isfinite(law)):
                    r = ref / law
                    print(f"    K_l / {name}: mean {np.mean(r):.4f}, {r.min():.4f} .. "
                          f"{r.max():.4f}")
    if "reduced_error_estimate" in a:
        print(f"  reduced Lyapunov: n = {a['reduced_n']} modes of K (kappa_n = "
              f"{a['reduced_kappa_n']:.4g}), estimated error {a['reduced_error_estimate']:.2g} "
              f"(tolerance {a['reduced_tol']:g}; K_l of the lowest "
              f"{a.get('reduced_checked_modes', '?')} stored modes checked)")
    if "sv" in d:
        line = ", ".join(f"{q:.3f}: {s:.4g}" for q, s in zip(d["sv_q"][:4], d["sv"][:4]))
        print(f"  S_v(q) lowest q: {line}")
        if model == "stokes":
            print(f"    Stokes theory 3B/(m eta_s) = "
                  f"{sv_stokes(a['B'], a['mass'], a['eta_s']):.4g}")
    if "psi_mean" in a:
        print(f"  Psi: mean {a['psi_mean']:.4f} +- {a['psi_mean_err']:.2g}")


def figure(items, out):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    for path, model, method, d, a in items:
        label = f"{model} {method}"
        if "kinetic_energy" in d:
            lam = d["mode_eigenvalues"]
            ax1.errorbar(np.sqrt(lam), d["kinetic_energy"], d["kinetic_energy_err"], fmt=".",
                         label=label)
            th = theory_k(model, lam, a)
            if "kinetic_energy_felt" in d:  # stressed: the felt-damping law, and the naive one
                ax1.plot(np.sqrt(lam), d["kinetic_energy_felt"], "k-", lw=0.8)
                ax1.plot(np.sqrt(lam), d["kinetic_energy_naive"], "k:", lw=0.8)
            elif th is not None:
                ax1.plot(np.sqrt(lam), th, "k-", lw=0.8)
        if "sv" in d:
            ax2.errorbar(d["sv_q"], d["sv"], d["sv_err"], fmt="o", ms=3, label=label)
            if "sv_expected" in d:
                ax2.plot(d["sv_q"], d["sv_expected"], "k-", lw=0.8)
    ax1.set(xscale="log", yscale="log", xlabel=r"$\omega_l$", ylabel=r"$K_l$")
    ax2.set(xscale="log", yscale="log", xlabel=r"$q\sigma$", ylabel=r"$S_v(q)$")
    ax1.legend()
    ax2.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    print(f"wrote {out}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+")
    parser.add_argument("--figure", help="write K_l and S_v(q) plots to this image")
    args = parser.parse_args(argv)
    items, status = [], 0
    for path in args.files:
        try:
            found = list(runs(path))
        except MissingGenerationError as exc:  # a copy without its generation files
            print(f"md_report: {exc}", file=sys.stderr)
            status = 2
            continue
        except (OSError, ValueError) as exc:
            print(f"{path}: cannot read: {exc}", file=sys.stderr)
            status = max(status, 1)
            continue
        if not found:
            print(f"{path}: no md or exact results", file=sys.stderr)
            status = max(status, 1)
        for model, method, d, a in found:
            report(path, model, method, d, a)
            items.append((path, model, method, d, a))
    if args.figure and items:
        figure(items, args.figure)
    return status


if __name__ == "__main__":
    sys.exit(main())

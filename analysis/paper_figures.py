#!/usr/bin/env python3
"""The paper's figures from a summary (``aggregate.py``) or from result files.

    python analysis/paper_figures.py summary.h5 --out figures/ [--method exact]
    python analysis/paper_figures.py results/*.h5 --out figures/   # aggregated on the fly

Every size in the summary is drawn, coloured by N (PNG and PDF, sized for a
paper column):

- fig1_kinetic_energy: K_l against omega_l, Stokes and normal panels: every
  mode of one packing at each size that stored all its modes (small dots),
  the binned mean over packings with standard errors at every size (the
  larger sizes give the low-omega end), and the theory lines B / (2 eta_s) and
  B k / (2 eta_n m omega^2);
- fig2_alignment: the instantaneous Psi_i (eq. 16) of one stored snapshot per
  model at the size nearest N = 16000 (``--snapshot-n``), a slab of thickness
  ``--slab`` sigma seen along z, one colour scale for both panels as in the
  paper; fig2_alignment_average: the time- or sample-averaged Psi_i of the
  same packing; fig2_psi_distribution: the distribution of the instantaneous
  Psi_i at every size;
- fig3_structure_factor: S_v(q) of every size, one panel per model, with the
  Stokes constant 3 B / (m eta_s) and the normal model's no-fit low-q law
  (B k / (m^2 eta_n q^2)) (1/c_L^2 + 2/c_T^2) from the largest size's sound
  speeds;
- fig3_collapse: S_v q^2 at the lowest shell over that law, against N, sampled
  and exact (the collapse table, which is also printed);
- fig4_psi_finite_size: the mean Psi against N^(-1/3), one panel per model,
  with the weighted fit Psi(N) = Psi_inf + a N^(-1/3) and Psi_inf with its error.

The summary's Hessian model (``hessian_model``: the paper's unstressed H or the
stressed K) is in every title. For a stressed summary Fig. 1 is drawn on K's
modes (omega_l = sqrt(kappa_l / m)) with two laws: the per-mode law with the
damping the mode feels, B / (2 e_l^T Gamma e_l) (binned like K_l, a line per
size), and the paper's law with K's eigenvalues, B k / (2 eta_n kappa_l) (black).
Fig. 3 carries, per size, the low-q power law fitted per packing over the
lowest shells (``aggregate.py --fit-shells``), its exponent's mean and
standard error over packings and the number of packings in the legend.
``--overlay SUMMARY`` draws a second summary (the other Hessian model, same
packings) on the same panels of Figs. 1, 3 and 4 in open markers. Where a
summary has nonlinear runs (``/results/<model>/nonlinear``, eq. 1) they are
drawn too (crosses) in Figs. 1, 3 and 4.

Needs h5py, numpy and matplotlib (Agg); no MPI.
"""

import argparse
import os
import sys

import numpy as np

from granmpi.io.schema import MissingGenerationError
from granmpi.post import (AggregateError, collapse_lines, expand, is_summary,
                          psi_finite_size_fit, read_summary, summarise)
from granmpi.theory import kinetic_energy, sv_low_q, sv_stokes

MODELS = ("stokes", "normal")
COLUMN = 3.4  # inches, one column of a two-column paper
STYLE = {"font.size": 7, "axes.titlesize": 7, "axes.labelsize": 7, "legend.fontsize": 5.5,
         "xtick.labelsize": 6, "ytick.labelsize": 6, "lines.markersize": 2.5,
         "savefig.bbox": "tight", "savefig.pad_inches": 0.02}


def describe(summary):
    """The summary's Hessian model in words, for titles and legends."""
    return ("stressed K" if summary.get("hessian_model") == "stressed"
            else "unstressed H (paper)")


def _nonlinear(summaries, model):
    """{N: (data, attrs)} of the nonlinear runs of ``model`` in any of the summaries."""
    out = {}
    for s in summaries:
        if s is not None:
            for n, v in _groups(s, model, "nonlinear")[1].items():
                out.setdefault(n, v)
    return dict(sorted(out.items()))


def _overlay_colours(plt, summary, overlay, method):
    sizes = set(_all_sizes(summary, method))
    if overlay is not None:
        sizes |= set(_all_sizes(overlay, method))
    for s in (summary, overlay):
        for model in MODELS:
            sizes |= set(_nonlinear([s], model))
    return _colours(plt, sorted(sizes) or [1])


def _groups(summary, model, method):
    """{N: (data, attrs)} of one model, for ``method`` (default exact, else md)."""
    for m in ([method] if method else ["exact", "md"]):
        found = {n: v for (mo, me, n), v in summary["groups"].items() if mo == model and me == m}
        if found:
            return m, dict(sorted(found.items()))
    return None, {}


def _colours(plt, sizes):
    cmap = plt.get_cmap("viridis")
    sizes = sorted(sizes)
    if len(sizes) == 1:
        return {sizes[0]: cmap(0.2)}
    lo, hi = np.log(sizes[0]), np.log(sizes[-1])
    return {n: cmap(0.9 * (np.log(n) - lo) / (hi - lo)) for n in sizes}


def _all_sizes(summary, method):
    return sorted({n for model in MODELS for n in _groups(summary, model, method)[1]})


def _save(fig, out, name):
    from matplotlib.ticker import NullFormatter

    for ax in fig.axes:  # no crowded minor labels on log axes spanning over a decade
        for axis, scale, (lo, hi) in ((ax.xaxis, ax.get_xscale(), ax.get_xlim()),
                                      (ax.yaxis, ax.get_yscale(), ax.get_ylim())):
            if scale == "log" and lo > 0 and hi / lo > 10:
                axis.set_minor_formatter(NullFormatter())
    paths = []
    for ext in ("png", "pdf"):
        path = os.path.join(out, f"{name}.{ext}")
        fig.savefig(path, dpi=300 if ext == "png" else None)
        paths.append(path)
    return paths


def _finish(plt, fig, drawn, out, name):
    """The figure's files (``_save``), or none and the figure closed if nothing was drawn."""
    if not drawn:
        plt.close(fig)
        return []
    fig.tight_layout()
    return _save(fig, out, name)


def _two_panels(plt, summary, method, height=0.75, **kw):
    """(figure, its Stokes and normal axes, colour by N) two columns wide."""
    colour = _colours(plt, _all_sizes(summary, method))
    fig, axes = plt.subplots(1, 2, figsize=(2 * COLUMN, height * COLUMN), **kw)
    return fig, axes, colour


def _binned_k(ax, d, colour, label, open_=False, marker="o"):
    """The binned K_l with its errors; (lowest, highest) omega drawn, or None."""
    if "k_mean" not in d:
        return None
    ok = np.isfinite(d["k_mean"])
    if not ok.any():
        return None
    ax.errorbar(d["omega"][ok], d["k_mean"][ok], np.nan_to_num(d["k_sem"][ok]), fmt=marker,
                ms=2.2, lw=0.6, color=colour, label=label, mfc="none" if open_ else None)
    return d["omega"][ok].min(), d["omega"][ok].max()


def fig1(plt, summary, method, out, overlay=None):
    colour = _overlay_colours(plt, summary, overlay, method)
    fig, axes = plt.subplots(1, 2, figsize=(2 * COLUMN, 0.75 * COLUMN), sharey=True)
    stressed = summary.get("hessian_model") == "stressed"
    drawn = False
    for ax, model in zip(axes, MODELS):
        used, groups = _groups(summary, model, method)
        lo, hi = np.inf, 0.0
        felt_label = True
        for n, (d, a) in groups.items():
            if "k_mean" not in d:
                continue
            if "modes_k" in d and len(d["modes_k"]) >= 3 * a["n_particles_mean"] - 10:
                ax.plot(d["modes_omega"], d["modes_k"], ".", ms=0.8, alpha=0.35,
                        color=colour[n], rasterized=True)
            span = _binned_k(ax, d, colour[n], f"N = {n}")
            if span is None:
                continue
            if "k_felt_mean" in d:  # the law with the damping each mode feels, binned
                ok = np.isfinite(d["k_felt_mean"])
                ax.plot(d["omega"][ok], d["k_felt_mean"][ok], "-", lw=0.7, color=colour[n],
                        label=r"felt: $B/2e_l^T\Gamma e_l$" if felt_label else None)
                felt_label = False
            lo, hi = min(lo, span[0]), max(hi, span[1])
            drawn = True
        first_overlay = True
        for n, (d, a) in (_groups(overlay, model, method)[1].items() if overlay else ()):
            span = _binned_k(ax, d, colour[n], f"{describe(overlay)}" if first_overlay
                             else None, open_=True, marker="s")
            if span is not None:
                first_overlay = False
                lo, hi = min(lo, span[0]), max(hi, span[1])
        first_nl = True
        for n, (d, a) in _nonlinear([summary, overlay], model).items():
            span = _binned_k(ax, d, colour[n], "eq. 1 (nonlinear)" if first_nl else None,
                             marker="x")
            if span is not None:
                first_nl = False
                lo, hi = min(lo, span[0]), max(hi, span[1])
        if not groups or hi == 0:
            continue
        a = next(iter(groups.values()))[1]
        w = np.geomspace(lo, hi, 100)
        law = kinetic_energy(model, a["mass"] * w * w, a["B"], a["eta_s"], a["eta_n"],
                             a["spring_constant"])
        if model == "stokes":
            ax.plot(w, law, "k-", lw=0.8, label=r"$B/2\eta_s$")
        else:
            ax.plot(w, law, "k-", lw=0.8, label=(r"naive: $Bk/2\eta_n\kappa_l$ (K's $\kappa_l$)"
                                                 if stressed else r"$Bk/2\eta_n m\omega^2$"))
        ax.set(xscale="log", yscale="log",
               xlabel=r"$\omega_l = \sqrt{\kappa_l/m}$, K's modes" if stressed
               else r"$\omega_l$", title=f"{model} ({used}, {describe(summary)})")
        ax.legend(ncol=2, frameon=False)
    axes[0].set_ylabel(r"$\mathcal{K}_l$")
    return _finish(plt, fig, drawn, out, "fig1_kinetic_energy")


def _snapshot_groups(summary, method, target):
    """{model: (N, data, attrs)} at the size with snapshots nearest ``target``."""
    found = {}
    for model in MODELS:
        _, groups = _groups(summary, model, method)
        have = [n for n, (d, _) in groups.items() if "snapshot_psi" in d] or \
            [n for n, (d, _) in groups.items() if "snapshot_psi_average" in d]
        if have:
            n = min(have, key=lambda x: (abs(np.log(x / target)), -x))
            found[model] = (n, *groups[n])
    return found


def _slab(ax, d, a, key, slab, vmin, vmax):
    x, psi = d["snapshot_positions"], d[key]
    box = np.asarray(a["snapshot_box"], dtype=np.float64)
    z0 = 0.5 * box[2]
    keep = np.abs(x[:, 2] - z0) < 0.5 * slab
    bbox = ax.get_position()
    width = bbox.width * ax.figure.get_figwidth() * 72.0  # axes width in points
    size = (0.9 * width / box[0]) ** 2  # marker area, points^2: about a sphere of diameter sigma
    sc = ax.scatter(x[keep, 0], x[keep, 1], c=psi[keep], s=size, cmap="coolwarm", vmin=vmin,
                    vmax=vmax, linewidths=0, rasterized=True)
    ax.set(xlim=(0, box[0]), ylim=(0, box[1]), aspect="equal", xticks=[], yticks=[])
    return sc


def fig2(plt, summary, method, out, target=16000, slab=2.0):
    snaps = _snapshot_groups(summary, method, target)
    if not snaps:
        return []
    written = []
    for key, name, title in (("snapshot_psi", "fig2_alignment", "instantaneous"),
                             ("snapshot_psi_average", "fig2_alignment_average", "averaged")):
        panels = {m: s for m, s in snaps.items() if key in s[1]}
        if not panels:
            continue
        values = np.concatenate([s[1][key] for s in panels.values()])
        vmax = float(np.quantile(np.abs(values), 0.99)) or 1.0
        fig, axes = plt.subplots(1, len(panels), figsize=(COLUMN * 0.55 * len(panels) + 0.5,
                                                          COLUMN * 0.6), squeeze=False)
        for ax, (model, (n, d, a)) in zip(axes[0], panels.items()):
            sc = _slab(ax, d, a, key, slab, -vmax, vmax)
            ax.set_title(f"({'ab'[MODELS.index(model)]}) {model}, N = {n}\n"
                         f"mean $\\Psi$ = {np.mean(d[key]):.3f}")
        fig.colorbar(sc, ax=list(axes[0]), shrink=0.85,
                     label=rf"$\Psi_i$ ({title}, slab {slab:g}$\sigma$)")
        written += _save(fig, out, name)
        plt.close(fig)
    fig, axes, colour = _two_panels(plt, summary, method, height=0.7, sharey=True)
    for ax, model in zip(axes, MODELS):
        used, groups = _groups(summary, model, method)
        for n, (d, a) in groups.items():
            if "psi_hist" in d:
                e = d["psi_hist_edges"]
                ax.step(0.5 * (e[:-1] + e[1:]), d["psi_hist"], where="mid", lw=0.7,
                        color=colour[n], label=f"N = {n}")
        ax.set(xlabel=r"instantaneous $\Psi_i$", title=f"{model} ({used})")
        ax.legend(frameon=False, ncol=2)
    axes[0].set_ylabel("probability density")
    fig.tight_layout()
    written += _save(fig, out, "fig2_psi_distribution")
    plt.close(fig)
    return written


def exponent_label(a):
    """'q^(p ± dp), P packings' of a group's low-q fit, or ''."""
    if "sv_exponent_mean" not in a:
        return ""
    sem = a["sv_exponent_sem"]
    err = f" \\pm {sem:.2f}" if np.isfinite(sem) else ""
    return (rf"$q^{{{a['sv_exponent_mean']:.2f}{err}}}$ ({int(a['sv_exponent_packings'])} "
            "pk)")


def _fit_line(ax, a, colour, style=":"):
    if "sv_fit_amplitude" in a and np.isfinite(a["sv_exponent_mean"]):
        q = np.geomspace(a["sv_fit_q_min"], a["sv_fit_q_max"], 20)
        ax.plot(q, a["sv_fit_amplitude"] * q ** a["sv_exponent_mean"], style, lw=0.9,
                color=colour)


def fig3(plt, summary, method, out, overlay=None):
    colour = _overlay_colours(plt, summary, overlay, method)
    fig, axes = plt.subplots(1, 2, figsize=(2 * COLUMN, 0.75 * COLUMN))
    drawn = False
    for ax, model in zip(axes, MODELS):
        used, groups = _groups(summary, model, method)
        q_lo, q_hi = np.inf, 0.0
        for n, (d, a) in groups.items():
            if "sv_mean" not in d:
                continue
            ax.errorbar(d["sv_q"], d["sv_mean"], np.nan_to_num(d["sv_sem"]), fmt="o", ms=2,
                        lw=0.6, color=colour[n], label=f"N = {n}: {exponent_label(a)}")
            _fit_line(ax, a, colour[n])
            q_lo, q_hi = min(q_lo, d["sv_q"].min()), max(q_hi, d["sv_q"].max())
            drawn = True
        extra = []
        if overlay is not None:
            extra += [(n, d, a, "s", describe(overlay))
                      for n, (d, a) in _groups(overlay, model, method)[1].items()]
        extra += [(n, d, a, "x", "eq. 1 (nonlinear)")
                  for n, (d, a) in _nonlinear([summary, overlay], model).items()]
        labelled = set()
        for n, d, a, marker, what in extra:
            if "sv_mean" not in d:
                continue
            ax.errorbar(d["sv_q"], d["sv_mean"], np.nan_to_num(d["sv_sem"]), fmt=marker, ms=2,
                        lw=0.5, color=colour[n], mfc="none" if marker == "s" else None,
                        label=None if what in labelled else what)
            labelled.add(what)
            q_lo, q_hi = min(q_lo, d["sv_q"].min()), max(q_hi, d["sv_q"].max())
        if q_hi == 0 or not groups:
            continue
        n_big = max(n for n, (d, _) in groups.items() if "sv_mean" in d)
        a = groups[n_big][1]
        q = np.geomspace(q_lo, q_hi, 100)
        if model == "stokes":
            ax.plot(q, np.full_like(q, sv_stokes(a["B"], a["mass"], a["eta_s"])), "k-", lw=0.8,
                    label=r"$3B/m\eta_s$")
        elif "c_L_mean" in a:
            ax.plot(q, sv_low_q(q, a["c_L_mean"], a["c_T_mean"], a["B"], a["mass"], a["eta_n"],
                                a["spring_constant"]), "k--", lw=0.8,
                    label=rf"$q^{{-2}}$ law ($c_L$, $c_T$ of N = {n_big})")
        ax.set(xscale="log", yscale="log", xlabel=r"$q\sigma$",
               title=f"{model} ({used}, {describe(summary)}); dotted: low-q fits")
        ax.legend(frameon=False, ncol=2)
    axes[0].set_ylabel(r"$S_v(q)$")
    return _finish(plt, fig, drawn, out, "fig3_structure_factor")


def fig3_collapse(plt, summary, out, overlay=None):
    if not summary["collapse"]:
        return []
    fig, ax = plt.subplots(figsize=(COLUMN, 0.7 * COLUMN))
    for s in (summary, overlay):
        if s is None:
            continue
        for (model, method), t in sorted(s["collapse"].items()):
            n = t["N"].astype(float)
            for tag, fmt, label in (("ratio", "o", "sampled"), ("expected_ratio", "s", "exact")):
                if tag in t:
                    ax.errorbar(n * (1.04 if tag == "ratio" else 1 / 1.04), t[tag],
                                np.nan_to_num(t[f"{tag}_sem"]), fmt=fmt, ms=2.5, lw=0.7,
                                label=f"{model} {method}, {label}, {describe(s)}",
                                mfc="none" if fmt == "s" else None)
    ax.axhline(1.0, color="k", lw=0.6)
    ax.axhspan(0.97, 1.03, color="0.9", zorder=0, label=r"$\pm 3\%$")
    ax.set(xscale="log", xlabel="N", ylabel=r"$S_v(q_1) q_1^2$ / low-$q$ law")
    ax.legend(frameon=False)
    fig.tight_layout()
    written = _save(fig, out, "fig3_collapse")
    plt.close(fig)
    return written


def psi_label(fit):
    """'Psi_inf = x ± e' of a finite-size fit."""
    return (rf"$\Psi_\infty$ = {fit['psi_inf']:.3f} $\pm$ {fit['psi_inf_err']:.3f}"
            if np.isfinite(fit["psi_inf_err"]) else rf"$\Psi_\infty$ = {fit['psi_inf']:.3f}")


def fig4_psi(plt, summary, method, out, overlay=None):
    """Psi(N) against N^(-1/3) with the fit Psi_inf + a N^(-1/3), per model."""
    fig, axes = plt.subplots(1, 2, figsize=(2 * COLUMN, 0.7 * COLUMN))
    drawn = False
    for ax, model in zip(axes, MODELS):
        series = [(summary, _groups(summary, model, method), "o", describe(summary))]
        if overlay is not None:
            series.append((overlay, _groups(overlay, model, method), "s", describe(overlay)))
        nl = _nonlinear([summary, overlay], model)
        if nl:
            series.append((None, ("nonlinear", nl), "x", "eq. 1 (nonlinear)"))
        for k, (_, (used, groups), marker, what) in enumerate(series):
            rows = [(n, a["psi_mean"], a.get("psi_sem", np.nan)) for n, (_, a) in groups.items()
                    if "psi_mean" in a]
            if not rows:
                continue
            n, psi, sem = (np.array(c, dtype=float) for c in zip(*rows))
            x = n ** (-1.0 / 3.0)
            fit = psi_finite_size_fit(n, psi, sem)
            label = f"{what} ({used})" + (f": {psi_label(fit)}" if fit else "")
            line = ax.errorbar(x, psi, np.nan_to_num(sem), fmt=marker, ms=3, lw=0.7,
                               mfc="none" if marker == "s" else None, label=label,
                               color=f"C{k}")
            if fit is not None:
                xs = np.linspace(0, x.max() * 1.05, 50)
                ax.plot(xs, fit["psi_inf"] + fit["a"] * xs, "--", lw=0.7,
                        color=line[0].get_color())
            drawn = True
        ax.set(xlabel=r"$N^{-1/3}$", ylabel=r"$\Psi$", xlim=(0, None),
               title=rf"{model}: $\Psi(N) = \Psi_\infty + a N^{{-1/3}}$")
        ax.legend(frameon=False)
    written = _finish(plt, fig, drawn, out, "fig4_psi_finite_size")
    plt.close(fig)
    return written


def main(argv=None):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", help="one summary file, or result files (globs)")
    parser.add_argument("--out", default=".", help="folder for the figures")
    parser.add_argument("--method", choices=("md", "exact"), help="default: exact, else md")
    parser.add_argument("--snapshot-n", type=int, default=16000,
                        help="Fig. 2 at the size with snapshots nearest this N (default 16000)")
    parser.add_argument("--slab", type=float, default=2.0,
                        help="thickness of Fig. 2's slab, sigma (default 2)")
    parser.add_argument("--bins", type=int, default=30, help="frequency bins for K_l")
    parser.add_argument("--overlay", metavar="SUMMARY",
                        help="a second summary (e.g. the paper's model on the same packings) "
                             "drawn on the same panels in open markers")
    args = parser.parse_args(argv)
    paths = expand(args.files)
    try:
        if len(paths) == 1 and is_summary(paths[0]):
            summary = read_summary(paths[0])
        else:
            summary = summarise(paths, args.bins)
        overlay = read_summary(args.overlay) if args.overlay else None
    except MissingGenerationError as exc:
        print(f"paper_figures: {exc}", file=sys.stderr)
        return 2
    except (AggregateError, OSError) as exc:
        print(f"paper_figures: {exc}", file=sys.stderr)
        return 1
    if not summary["groups"]:
        print("paper_figures: no results", file=sys.stderr)
        return 1
    os.makedirs(args.out, exist_ok=True)
    plt.rcParams.update(STYLE)
    written = fig1(plt, summary, args.method, args.out, overlay)
    written += fig2(plt, summary, args.method, args.out, args.snapshot_n, args.slab)
    written += fig3(plt, summary, args.method, args.out, overlay)
    written += fig3_collapse(plt, summary, args.out, overlay)
    written += fig4_psi(plt, summary, args.method, args.out, overlay)
    for line in collapse_lines(summary):
        print(line)
    for path in written:
        print(f"wrote {path}")
    return 0 if written else 1


if __name__ == "__main__":
    sys.exit(main())

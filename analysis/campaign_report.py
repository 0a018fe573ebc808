#!/usr/bin/env python3
"""A campaign's report in Markdown: the collapse table, Psi per N, time per stage.

    python analysis/campaign_report.py summary.h5 [--times times.tsv] [-o report.md]

From a summary (``aggregate.py``) and the result files it names:

- the collapse check: S_v q^2 at the lowest shell over the no-fit low-q law
  of the normal model, sampled and exact, per N, with standard errors over
  packings, and whether each is within 3 % of 1; the law uses the unstressed
  network's sound speeds of /elastic, and, when /elastic has them, a last
  column gives the ratio over the law with the stressed K's sound speeds;
- the mean instantaneous Psi per N and model, and the fraction of contacts
  open at a sample (the linear model's own check);
- the seconds per stage summed over each size's packings, read from the
  files (FIRE minimisation, the eigensolve, exact sampling with its set-up and expected
  values), and the jobs' wall time from ``--times`` (tab-separated N, seed,
  seconds as ``jobs/mini/campaign.sh`` writes them; a row ``all`` is the
  whole campaign's wall time): the rest of a job's time is start-up, the
  moduli, reading and writing;
- the Hessian model of the summary (the paper's unstressed H or the stressed
  K); for a stressed summary, K_l on K's modes against the law with the damping
  each mode feels, B / (2 e_l^T Gamma e_l), against the paper's law with K's
  eigenvalues, B k / (2 eta_n kappa_l), and against the exact expected value;
- the low-q exponent of S_v per N: a power law fitted per packing over the
  lowest shells (``aggregate.py --fit-shells``), mean and standard error over
  packings, with the number of packings;
- the finite-size fit Psi(N) = Psi_inf + a N^(-1/3), weighted by the standard
  errors over packings, with its errors and chi^2.

``--overlay SUMMARY`` adds a second summary (the other Hessian model, same
packings) as columns beside this one's: its exponents and Psi, and its
Psi_inf. Nonlinear runs (``/results/<model>/nonlinear``) in either summary
add their Psi and its fit.

Needs h5py and numpy only.
"""

import argparse
import json
import math
import os
import sys

import h5py
import numpy as np

from granmpi.io.schema import MissingGenerationError, check_links, result_groups
from granmpi.post import AggregateError, psi_fits, read_summary
from granmpi.theory import sv_stokes

TOLERANCE = 0.03


def _fmt(mean, sem, digits=4):
    if mean is None or not np.isfinite(mean):
        return "-"
    return f"{mean:.{digits}f} ± {sem:.{digits}f}" if np.isfinite(sem) else f"{mean:.{digits}f}"


def _stressed_tag(t):
    """The collapse table's ratio over the stressed law to show (exact if there), or None."""
    return next((tag for tag in ("expected_stressed_ratio", "stressed_ratio") if tag in t), None)


def collapse_table(summary):
    lines = []
    for (model, method), t in sorted(summary["collapse"].items()):
        stressed = _stressed_tag(t)
        lines += [f"S_v q^2 at |n|^2 = 1 over B k / (m^2 eta_n) (1/c_L^2 + 2/c_T^2), "
                  f"{model} model, {method} samples; ± one standard error over packings.", "",
                  "| N | q_1 sigma | packings | samples | sampled ratio ± sem over packings "
                  "| its sampling error | within 3 % | exact ratio | within 3 % | "
                  "(sampled - exact) / error |"
                  + ((" exact ratio, stressed law |" if stressed.startswith("expected")
                      else " sampled ratio, stressed law |") if stressed else ""),
                  "|---:|---:|---:|---:|---:|---:|---|---:|---|---:|"
                  + ("---:|" if stressed else "")]
        for i, n in enumerate(t["N"]):
            samples = summary["groups"][(model, method, int(n))][1]["n_samples"]
            cells = []
            err = t["ratio_err"][i] if "ratio_err" in t else math.nan
            for tag in ("ratio", "expected_ratio"):
                if tag in t and np.isfinite(t[tag][i]):
                    m, s = t[tag][i], t[f"{tag}_sem"][i]
                    cells += [_fmt(m, s)] + ([f"{err:.4f}" if np.isfinite(err) else "-"]
                                             if tag == "ratio" else [])
                    cells += ["yes" if abs(m - 1) <= TOLERANCE else f"no ({100 * (m - 1):+.1f} %)"]
                else:
                    cells += ["-", "-"] + (["-"] if tag == "ratio" else [])
            # the pull against the larger of the two error estimates
            scale = np.nanmax([t["ratio_sem"][i], err]) if "ratio" in t else math.nan
            if "expected_ratio" in t and np.isfinite(t["ratio"][i]) and scale > 0:
                cells.append(f"{(t['ratio'][i] - t['expected_ratio'][i]) / scale:+.1f}")
            else:
                cells.append("-")
            if stressed:
                cells.append(_fmt(t[stressed][i], t[f"{stressed}_sem"][i]))
            lines.append(f"| {int(n)} | {t['q'][i]:.4f} | {int(t['n_packings'][i])} | "
                         f"{samples} | " + " | ".join(cells) + " |")
        lines.append("")
        if stressed:
            lines += ["The ratios before the last column are over the law with the sound "
                      "speeds c_L, c_T of the unstressed network H (/elastic's moduli): the "
                      "damping the plane waves feel is the normal dashpots' (eta_n / k) H. "
                      "The last column is over the same law with the stressed K's own sound "
                      "speeds (c_L_stressed, c_T_stressed of /elastic, from K's wave tensor), "
                      "the long-wavelength limit of the stressed dynamics.", ""]
        fit = finite_q_fit(t)
        if fit is not None:
            a, da, chi2, dof = fit
            # a chi^2 far above its degrees of freedom: the form does not describe the data
            verdict = ("the departure from the low-q law at the lowest shell is the leading "
                       "finite-q correction, and vanishes as q_1 = 2 pi / L -> 0."
                       if chi2 <= 3 * max(dof, 1) else
                       "the form does not describe the departure (chi^2 far above its degrees "
                       "of freedom): it is not a finite-q correction to this law.")
            lines += [f"Weighted least-squares fit of the exact ratio to 1 + a q_1^2 over the "
                      f"{dof + 1} sizes: a = {a:.4f} ± {da:.4f} sigma^2 (chi^2 = {chi2:.1f} for "
                      f"{dof} degrees of freedom): " + verdict, ""]
    return lines


def finite_q_fit(t):
    """(a, its error, chi^2, dof) of expected_ratio - 1 = a q^2, weighted by 1/sem^2."""
    if "expected_ratio" not in t:
        return None
    y, s, q = t["expected_ratio"] - 1.0, t["expected_ratio_sem"], t["q"]
    ok = np.isfinite(y) & np.isfinite(s) & (s > 0)
    if ok.sum() < 2:
        return None
    x, y, w = q[ok] ** 2, y[ok], 1.0 / s[ok] ** 2
    a = np.sum(w * x * y) / np.sum(w * x * x)
    da = 1.0 / np.sqrt(np.sum(w * x * x))
    chi2 = float(np.sum(w * (y - a * x) ** 2))
    return float(a), float(da), chi2, int(ok.sum() - 1)


def describe(summary):
    """The summary's Hessian model in words."""
    return ("stressed K (prestress kept)" if summary.get("hessian_model") == "stressed"
            else "unstressed H (the paper's)")


def _nonlinear_groups(summaries):
    """{(model, N): (data, attrs)} of nonlinear runs in any of the summaries."""
    out = {}
    for s in summaries:
        for (model, me, n), v in (s["groups"].items() if s else ()):
            if me == "nonlinear":
                out.setdefault((model, n), v)
    return out


def psi_table(summary, method, overlay=None):
    sizes = sorted({n for (_, me, n) in summary["groups"] if me == method})
    nonlinear = _nonlinear_groups([summary, overlay])
    head = ["N", "packings", "Psi, Stokes", "Psi, normal", "contacts open at a sample, normal"]
    if overlay is not None:
        head += [f"Psi, normal, {describe(overlay)}"]
    if any(model == "normal" for model, _ in nonlinear):
        head += ["Psi, normal, eq. 1 (nonlinear)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---:|" * len(head)]
    for n in sizes:
        row = [str(n)]
        s = summary["groups"].get(("stokes", method, n))
        no = summary["groups"].get(("normal", method, n))
        row.append(str((no or s)[1]["n_packings"]))
        for g in (s, no):
            row.append(_fmt(g[1].get("psi_mean"), g[1].get("psi_sem", np.nan)) if g else "-")
        row.append(_fmt(no[1].get("contacts_open_fraction_mean_mean"),
                        no[1].get("contacts_open_fraction_mean_sem", np.nan), 3) if no else "-")
        extra = ([overlay["groups"].get(("normal", method, n))] if overlay is not None else [])
        if "Psi, normal, eq. 1 (nonlinear)" in head:
            extra.append(nonlinear.get(("normal", n)))
        for g in extra:
            row.append(_fmt(g[1].get("psi_mean"), g[1].get("psi_sem", np.nan)) if g else "-")
        lines.append("| " + " | ".join(row) + " |")
    return lines


def psi_fit_lines(summary, method, overlay=None):
    """The fits Psi(N) = Psi_inf + a N^(-1/3) of this summary, the overlay and eq. 1."""
    lines = []
    sources = [(summary, method, describe(summary))]
    if overlay is not None:
        sources.append((overlay, method, describe(overlay)))
    sources += [(s, "nonlinear", "eq. 1 (nonlinear)") for s in (summary, overlay) if s]
    seen = set()
    for s, me, what in sources:
        for (model, _), fit in psi_fits(s, me).items():
            if (what, model) in seen:
                continue
            seen.add((what, model))
            chi = (f", chi^2 = {fit['chi2']:.1f} for {fit['dof']} degrees of freedom"
                   if fit["weighted"] else ", unweighted (a size with one packing)")
            lines.append(f"- {model}, {what}: "
                         f"Psi_inf = {_fmt(fit['psi_inf'], fit['psi_inf_err'])}, "
                         f"a = {_fmt(fit['a'], fit['a_err'])} over {fit['n_sizes']} sizes "
                         f"(N = {_sizes(s, model, me)}){chi}")
    if lines:
        lines = ["Weighted least-squares fit of Psi(N) = Psi_inf + a N^(-1/3) (weights: one "
                 "over the squared standard error over packings; errors from the fit's "
                 "covariance):", ""] + lines
    return lines


def _sizes(summary, model, method):
    ns = sorted(n for (mo, me, n), (_, a) in summary["groups"].items()
                if mo == model and me == method and "psi_mean" in a)
    return f"{ns[0]} to {ns[-1]}" if ns else "-"


def exponent_table(summary, method, overlay=None):
    """The low-q exponent of S_v per N and model: fit per packing, mean ± sem over packings."""
    keys = sorted({(model, n) for (model, me, n), (_, a) in summary["groups"].items()
                   if me == method and "sv_exponent_mean" in a}, key=lambda k: (k[0] != "normal",
                                                                                k[0], k[1]))
    if not keys:
        return []
    head = ["model", "N", "packings fitted", "shells", "q range sigma^-1",
            f"exponent p, {describe(summary)}"]
    if overlay is not None:
        head += [f"exponent p, {describe(overlay)}", "packings"]
    lines = ["S_v = A q^p fitted per packing (least squares in log-log) over its lowest exact "
             "shells; p is the mean over the packings ± its standard error over them. "
             "The low-q law of the paper is p = -2 (normal model) and p = 0 (Stokes).", "",
             "| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for model, n in keys:
        a = summary["groups"][(model, method, n)][1]
        row = [model, str(n), str(int(a["sv_exponent_packings"])), str(int(a["sv_fit_shells"])),
               f"{a['sv_fit_q_min']:.3f} to {a['sv_fit_q_max']:.3f}",
               _fmt(a["sv_exponent_mean"], a["sv_exponent_sem"], 3)]
        if overlay is not None:
            g = overlay["groups"].get((model, method, n))
            if g and "sv_exponent_mean" in g[1]:
                row += [_fmt(g[1]["sv_exponent_mean"], g[1]["sv_exponent_sem"], 3),
                        str(int(g[1]["sv_exponent_packings"]))]
            else:
                row += ["-", "-"]
        lines.append("| " + " | ".join(row) + " |")
    return lines


def felt_table(summary, method):
    """Stressed summaries: K_l over the felt law, the naive law and the exact value, per N.

    Every (packing, mode) ratio pooled, mean ± std / sqrt(count) (as theory_table).
    """
    sizes = sorted({n for (_, me, n) in summary["groups"] if me == method})
    rows = []
    for n in sizes:
        for model in MODELS:
            g = summary["groups"].get((model, method, n))
            ratios = {"felt": [], "naive": [], "expected": []}
            for path in (g[1]["files"].split("\n") if g else []):
                if not os.path.exists(path):
                    continue
                with h5py.File(path, "r") as f:
                    r = f[f"results/{model}/{method}"]
                    if "kinetic_energy_felt" not in r:
                        continue
                    k = r["kinetic_energy"][()]
                    for key in ratios:
                        ratios[key].append(k / r[f"kinetic_energy_{key}"][()])
            if not ratios["felt"]:
                continue
            cells = []
            for key in ("felt", "naive", "expected"):
                v = np.concatenate(ratios[key])
                v = v[np.isfinite(v)]
                cells.append(_fmt(float(v.mean()), float(v.std(ddof=1) / np.sqrt(len(v))))
                             if len(v) > 1 else "-")
            rows.append(f"| {n} | {model} | " + " | ".join(cells)
                        + f" | {len(ratios['felt'][0])} |")
    if not rows:
        return []
    return ["K_l on K's modes: over the law with the damping each mode feels, "
            "B / (2 e_l^T Gamma e_l); over the paper's law with K's eigenvalues, "
            "B k / (2 eta_n kappa_l) (Stokes: B / (2 eta_s)); over the exact expected value. "
            "Every (packing, mode) ratio pooled; ± the standard error of the pooled mean.", "",
            "| N | model | K_l / felt law | K_l / naive law | K_l / exact | modes per packing |",
            "|---:|---|---:|---:|---:|---:|"] + rows


def _theory_ratio(mean, sem, theory):
    """Mean over the finite entries of mean / theory, and its error from the entries' sems."""
    ok = np.isfinite(mean) & np.isfinite(theory) & (theory > 0)
    if not ok.any():
        return math.nan, math.nan
    r, e = mean[ok] / theory[ok], np.nan_to_num(sem[ok]) / theory[ok]
    return float(r.mean()), float(np.sqrt(np.sum(e * e)) / ok.sum())


MODELS = ("stokes", "normal")


def theory_table(summary, method):
    """K_l over its exact per-mode value and S_v over 3 B / (m eta_s), per N and model.

    Read from the group's files: every (packing, mode) value of K_l / K_l^exact
    pooled, mean and std / sqrt(count) (the modes of a packing are independent
    in the exact sampler: its covariance is diagonal in the eigenbasis); the
    Stokes S_v over every q of every packing alike.
    """
    sizes = sorted({n for (_, me, n) in summary["groups"] if me == method})
    normal = ("K_l / exact, normal" if summary.get("hessian_model") == "stressed"
              else "K_l / (B k / 2 eta_n lambda_l), normal")
    lines = ["| N | K_l / (B / 2 eta_s), Stokes | S_v / (3 B / m eta_s), Stokes | "
             f"{normal} | modes per packing |",
             "|---:|---:|---:|---:|---:|"]
    for n in sizes:
        row, modes = [str(n)], "-"
        for model, key in (("stokes", "k"), ("stokes", "sv"), ("normal", "k")):
            g = summary["groups"].get((model, method, n))
            values = []
            for path in (g[1]["files"].split("\n") if g else []):
                with h5py.File(path, "r") as f:
                    check_links(f, path)
                    r = f[f"results/{model}/{method}"]
                    if key == "k" and "kinetic_energy_expected" in r:
                        values.append(r["kinetic_energy"][()] / r["kinetic_energy_expected"][()])
                        modes = str(len(values[-1]))
                    elif key == "sv" and "sv" in r:
                        a = r.attrs
                        values.append(r["sv"][()] / sv_stokes(a["B"], a["mass"], a["eta_s"]))
            if values:
                v = np.concatenate(values)
                row.append(_fmt(float(v.mean()), float(v.std(ddof=1) / np.sqrt(len(v)))))
            else:
                row.append("-")
        lines.append("| " + " | ".join(row + [modes]) + " |")
    return lines


def stage_seconds(paths):
    """{N: dict(packing, modes, exact, files)} summed over the files of each size."""
    out = {}
    for path in paths:
        with h5py.File(path, "r") as f:
            check_links(f, path)
            n = int(f["packing"].attrs["n_initial"])
            row = out.setdefault(n, dict(packing=0.0, modes=0.0, exact=0.0, files=0))
            row["files"] += 1
            row["packing"] += float(f["packing"].attrs.get("minimization_seconds", 0.0))
            if "modes" in f:
                row["modes"] += float(json.loads(f["modes"].attrs["settings"]).get("seconds", 0))
            for _, _, g in result_groups(f, ("exact",)):
                row["exact"] += float(g.attrs["wall_seconds"]) + float(
                    g.attrs.get("expected_seconds", 0.0)) + float(
                    g.attrs.get("setup_seconds", 0.0))
    return out


def read_times(path):
    """({N: [wall, cpu] summed over its jobs}, campaign wall seconds or None).

    Rows: N, seed, wall seconds, ranks[, CPU seconds (user + sys)]; ``all`` rows
    (the whole campaign's wall time) are summed over resumed parts.
    """
    per_n, total = {}, None
    with open(path) as f:
        for line in f:
            parts = line.rstrip("\n").split("\t")
            if len(parts) < 3:
                continue
            if parts[0] == "all":
                total = (total or 0.0) + float(parts[2])
                continue
            row = per_n.setdefault(int(parts[0]), [0.0, 0.0])
            row[0] += float(parts[2])
            row[1] += float(parts[4]) if len(parts) > 4 else math.nan
    return per_n, total


def time_table(paths, times):
    stages = stage_seconds(paths)
    per_job, total = read_times(times) if times else ({}, None)
    lines = ["| N | packings | packing (FIRE) [s] | modes [s] | exact sampling [s] | jobs' "
             "wall time [s] | rest: start-up, moduli, I/O [s] | jobs' CPU time [s] |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|"]
    sums = np.zeros(6)
    for n in sorted(stages):
        r = stages[n]
        wall, cpu = per_job.get(n, (math.nan, math.nan))
        rest = wall - r["packing"] - r["modes"] - r["exact"]
        row = [r["packing"], r["modes"], r["exact"], wall, rest, cpu]
        sums += np.nan_to_num(row)
        lines.append(f"| {n} | {r['files']} | " + " | ".join(f"{x:.1f}" for x in row) + " |")
    lines.append(f"| all | {sum(r['files'] for r in stages.values())} | "
                 + " | ".join(f"{x:.1f}" for x in sums) + " |")
    if total is not None:
        lines += ["", f"Wall-clock time of all jobs, two at a time on the 2 cores: "
                      f"{total:.0f} s = {total / 60:.1f} min."]
        if sums[5] > 0:
            lines += ["", f"CPU time of all jobs: {sums[5]:.0f} s, i.e. {sums[5] / 120:.1f} min "
                          "of wall-clock time on 2 otherwise idle cores."]
    return lines


def report(summary, times=None, method="exact", overlay=None):
    paths = [p for p in summary["files"] if os.path.exists(p)]
    lines = [f"Hessian model: {describe(summary)}"
             + (f"; overlaid: {describe(overlay)}" if overlay is not None else "") + ".", ""]
    if summary.get("hessian_model") == "stressed":
        also = any(_stressed_tag(t) for t in summary["collapse"].values())
        lines += ["(The low-q law of the collapse uses the sound speeds of /elastic, the "
                  "unstressed network's moduli"
                  + ("; the table's last column uses the stressed K's sound speeds.)" if also
                     else ".)"), ""]
    lines += ["## Collapse of S_v(q) at the lowest shell", ""] + collapse_table(summary)
    felt = felt_table(summary, method)
    if felt:
        lines += ["## K_l against the felt and the naive laws, per N", ""] + felt + [""]
    lines += ["## K_l and S_v against the theory, per N", "",
              "Every stored mode of every packing pooled (K_l against its exact value B / "
              "(2 gamma_l)), and every q of S_v; ± the standard error of the pooled mean.", ""]
    lines += theory_table(summary, method)
    exponents = exponent_table(summary, method, overlay)
    if exponents:
        lines += ["", "## Low-q exponent of S_v(q), per N", ""] + exponents
    lines += ["", "## Psi per N", ""] + psi_table(summary, method, overlay)
    fits = psi_fit_lines(summary, method, overlay)
    if fits:
        lines += [""] + fits
    lines += ["", "## Time per stage", ""] + time_table(paths, times)
    return "\n".join(lines) + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("summary", help="a summary file from aggregate.py")
    parser.add_argument("--times", help="job wall times (N, seed, seconds; tab-separated)")
    parser.add_argument("--method", default="exact", choices=("exact", "md"))
    parser.add_argument("-o", "--output", help="write the report here (default: print it)")
    parser.add_argument("--overlay", metavar="SUMMARY",
                        help="a second summary (the other Hessian model, same packings) "
                             "reported beside this one")
    args = parser.parse_args(argv)
    try:
        summary = read_summary(args.summary)
        overlay = read_summary(args.overlay) if args.overlay else None
    except (AggregateError, OSError) as exc:
        print(f"campaign_report: {exc}", file=sys.stderr)
        return 1
    try:
        text = report(summary, args.times, args.method, overlay)
    except MissingGenerationError as exc:
        print(f"campaign_report: {exc}", file=sys.stderr)
        return 2
    if args.output:
        tmp = f"{args.output}.tmp-{os.getpid()}"
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, args.output)
        print(f"wrote {args.output}")
    else:
        print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""Average granmpi result files over packings, per size, into one summary file.

    python analysis/aggregate.py results/*.h5 -o summary.h5 [--bins 30]

Files of any mix of sizes, damping models and methods are grouped by (N,
model, method), N being the packing's nominal size (``n_initial``, before
rattler removal), model one of ``/results/<model>/`` and method ``md`` or
``exact``. Within a group every file is one independent packing (with its
own noise); every quantity is first reduced per file, then averaged over
the files with its standard error (std / sqrt(packings)):

- S_v(q) on each file's own q grid, matched across the group's files by exact
  shell (the integer |n|^2 of ``q = 2 pi n / L``) and, above the shells, by
  bin (``round(q L / 2 pi - 1/2)``, bins of width 2 pi / L): no common grid
  across sizes is needed;
- K_l in logarithmic frequency bins (omega_l = sqrt(lambda_l / m)) over the
  group's range; beside it every mode of the group's first file, for Fig. 1;
- the mean instantaneous Psi (``psi_mean``: the particle average of eq. 16 at
  a sample, averaged over samples) and the histogram of the instantaneous
  Psi_i summed over the group (``psi_hist``);
- energies, moduli and sound speeds (``/elastic``);
- the theory on the same grids: Stokes K_l = B / (2 eta_s) and S_v = 3 B / (m
  eta_s); normal K_l = B k / (2 eta_n m omega^2) and the low-q law S_v = B k /
  (m^2 eta_n q^2) (1/c_L^2 + 2/c_T^2) from the group's mean sound speeds;
- the collapse check of the normal model: per packing, S_v at the lowest
  shell |n|^2 = 1 over the no-fit low-q law of that packing's own c_L, c_T,
  then its mean and standard error over packings (and the same for the exact
  expected S_v where the exact sampler stored it), printed and stored in
  ``/collapse/<model>/<method>``.

- the low-q exponent of S_v: per packing a least-squares power law S_v = A q^p
  over its lowest ``--fit-shells`` exact shells (|n|^2 = 1, 2, ...; default 4,
  q_1 to 2 q_1), then the mean of p and its standard error over packings
  (``sv_exponent_mean``, ``sv_exponent_sem``, ``sv_exponent_packings``);
- for the stressed sampler (``hessian_model = "stressed"``) also the per-mode
  laws on K's modes binned as K_l: the law with the damping the mode feels
  (``k_felt``, B / (2 e^T Gamma e)) and the paper's law with K's eigenvalues
  (``k_naive``).

The Hessian model (``hessian_model`` of the linear runs, ``md`` and
``exact``: ``unstressed``, the paper's H, or ``stressed``, K with the
prestress kept) is one per summary, stored as the root attribute
``hessian_model``: files of both are refused, naming one of each; aggregate
them apart and overlay the two summaries (``paper_figures.py --overlay``,
``campaign_report.py --overlay``). Nonlinear runs (``/results/<model>/
nonlinear``, eq. 1, no Hessian model) join either summary as the method
``nonlinear``. ``psi_finite_size_fit`` fits Psi(N) = Psi_inf + a N^(-1/3)
over a summary's sizes, ``fit_power_law`` one packing's S_v.

Files that do not belong together are refused, by name: another schema or
schema version, a file without results, a truncated file, and files of one
damping model whose physics (B, eta_s, eta_n, eta_t, phi, m, k) differ (the
figures draw every size against one theory). A file that lacks a group the
others have is named on stderr and left out of that group only.

The summary's layout is ``docs/schema.md`` ("Summary files"). Needs h5py and
numpy only (no MPI); ``read_summary`` gives back what ``summarise`` returns.
"""

import argparse
import glob
import json
import math
import os
import sys
import warnings
from datetime import datetime, timezone

import h5py
import numpy as np

from granmpi.schema import (SCHEMA, SCHEMA_VERSION as VERSION, MissingGenerationError,  # noqa: F401
                            check_links, schema_version)

SUMMARY_SCHEMA, SUMMARY_VERSION = "granmpi-summary", 2  # 2 read without hessian_model: unstressed
# physics that must agree between the files of one damping model
PHYSICS = ("B", "eta_s", "eta_n", "eta_t", "mass", "spring_constant")


class AggregateError(ValueError):
    """Files that cannot be aggregated; the message names them."""


# ------------------------------------------------------------------ reading

def _read_file(path):
    """[run dict] of one result file, one per (model, method)."""
    try:
        f = h5py.File(path, "r")
    except FileNotFoundError:
        raise AggregateError(f"{path}: no such file") from None
    except OSError as exc:
        raise AggregateError(f"{path}: not a readable HDF5 file (truncated?): {exc}") from None
    runs = []
    with f:
        if f.attrs.get("schema") != SCHEMA:
            raise AggregateError(f"{path}: not a granmpi result file (schema "
                                 f"{f.attrs.get('schema')!r})")
        version = schema_version(f)
        if version != VERSION:
            raise AggregateError(f"{path}: granmpi schema version {version}, this script "
                                 f"reads version {VERSION}; aggregate the versions apart")
        check_links(f, path)  # MissingGenerationError: a copy without its generation files
        if "checkpoint" in f:
            raise AggregateError(f"{path}: a checkpoint of an unfinished run, not a result "
                                 "file: finish the run (--resume) or leave the file out")
        if "packing" not in f:
            raise AggregateError(f"{path}: no /packing group")
        pa = f["packing"].attrs
        box = f["packing/box"][()]
        n_total = len(f["packing/positions"])
        elastic = dict(f["elastic"].attrs) if "elastic" in f else {}
        if "results" not in f or not len(f["results"]):
            raise AggregateError(f"{path}: a packing file without results (run granmpi "
                                 "sample or md on it first)")
        for model, group in f["results"].items():
            for method, g in group.items():
                try:
                    data = {k: g[k][()] for k in g if isinstance(g[k], h5py.Dataset)}
                except OSError as exc:
                    raise AggregateError(f"{path}: /results/{model}/{method} is unreadable "
                                         f"(truncated?): {exc}") from None
                attrs = {k: (v.decode() if isinstance(v, bytes) else v)
                         for k, v in g.attrs.items()}
                runs.append(dict(path=path, model=model, method=method, data=data, attrs=attrs,
                                 hessian_model=str(attrs.get("hessian_model", "unstressed")),
                                 N=int(pa.get("n_initial", n_total)), n=n_total,
                                 phi=float(pa.get("phi", math.nan)), box=box,
                                 mass=float(pa.get("mass", 1.0)),
                                 k=float(pa.get("spring_constant", 1.0)), elastic=elastic))
    return runs


def collect(paths):
    """{(model, method, N): [run]} over ``paths``; AggregateError names any misfit."""
    if not paths:
        raise AggregateError("no result files given")
    runs = [r for path in paths for r in _read_file(path)]
    hessian_model(runs)
    _check_physics(runs)
    groups = {}
    for r in runs:
        groups.setdefault((r["model"], r["method"], r["N"]), []).append(r)
    for (model, method, n), members in groups.items():
        ref = members[0]
        for r in members[1:]:
            if not np.allclose(r["box"], ref["box"], rtol=1e-9):
                raise AggregateError(f"N = {n}: {r['path']} and {ref['path']} have different "
                                     f"boxes ({r['box']} and {ref['box']})")
    _report_missing(groups, paths)
    return groups


LINEAR = ("md", "exact")  # the methods of a linear model, with a Hessian model


def hessian_model(runs):
    """The one Hessian model of the linear runs (``unstressed`` if there are none).

    AggregateError names a file of each when they mix: the paper's model and the
    stressed limit go into two summaries, overlaid by the figures and the report.
    """
    first = {}
    for r in runs:
        if r["method"] in LINEAR:
            first.setdefault(r["hessian_model"], r)
    if len(first) > 1:
        (ha, ra), (hb, rb) = sorted(first.items())[:2]
        raise AggregateError(
            f"{ra['path']} (/results/{ra['model']}/{ra['method']}) has hessian_model = {ha!r} "
            f"but {rb['path']} (/results/{rb['model']}/{rb['method']}) has {hb!r}: the paper's "
            "model and the stressed limit do not mix in one summary; aggregate them apart "
            "and overlay the two summaries (paper_figures.py --overlay, campaign_report.py "
            "--overlay)")
    return next(iter(first), "unstressed")


def _physics(run):
    """The parameters that must agree between the files of one damping model."""
    a = run["attrs"]
    out = {key: float(a.get(key, math.nan)) for key in ("B", "eta_s", "eta_n", "eta_t")}
    if run["model"] != "tangential":
        del out["eta_t"]  # unused by the other models
    out.update(mass=run["mass"], spring_constant=run["k"], phi=run["phi"])
    return out


def _check_physics(runs):
    first = {}
    for r in runs:
        ref = first.setdefault(r["model"], r)
        a, b = _physics(ref), _physics(r)
        for key in a:
            if not (a[key] == b[key] or math.isclose(a[key], b[key], rel_tol=1e-12)
                    or (math.isnan(a[key]) and math.isnan(b[key]))):
                raise AggregateError(
                    f"{r['model']}: {r['path']} has {key} = {b[key]!r} but {ref['path']} has "
                    f"{key} = {a[key]!r}; files of different {key} do not belong in one "
                    "summary (aggregate them apart)")


def _report_missing(groups, paths):
    by_n = {}
    for (model, method, n), members in groups.items():
        by_n.setdefault(n, {})[(model, method)] = {r["path"] for r in members}
    for n, found in sorted(by_n.items()):
        files = set().union(*found.values())
        for (model, method), have in sorted(found.items()):
            for path in sorted(files - have):
                print(f"aggregate: note: {path} (N = {n}) has no /results/{model}/{method}; "
                      f"left out of that group", file=sys.stderr)


# ------------------------------------------------------------------ reducing

def _mean_sem(values):
    """Mean, standard error and count over axis 0, ignoring nan (nan where empty)."""
    values = np.asarray(values, dtype=np.float64)
    n = np.sum(np.isfinite(values), axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(values, axis=0)
        std = np.nanstd(values, axis=0, ddof=1) if values.shape[0] > 1 else np.full_like(
            mean, np.nan)
    return mean, std / np.sqrt(np.maximum(n, 1)), n


def sv_keys(q, exact, box):
    """Per S_v group: (kind, index): ('shell', |n|^2) or ('bin', round(q L / 2 pi - 1/2))."""
    step = 2.0 * np.pi / float(np.min(box))
    x = np.asarray(q, dtype=np.float64) / step
    return [("shell", int(round(v * v))) if e else ("bin", int(round(v - 0.5)))
            for v, e in zip(x, np.asarray(exact, dtype=bool))]


def reduce_sv(runs):
    """S_v matched by shell and bin across the runs' own grids; mean and sem over runs."""
    keyed = []
    for r in runs:
        d = r["data"]
        exact = d.get("sv_exact_shell", np.zeros(len(d["sv_q"]), dtype=bool))
        keyed.append(dict(zip(sv_keys(d["sv_q"], exact, r["box"]), range(len(d["sv_q"])))))
    keys = sorted(set().union(*keyed), key=lambda kv: (kv[0] != "shell", kv[1]))
    # order by q: shells first by |n|^2 then bins, which lie above the shells
    out = {}
    names = [("sv", "sv")] + ([("sv_expected", "sv_expected")]
                              if all("sv_expected" in r["data"] for r in runs) else [])
    q = np.full((len(runs), len(keys)), np.nan)
    for i, (r, kmap) in enumerate(zip(runs, keyed)):
        for j, key in enumerate(keys):
            if key in kmap:
                q[i, j] = r["data"]["sv_q"][kmap[key]]
    for name, out_name in names:
        table = np.full((len(runs), len(keys)), np.nan)
        for i, (r, kmap) in enumerate(zip(runs, keyed)):
            for j, key in enumerate(keys):
                if key in kmap:
                    table[i, j] = r["data"][name][kmap[key]]
        mean, sem, count = _mean_sem(table)
        out[f"{out_name}_mean"], out[f"{out_name}_sem"] = mean, sem
        if name == "sv":
            out["sv_packings"] = count
    out["sv_q"] = np.nanmean(q, axis=0)
    out["sv_exact_shell"] = np.array([k == "shell" for k, _ in keys])
    out["sv_index"] = np.array([i for _, i in keys], dtype=np.int64)
    order = np.argsort(out["sv_q"], kind="stable")
    return {k: v[order] for k, v in out.items()}


def reduce_modes(runs, bins):
    """K_l of every run, binned in log omega; mean and sem over runs; the first run's modes."""
    omegas = [np.sqrt(r["data"]["mode_eigenvalues"] / r["mass"]) for r in runs]
    lo, hi = min(o.min() for o in omegas), max(o.max() for o in omegas)
    edges = np.geomspace(lo, hi * (1 + 1e-12), bins + 1) if hi > lo else \
        np.array([lo * (1 - 1e-9), hi * (1 + 1e-9)])
    out = dict(omega_edges=edges, omega=np.sqrt(edges[:-1] * edges[1:]))
    for key, name in (("kinetic_energy", "k"), ("kinetic_energy_expected", "k_expected"),
                      ("kinetic_energy_felt", "k_felt"), ("kinetic_energy_naive", "k_naive")):
        if not all(key in r["data"] for r in runs):
            continue
        table = np.full((len(runs), len(edges) - 1), np.nan)
        for i, (r, om) in enumerate(zip(runs, omegas)):
            idx = np.clip(np.searchsorted(edges, om, side="right") - 1, 0, len(edges) - 2)
            sums = np.bincount(idx, weights=r["data"][key], minlength=len(edges) - 1)
            counts = np.bincount(idx, minlength=len(edges) - 1)
            with np.errstate(invalid="ignore", divide="ignore"):
                table[i] = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
        mean, sem, count = _mean_sem(table)
        out.update({f"{name}_mean": mean, f"{name}_sem": sem, f"{name}_count": count})
    first = runs[0]
    out["modes_omega"] = omegas[0]
    for key, name in (("kinetic_energy", "modes_k"), ("kinetic_energy_felt", "modes_k_felt"),
                      ("kinetic_energy_naive", "modes_k_naive")):
        if key in first["data"]:
            out[name] = first["data"][key]
    return out


def fit_power_law(q, y):
    """(p, A) of the least-squares line log y = log A + p log q; nan with fewer than 2 points."""
    q, y = np.asarray(q, dtype=np.float64), np.asarray(y, dtype=np.float64)
    ok = np.isfinite(q) & np.isfinite(y) & (q > 0) & (y > 0)
    if ok.sum() < 2 or np.ptp(q[ok]) == 0:
        return math.nan, math.nan
    p, c = np.polyfit(np.log(q[ok]), np.log(y[ok]), 1)
    return float(p), float(np.exp(c))


def sv_exponent(runs, shells=4):
    """The low-q exponent of S_v: a power law per packing over its lowest ``shells``
    exact shells, then the mean and standard error over packings.

    dict(sv_exponent_mean, sv_exponent_sem, sv_exponent_packings, sv_fit_shells,
    sv_fit_q_min, sv_fit_q_max, sv_fit_amplitude) (the amplitude: the geometric mean
    over packings of A, for a line through the fitted range); empty if no packing has
    two shells.
    """
    fits, q_lo, q_hi = [], [], []
    for r in runs:
        d = r["data"]
        exact = d.get("sv_exact_shell", np.zeros(len(d["sv_q"]), dtype=bool))
        keys = sv_keys(d["sv_q"], exact, r["box"])
        picked = sorted((n2, j) for j, (kind, n2) in enumerate(keys) if kind == "shell")[:shells]
        idx = [j for _, j in picked]
        if len(idx) < 2:
            continue
        p, a = fit_power_law(d["sv_q"][idx], d["sv"][idx])
        if np.isfinite(p):
            fits.append((p, np.log(a)))
            q_lo.append(float(np.min(d["sv_q"][idx])))
            q_hi.append(float(np.max(d["sv_q"][idx])))
    if not fits:
        return {}
    mean, sem, count = _mean_sem(np.array(fits))
    return dict(sv_exponent_mean=float(mean[0]), sv_exponent_sem=float(sem[0]),
                sv_exponent_packings=int(count[0]), sv_fit_shells=int(shells),
                sv_fit_q_min=float(np.mean(q_lo)), sv_fit_q_max=float(np.mean(q_hi)),
                sv_fit_amplitude=float(np.exp(mean[1])))


def psi_finite_size_fit(n, psi, sem=None, power=1.0 / 3.0):
    """Psi(N) = Psi_inf + a N^(-power), by weighted least squares (weights 1/sem^2).

    dict(psi_inf, psi_inf_err, a, a_err, chi2, dof, power, n_sizes, weighted), or None
    with fewer than 2 finite sizes. With every sem finite and positive the errors are
    those of the weighted fit (chi2 against dof says whether the sems account for the
    scatter); otherwise an unweighted fit with errors from the residuals (nan for two
    sizes).
    """
    n, psi = np.asarray(n, dtype=np.float64), np.asarray(psi, dtype=np.float64)
    sem = np.full_like(psi, np.nan) if sem is None else np.asarray(sem, dtype=np.float64)
    ok = np.isfinite(n) & np.isfinite(psi) & (n > 0)
    if ok.sum() < 2:
        return None
    x, y, s = n[ok] ** (-power), psi[ok], sem[ok]
    weighted = bool(np.all(np.isfinite(s) & (s > 0)))
    w = 1.0 / s**2 if weighted else np.ones_like(y)
    A = np.column_stack([np.ones_like(x), x])
    cov = np.linalg.inv(A.T @ (w[:, None] * A))
    coef = cov @ (A.T @ (w * y))
    chi2 = float(np.sum(w * (y - A @ coef) ** 2))
    dof = int(ok.sum() - 2)
    if not weighted:
        cov = cov * (chi2 / dof) if dof > 0 else np.full_like(cov, np.nan)
        chi2 = math.nan
    return dict(psi_inf=float(coef[0]), psi_inf_err=float(np.sqrt(cov[0, 0])),
                a=float(coef[1]), a_err=float(np.sqrt(cov[1, 1])), chi2=chi2, dof=dof,
                power=float(power), n_sizes=int(ok.sum()), weighted=weighted)


def psi_fits(summary, method=None):
    """{(model, method): psi_finite_size_fit over the sizes of that group} (``method``: only it)."""
    out = {}
    for model, me in sorted({(mo, me) for mo, me, _ in summary["groups"]}):
        if method and me != method:
            continue
        rows = sorted((n, a) for (mo, m2, n), (_, a) in summary["groups"].items()
                      if mo == model and m2 == me and "psi_mean" in a)
        fit = psi_finite_size_fit([n for n, _ in rows], [a["psi_mean"] for _, a in rows],
                                  [a.get("psi_sem", math.nan) for _, a in rows])
        if fit is not None:
            out[(model, me)] = fit
    return out


def theory(model, attrs, data):
    """Theory curves on the group's grids (Stokes and normal; none for other models)."""
    B, m, k = attrs["B"], attrs["mass"], attrs["spring_constant"]
    out = {}
    if model == "stokes":
        if "omega" in data:
            out["k_theory"] = np.full(len(data["omega"]), B / (2 * attrs["eta_s"]))
        if "sv_q" in data:
            out["sv_theory"] = np.full(len(data["sv_q"]), 3 * B / (m * attrs["eta_s"]))
    elif model == "normal":
        if "omega" in data:
            w = data["omega"]
            out["k_theory"] = B * k / (2 * attrs["eta_n"] * m * w * w)
        if "sv_q" in data and "c_L_mean" in attrs:
            q = data["sv_q"]
            out["sv_theory"] = sv_low_q_law(q, attrs["c_L_mean"], attrs["c_T_mean"], B, m,
                                            attrs["eta_n"], k)
    return out


def sv_low_q_law(q, c_L, c_T, B, m, eta_n, k):
    """B k / (m^2 eta_n q^2) (1/c_L^2 + 2/c_T^2) (as granmpi.theory.sv_low_q; numpy only)."""
    q = np.asarray(q, dtype=np.float64)
    return B * k / (m * m * eta_n * q * q) * (1.0 / c_L**2 + 2.0 / c_T**2)


def _lowest_shell_ratio(run, name):
    """S_v (``name``: sv or sv_expected) at |n|^2 = 1 over the run's own low-q law, or None."""
    d, a, e = run["data"], run["attrs"], run["elastic"]
    if name not in d or "c_L" not in e:
        return None
    exact = d.get("sv_exact_shell", np.zeros(len(d["sv_q"]), dtype=bool))
    keys = sv_keys(d["sv_q"], exact, run["box"])
    if ("shell", 1) not in keys:
        return None
    j = keys.index(("shell", 1))
    q = float(d["sv_q"][j])
    law = sv_low_q_law(q, e["c_L"], e["c_T"], a["B"], a["mass"], a["eta_n"],
                       a["spring_constant"])
    err = float(d[f"{name}_err"][j]) / law if f"{name}_err" in d else math.nan
    return q, float(d[name][j]) / law, err


def collapse(runs):
    """Per packing S_v q^2 at |n|^2 = 1 over the low-q law of its own moduli; mean, sem.

    dict(q, n_packings, ratio, ratio_sem, ratio_err[, expected_ratio,
    expected_ratio_sem]); ``ratio_err`` propagates each packing's own sampling
    error (``sv_err``), sqrt(sum err_p^2) / P: with two or three packings the
    standard error over packings is itself uncertain by a factor of two or more,
    while ``ratio_err`` is not (it leaves out the spread of the true value
    between packings, which ``expected_ratio_sem`` measures). A ratio is left
    out unless every packing of the group has it. Empty if none has.
    """
    out = {}
    for name, tag in (("sv", "ratio"), ("sv_expected", "expected_ratio")):
        found = [_lowest_shell_ratio(r, name) for r in runs]
        if not found or any(f is None for f in found):
            continue
        mean, sem, count = _mean_sem(np.array([[ratio] for _, ratio, _ in found]))
        out.update({"q": found[0][0], tag: float(mean[0]), f"{tag}_sem": float(sem[0]),
                    "n_packings": int(count[0])})
        if name == "sv":
            out["ratio_err"] = float(np.sqrt(sum(e * e for _, _, e in found)) / len(found))
    return out


def _group_summary(model, method, n, runs, bins, fit_shells=4):
    first = runs[0]
    attrs = dict(N=n, model=model, method=method, n_packings=len(runs),
                 n_samples=int(sum(int(r["attrs"].get("n_samples", 0)) for r in runs)),
                 n_particles_mean=float(np.mean([r["n"] for r in runs])),
                 phi=first["phi"], box_side=float(np.min(first["box"])),
                 files="\n".join(r["path"] for r in runs))
    if method in LINEAR:
        attrs["hessian_model"] = first["hessian_model"]
    for key in ("modes_hessian_model", "method"):  # the modes' Hessian, the sampler's method
        found = sorted({str(r["attrs"][key]) for r in runs if key in r["attrs"]})
        if found and any(found):
            attrs["sampler_method" if key == "method" else key] = ", ".join(found)
    for key in ("reduced_n", "reduced_error_estimate"):
        found = [float(r["attrs"][key]) for r in runs if key in r["attrs"]]
        if found:
            attrs[f"{key}_max"] = float(np.nanmax(found))
    for key in PHYSICS:
        if key in first["attrs"]:
            attrs[key] = float(first["attrs"][key])
    attrs.setdefault("mass", first["mass"])
    attrs.setdefault("spring_constant", first["k"])
    for key in ("psi_mean", "kinetic_energy_per_particle", "potential_energy_per_particle",
                "contacts_open_fraction_mean", "contacts_opened_fraction"):
        if all(key in r["attrs"] for r in runs):
            mean, sem, _ = _mean_sem([float(r["attrs"][key]) for r in runs])
            attrs[f"{key}_mean" if key != "psi_mean" else "psi_mean"] = float(mean)
            attrs[f"{key}_sem" if key != "psi_mean" else "psi_sem"] = float(sem)
    for key in ("bulk_modulus", "shear_modulus", "c_L", "c_T"):
        if all(key in r["elastic"] for r in runs):
            mean, sem, _ = _mean_sem([float(r["elastic"][key]) for r in runs])
            attrs[f"{key}_mean"], attrs[f"{key}_sem"] = float(mean), float(sem)
    data = {}
    if all("mode_eigenvalues" in r["data"] for r in runs):
        data.update(reduce_modes(runs, bins))
    if all("sv" in r["data"] for r in runs):
        data.update(reduce_sv(runs))
        attrs.update(sv_exponent(runs, fit_shells))
    if all("psi_hist" in r["data"] for r in runs):
        counts = np.sum([r["data"]["psi_hist"] for r in runs], axis=0)
        data["psi_hist_edges"] = first["data"]["psi_hist_edges"]
        data["psi_hist_counts"] = counts
        width = np.diff(data["psi_hist_edges"])
        data["psi_hist"] = counts / max(counts.sum(), 1) / width
    data.update(theory(model, attrs, data))
    # one packing for Fig. 2: the first with a stored snapshot, else the first with Psi_i
    snap = next((r for r in runs if "psi_snapshot" in r["data"]),
                next((r for r in runs if "psi" in r["data"]), None))
    if snap is not None:
        with h5py.File(snap["path"], "r") as f:
            data["snapshot_positions"] = f["packing/positions"][()]
        if "psi_snapshot" in snap["data"]:
            data["snapshot_psi"] = snap["data"]["psi_snapshot"]
        if "psi" in snap["data"]:
            data["snapshot_psi_average"] = snap["data"]["psi"]
        attrs["snapshot_file"] = snap["path"]
        attrs["snapshot_box"] = snap["box"]
    cl = collapse(runs) if model == "normal" else {}
    return data, attrs, cl


def summarise(paths, bins=30, fit_shells=4):
    """dict(groups={(model, method, N): (data, attrs)}, collapse={(model, method): table},
    files, hessian_model)."""
    groups = collect(paths)
    summary, table = {}, {}
    model_h = hessian_model([r for runs in groups.values() for r in runs])
    for (model, method, n), runs in sorted(groups.items()):
        data, attrs, cl = _group_summary(model, method, n, runs, bins, fit_shells)
        summary[(model, method, n)] = (data, attrs)
        if cl:
            table.setdefault((model, method), []).append(dict(N=n, **cl))
    collapse_table = {}
    for key, rows in table.items():
        cols = sorted(set().union(*rows))
        collapse_table[key] = {c: np.array([row.get(c, np.nan) for row in rows]) for c in cols}
    return dict(groups=summary, collapse=collapse_table, files=list(paths),
                hessian_model=model_h)


# ------------------------------------------------------------------ writing and reading

def write(summary, out, command=""):
    """Write the summary atomically (a temporary beside ``out``, then a rename)."""
    tmp = f"{out}.tmp-{os.getpid()}"
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["schema"] = SUMMARY_SCHEMA
            f.attrs["schema_version"] = SUMMARY_VERSION
            f.attrs["created"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
            f.attrs["command"] = command
            f.attrs["files"] = json.dumps(summary["files"])
            f.attrs["hessian_model"] = summary.get("hessian_model", "unstressed")
            for (model, method, n), (data, attrs) in summary["groups"].items():
                g = f.create_group(f"{model}/{method}/N{n}")
                for k, v in data.items():
                    g.create_dataset(k, data=v)
                for k, v in attrs.items():
                    g.attrs[k] = v
            for (model, method), cols in summary["collapse"].items():
                g = f.create_group(f"collapse/{model}/{method}")
                for k, v in cols.items():
                    g.create_dataset(k, data=v)
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def is_summary(path):
    try:
        with h5py.File(path, "r") as f:
            return f.attrs.get("schema") == SUMMARY_SCHEMA
    except OSError:
        return False


def read_summary(path):
    """The summary written by :func:`write`, as :func:`summarise` returns it."""
    with h5py.File(path, "r") as f:
        if f.attrs.get("schema") != SUMMARY_SCHEMA or \
                int(f.attrs.get("schema_version", -1)) != SUMMARY_VERSION:
            raise AggregateError(f"{path}: not a granmpi summary of version {SUMMARY_VERSION}")
        groups, table = {}, {}
        for model, mg in f.items():
            if model == "collapse":
                for m2, g2 in mg.items():
                    for method, g in g2.items():
                        table[(m2, method)] = {k: g[k][()] for k in g}
                continue
            for method, g2 in mg.items():
                for name, g in g2.items():
                    data = {k: g[k][()] for k in g}
                    attrs = {k: (v.decode() if isinstance(v, bytes) else v)
                             for k, v in g.attrs.items()}
                    groups[(model, method, int(g.attrs["N"]))] = (data, attrs)
        files = json.loads(f.attrs.get("files", "[]"))
        model_h = f.attrs.get("hessian_model", "unstressed")
    model_h = model_h.decode() if isinstance(model_h, bytes) else str(model_h)
    return dict(groups=groups, collapse=table, files=files, hessian_model=model_h)


def collapse_lines(summary):
    """The collapse table as text lines (one per N)."""
    lines = []
    for (model, method), t in sorted(summary["collapse"].items()):
        lines.append(f"collapse ({model}, {method}): S_v q^2 at |n|^2 = 1 over "
                     "B k / (m^2 eta_n) (1/c_L^2 + 2/c_T^2)")
        lines.append("        N   q sigma   packings   sampled ratio        exact ratio")
        for i, n in enumerate(t["N"]):
            def cell(tag):
                if tag not in t or not np.isfinite(t[tag][i]):
                    return "        -         "
                return f"{t[tag][i]:.4f} +- {t[f'{tag}_sem'][i]:.4f}"
            lines.append(f"  {int(n):7d}   {t['q'][i]:.4f}   {int(t['n_packings'][i]):8d}   "
                         f"{cell('ratio')}   {cell('expected_ratio')}")
    return lines


def expand(patterns):
    """Paths from the command line: globs expanded, order kept, duplicates dropped."""
    seen, out = set(), []
    for pat in patterns:
        for p in sorted(glob.glob(pat)) or [pat]:
            if p not in seen:
                seen.add(p)
                out.append(p)
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", help="result files (globs allowed)")
    parser.add_argument("-o", "--output", required=True, help="summary file to write")
    parser.add_argument("--bins", type=int, default=30, help="frequency bins for K_l")
    parser.add_argument("--fit-shells", type=int, default=4,
                        help="exact shells of S_v's low-q power-law fit, per packing (default 4)")
    args = parser.parse_args(argv)
    if args.bins < 1:
        parser.error("--bins must be at least 1")
    if args.fit_shells < 2:
        parser.error("--fit-shells must be at least 2")
    paths = expand(args.files)
    try:
        summary = summarise(paths, args.bins, args.fit_shells)
    except MissingGenerationError as exc:
        print(f"aggregate: {exc}", file=sys.stderr)
        return 2
    except AggregateError as exc:
        print(f"aggregate: {exc}", file=sys.stderr)
        return 1
    write(summary, args.output, command=" ".join(sys.argv if argv is None else
                                                 ["aggregate.py", *argv]))
    for (model, method, n), (_, attrs) in summary["groups"].items():
        psi = f", Psi = {attrs['psi_mean']:.4f}" if "psi_mean" in attrs else ""
        if "sv_exponent_mean" in attrs:
            psi += (f", S_v ~ q^({attrs['sv_exponent_mean']:.3f} +- "
                    f"{attrs['sv_exponent_sem']:.3f}) over {attrs['sv_exponent_packings']} "
                    "packings")
        print(f"N = {n:7d} {model:10s} {method:5s}: {attrs['n_packings']} packings, "
              f"{attrs['n_samples']} samples{psi}")
    for (model, method), fit in psi_fits(summary).items():
        print(f"Psi(N) = Psi_inf + a N^(-1/3), {model} {method}: Psi_inf = "
              f"{fit['psi_inf']:.4f} +- {fit['psi_inf_err']:.4f}, a = {fit['a']:.4f} +- "
              f"{fit['a_err']:.4f} over {fit['n_sizes']} sizes")
    print(f"Hessian model: {summary['hessian_model']}")
    for line in collapse_lines(summary):
        print(line)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

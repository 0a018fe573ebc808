"""Reducing runs to a summary: per file first, then over the files of each (model, method, N).

Every quantity is first reduced per file (one independent packing with its own
noise), then averaged over the group's files with its standard error (std /
sqrt(packings)):

- S_v(q) on each file's own q grid, matched across the group's files by exact
  shell (the integer |n|^2 of ``q = 2 pi n / L``) and, above the shells, by
  bin (``round(q L / 2 pi - 1/2)``, bins of width 2 pi / L): no common grid
  across sizes is needed (:func:`reduce_sv`);
- K_l in logarithmic frequency bins (omega_l = sqrt(lambda_l / m)) over the
  group's range; beside it every mode of the group's first file
  (:func:`reduce_modes`); for the stressed sampler also the per-mode laws
  binned as K_l (``k_felt``, ``k_naive``);
- the mean instantaneous Psi and the histogram of the instantaneous Psi_i
  summed over the group; energies, moduli and sound speeds (``/elastic``);
- the theory on the same grids (:func:`theory_curves`, ``granmpi.theory``);
- the collapse check of the normal model (:func:`collapse`): per packing, S_v
  at the lowest shell |n|^2 = 1 over the no-fit low-q law of that packing's own
  c_L, c_T, then its mean and standard error over packings; for files whose
  ``/elastic`` has the stressed K's sound speeds (``c_L_stressed``,
  ``c_T_stressed``) the same ratio over the law with those (``stressed_ratio``);
- the low-q exponent of S_v (:func:`sv_exponent`): per packing a least-squares
  power law over its lowest exact shells, then the mean and standard error
  over packings; :func:`psi_finite_size_fit` fits Psi(N) = Psi_inf + a N^(-1/3)
  over a summary's sizes.

:func:`summarise` does all of it for a list of result files. h5py and numpy
only (no MPI).
"""

import math
import warnings

import h5py
import numpy as np

from ..theory import kinetic_energy, sv_low_q, sv_stokes
from .read import LINEAR, PHYSICS, collect, hessian_model

__all__ = ["mean_sem", "sv_keys", "reduce_sv", "reduce_modes", "fit_power_law", "sv_exponent",
           "psi_finite_size_fit", "psi_fits", "theory_curves", "lowest_shell_ratio", "collapse",
           "group_summary", "summarise"]


def mean_sem(values):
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
        mean, sem, count = mean_sem(table)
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
        mean, sem, count = mean_sem(table)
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
    mean, sem, count = mean_sem(np.array(fits))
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


def theory_curves(model, attrs, data):
    """The paper's K_l and S_v on the group's grids (``granmpi.theory``; Stokes and normal,
    none for the other models): K_l at omega^2 = lambda / m, the normal model's low-q S_v
    from the group's mean sound speeds."""
    B, m, k = attrs["B"], attrs["mass"], attrs["spring_constant"]
    out = {}
    if model == "stokes":
        if "omega" in data:
            out["k_theory"] = kinetic_energy("stokes", data["omega"], B, eta_s=attrs["eta_s"])
        if "sv_q" in data:
            out["sv_theory"] = np.full(len(data["sv_q"]), sv_stokes(B, m, attrs["eta_s"]))
    elif model == "normal":
        if "omega" in data:
            w = data["omega"]
            out["k_theory"] = kinetic_energy("normal", m * w * w, B, eta_n=attrs["eta_n"],
                                             spring_constant=k)
        if "sv_q" in data and "c_L_mean" in attrs:
            out["sv_theory"] = sv_low_q(data["sv_q"], attrs["c_L_mean"], attrs["c_T_mean"], B,
                                        m, attrs["eta_n"], k)
    return out


def lowest_shell_ratio(run, name, speeds=""):
    """S_v (``name``: sv or sv_expected) at |n|^2 = 1 over the run's own low-q law, or None.

    The law uses the sound speeds ``c_L``, ``c_T`` of ``/elastic`` (the unstressed
    network's), or with ``speeds="_stressed"`` the stressed K's ``c_L_stressed``,
    ``c_T_stressed`` (None if the file has none).
    """
    d, a, e = run["data"], run["attrs"], run["elastic"]
    c_L, c_T = f"c_L{speeds}", f"c_T{speeds}"
    if name not in d or c_L not in e or c_T not in e:
        return None
    exact = d.get("sv_exact_shell", np.zeros(len(d["sv_q"]), dtype=bool))
    keys = sv_keys(d["sv_q"], exact, run["box"])
    if ("shell", 1) not in keys:
        return None
    j = keys.index(("shell", 1))
    q = float(d["sv_q"][j])
    law = sv_low_q(q, e[c_L], e[c_T], a["B"], a["mass"], a["eta_n"], a["spring_constant"])
    err = float(d[f"{name}_err"][j]) / law if f"{name}_err" in d else math.nan
    return q, float(d[name][j]) / law, err


def collapse(runs):
    """Per packing S_v q^2 at |n|^2 = 1 over the low-q law of its own moduli; mean, sem.

    dict(q, n_packings, ratio, ratio_sem, ratio_err[, expected_ratio,
    expected_ratio_sem]); ``ratio_err`` propagates each packing's own sampling
    error (``sv_err``), sqrt(sum err_p^2) / P: with two or three packings the
    standard error over packings is itself uncertain by a factor of two or more,
    while ``ratio_err`` is not (it leaves out the spread of the true value
    between packings, which ``expected_ratio_sem`` measures). When the files'
    ``/elastic`` has the stressed K's sound speeds, the same over the law with
    those: ``stressed_ratio``, ``stressed_ratio_sem``, ``stressed_ratio_err``,
    ``expected_stressed_ratio``, ``expected_stressed_ratio_sem``. A ratio is left
    out unless every packing of the group has it. Empty if none has.
    """
    out = {}
    for name, tag, speeds in (("sv", "ratio", ""), ("sv_expected", "expected_ratio", ""),
                              ("sv", "stressed_ratio", "_stressed"),
                              ("sv_expected", "expected_stressed_ratio", "_stressed")):
        found = [lowest_shell_ratio(r, name, speeds) for r in runs]
        if not found or any(f is None for f in found):
            continue
        mean, sem, count = mean_sem(np.array([[ratio] for _, ratio, _ in found]))
        out.update({"q": found[0][0], tag: float(mean[0]), f"{tag}_sem": float(sem[0]),
                    "n_packings": int(count[0])})
        if name == "sv":
            out[f"{tag}_err"] = float(np.sqrt(sum(e * e for _, _, e in found)) / len(found))
    return out


def group_summary(model, method, n, runs, bins, fit_shells=4):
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
            mean, sem, _ = mean_sem([float(r["attrs"][key]) for r in runs])
            attrs[f"{key}_mean" if key != "psi_mean" else "psi_mean"] = float(mean)
            attrs[f"{key}_sem" if key != "psi_mean" else "psi_sem"] = float(sem)
    for key in ("bulk_modulus", "shear_modulus", "c_L", "c_T", "c_L_stressed", "c_T_stressed"):
        if all(key in r["elastic"] for r in runs):
            mean, sem, _ = mean_sem([float(r["elastic"][key]) for r in runs])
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
    data.update(theory_curves(model, attrs, data))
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
        data, attrs, cl = group_summary(model, method, n, runs, bins, fit_shells)
        summary[(model, method, n)] = (data, attrs)
        if cl:
            table.setdefault((model, method), []).append(dict(N=n, **cl))
    collapse_table = {}
    for key, rows in table.items():
        cols = sorted(set().union(*rows))
        collapse_table[key] = {c: np.array([row.get(c, np.nan) for row in rows]) for c in cols}
    return dict(groups=summary, collapse=collapse_table, files=list(paths),
                hessian_model=model_h)

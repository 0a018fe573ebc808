"""Reading granmpi result files for aggregation: one run per result group, checked.

:func:`read_runs` reads every ``/results/<model>/<method>`` group of a result
file (``md``, ``exact`` and ``nonlinear``; ``granmpi.io.schema.result_groups``)
into a run dict; :func:`collect` groups the runs of many files by (model,
method, N), N being the packing's nominal size (``n_initial``, before rattler
removal), and refuses, by name, files that do not belong together: another
schema or schema version, a checkpoint, a file without results, a truncated
file, linear runs of both Hessian models, and files of one damping model whose
physics (B, eta_s, eta_n, eta_t, phi, m, k) differ. A file that lacks a group
the others have is named on stderr and left out of that group only.

h5py and numpy only (no MPI).
"""

import glob
import math
import sys

import h5py
import numpy as np

from ..io.schema import check_schema, result_groups

__all__ = ["AggregateError", "PHYSICS", "LINEAR", "read_runs", "collect", "hessian_model",
           "expand"]

# physics that must agree between the files of one damping model
PHYSICS = ("B", "eta_s", "eta_n", "eta_t", "mass", "spring_constant")
LINEAR = ("md", "exact")  # the methods of a linear model, with a Hessian model


class AggregateError(ValueError):
    """Files that cannot be aggregated; the message names them."""


def read_runs(path):
    """[run dict] of one result file, one per (model, method).

    A run: path, model, method, data (its datasets), attrs (its attributes),
    hessian_model, N (nominal), n (particles), phi, box, mass, k, elastic (the
    attributes of ``/elastic``). A copy without its generation files raises
    ``MissingGenerationError``.
    """
    try:
        f = h5py.File(path, "r")
    except FileNotFoundError:
        raise AggregateError(f"{path}: no such file") from None
    except OSError as exc:
        raise AggregateError(f"{path}: not a readable HDF5 file (truncated?): {exc}") from None
    runs = []
    with f:
        check_schema(f, path, AggregateError, required=())
        if "checkpoint" in f:
            raise AggregateError(f"{path}: a checkpoint of an unfinished run, not a result "
                                 "file: finish the run (--resume) or leave the file out")
        if "packing" not in f:
            raise AggregateError(f"{path}: no /packing group")
        pa = f["packing"].attrs
        box = f["packing/box"][()]
        n_total = len(f["packing/positions"])
        elastic = dict(f["elastic"].attrs) if "elastic" in f else {}
        groups = result_groups(f)
        if not groups:
            raise AggregateError(f"{path}: a packing file without results (run granmpi "
                                 "sample or md on it first)")
        for model, method, g in groups:
            try:
                data = {k: g[k][()] for k in g if isinstance(g[k], h5py.Dataset)}
            except OSError as exc:
                raise AggregateError(f"{path}: /results/{model}/{method} is unreadable "
                                     f"(truncated?): {exc}") from None
            attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in g.attrs.items()}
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
    runs = [r for path in paths for r in read_runs(path)]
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
    """AggregateError naming two files of one damping model whose physics differ."""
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
    """Name on stderr every file of a size that lacks a group the others of that size have."""
    by_n = {}
    for (model, method, n), members in groups.items():
        by_n.setdefault(n, {})[(model, method)] = {r["path"] for r in members}
    for n, found in sorted(by_n.items()):
        files = set().union(*found.values())
        for (model, method), have in sorted(found.items()):
            for path in sorted(files - have):
                print(f"aggregate: note: {path} (N = {n}) has no /results/{model}/{method}; "
                      f"left out of that group", file=sys.stderr)


def expand(patterns):
    """Paths from the command line: globs expanded, order kept, duplicates dropped."""
    seen, out = set(), []
    for pat in patterns:
        for p in sorted(glob.glob(pat)) or [pat]:
            if p not in seen:
                seen.add(p)
                out.append(p)
    return out

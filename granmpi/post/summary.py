"""Summary files: what :func:`granmpi.post.summarise` returns, written and read back.

Layout (``docs/schema.md``, "Summary files"): root attributes ``schema =
"granmpi-summary"``, ``schema_version`` 2, ``created``, ``command``, ``files``
(JSON) and ``hessian_model`` (read as ``unstressed`` when absent); a group
``<model>/<method>/N<N>`` per (model, method, N) with the reduced datasets and
attributes; ``collapse/<model>/<method>`` with the collapse table's columns.
h5py and numpy only (no MPI).
"""

import json
import os
from datetime import datetime, timezone

import h5py
import numpy as np

from ..io.schema import text
from .read import AggregateError

__all__ = ["SUMMARY_SCHEMA", "SUMMARY_VERSION", "write_summary", "is_summary", "read_summary",
           "collapse_lines"]

SUMMARY_SCHEMA, SUMMARY_VERSION = "granmpi-summary", 2  # 2 read without hessian_model: unstressed


def write_summary(summary, out, command=""):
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
    """Whether ``path`` is a summary file (any version), not a result file."""
    try:
        with h5py.File(path, "r") as f:
            return f.attrs.get("schema") == SUMMARY_SCHEMA
    except OSError:
        return False


def read_summary(path):
    """The summary written by :func:`write_summary`, as :func:`summarise` returns it."""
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
        model_h = text(f.attrs.get("hessian_model", "unstressed"))
    return dict(groups=groups, collapse=table, files=files, hessian_model=model_h)


def collapse_lines(summary):
    """The collapse table as text lines (one per N)."""
    lines = []
    for (model, method), t in sorted(summary["collapse"].items()):
        lines.append(f"collapse ({model}, {method}): S_v q^2 at |n|^2 = 1 over "
                     "B k / (m^2 eta_n) (1/c_L^2 + 2/c_T^2)")
        stressed = "stressed_ratio" in t or "expected_stressed_ratio" in t
        lines.append("        N   q sigma   packings   sampled ratio        exact ratio"
                     + ("          exact, stressed law" if stressed else ""))
        for i, n in enumerate(t["N"]):
            def cell(tag):
                if tag not in t or not np.isfinite(t[tag][i]):
                    return "        -         "
                return f"{t[tag][i]:.4f} +- {t[f'{tag}_sem'][i]:.4f}"
            lines.append(f"  {int(n):7d}   {t['q'][i]:.4f}   {int(t['n_packings'][i]):8d}   "
                         f"{cell('ratio')}   {cell('expected_ratio')}"
                         + (f"   {cell('expected_stressed_ratio')}" if stressed else ""))
        if stressed:
            lines.append("  (stressed law: the same with the stressed K's c_L, c_T of /elastic)")
    return lines

"""granmpi's HDF5 schema for readers: names, versions, checks and readers.

h5py and numpy only: no MPI, no PETSc, so analysis scripts and viewers import
this module and nothing else of granmpi (``tests/test_schema.py`` fails if it
imports mpi4py, petsc4py or slepc4py). ``granmpi.io`` re-exports what it
uses; ``docs/schema.md`` documents every field.

Three kinds of file, each with its own schema name and version:

- result files (``schema = "granmpi"``, ``schema_version`` 1 at the root):
  ``/packing``, ``/modes``, ``/elastic``, ``/results/<model>/<method>``;
- checkpoints: a result-file root with a ``/checkpoint`` group whose
  attributes ``schema = "granmpi-checkpoint"``, ``schema_version`` and
  ``kind`` (``md``, ``nonlinear``, ``exact``) say what run wrote it;
- snapshot files (``schema = "granmpi-snapshots"``, ``schema_version``,
  ``kind`` at the root).

Storage (``granmpi.io.atomic_h5``): a group added to an existing result file
is not copied with the rest of the file. The previous version of the file is
kept as an immutable generation file ``FILE.grp-<token>`` beside it (a hard
link, no copy), and the new FILE holds the new group's data and HDF5 external
links to the datasets of the older generations. h5py follows them
transparently; :func:`generation_files` lists the files a result file needs
and :func:`consolidate` writes one self-contained copy.
"""

import os

import h5py
import numpy as np

from .errors import InputError

__all__ = ["SCHEMA", "SCHEMA_VERSION", "CHECKPOINT_SCHEMA", "CHECKPOINT_VERSION",
           "CHECKPOINT_KINDS", "SNAPSHOT_SCHEMA", "SNAPSHOT_VERSION", "GENERATION_MARK",
           "schema_version", "is_result_file", "check_schema", "open_result",
           "checkpoint_attrs", "snapshot_attrs", "check_checkpoint_file", "check_snapshot_file",
           "result_groups", "contact_counts", "generation_files", "consolidate", "text"]

SCHEMA = "granmpi"
SCHEMA_VERSION = 1
CHECKPOINT_SCHEMA = "granmpi-checkpoint"
CHECKPOINT_VERSION = 1
CHECKPOINT_KINDS = ("md", "nonlinear", "exact")
RUNS = {"md": "granmpi md --dynamics linear", "nonlinear": "granmpi md --dynamics nonlinear",
        "exact": "granmpi sample"}
SNAPSHOT_SCHEMA = "granmpi-snapshots"
SNAPSHOT_VERSION = 1
# FILE + GENERATION_MARK + token: an earlier, immutable generation of FILE
GENERATION_MARK = ".grp-"

REQUIRED = ("packing/positions", "packing/box", "packing/contacts")


def text(value):
    """An HDF5 string attribute as str (h5py returns bytes for fixed-length strings)."""
    return value.decode() if isinstance(value, bytes) else str(value)


def schema_version(f):
    """The root ``schema_version`` of an open file as an int (-1 when absent)."""
    return int(f.attrs.get("schema_version", -1))


def is_result_file(f):
    """Whether an open file is a granmpi result file of the version this code reads."""
    return f.attrs.get("schema") == SCHEMA and schema_version(f) == SCHEMA_VERSION


def check_schema(f, path, error=InputError):
    """Raise ``error`` naming ``path`` unless ``f`` is a granmpi file of this version."""
    if f.attrs.get("schema") != SCHEMA:
        raise error(f"{path}: not a granmpi file (no schema attribute '{SCHEMA}')")
    version = schema_version(f)
    if version != SCHEMA_VERSION:
        raise error(f"{path}: schema version {version}, this granmpi reads version "
                    f"{SCHEMA_VERSION}")
    for required in REQUIRED:
        if required not in f:
            raise error(f"{path}: missing required dataset /{required}")


def open_result(path, mode="r"):
    """Open a granmpi file for serial reading, checking its schema (no MPI needed)."""
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    try:
        f = h5py.File(path, mode)
    except OSError as exc:
        raise InputError(f"{path}: not a readable HDF5 file ({exc})") from None
    try:
        check_schema(f, path)
    except (InputError, KeyError, OSError) as exc:
        f.close()
        if isinstance(exc, InputError):
            raise
        raise InputError(f"{path}: unreadable ({exc}); a generation file "
                         f"{os.path.basename(path)}{GENERATION_MARK}* missing?") from None
    return f


# ------------------------------------------------------------ checkpoints, snapshots

def checkpoint_attrs(kind):
    """The attributes that mark a ``/checkpoint`` group as of this version and ``kind``."""
    if kind not in CHECKPOINT_KINDS:
        raise ValueError(f"checkpoint kind {kind!r} is not one of {CHECKPOINT_KINDS}")
    return dict(schema=CHECKPOINT_SCHEMA, schema_version=CHECKPOINT_VERSION, kind=kind)


def snapshot_attrs(kind):
    """The root attributes of a snapshot file of this version written by a ``kind`` run."""
    if kind not in CHECKPOINT_KINDS:
        raise ValueError(f"snapshot kind {kind!r} is not one of {CHECKPOINT_KINDS}")
    return dict(schema=SNAPSHOT_SCHEMA, schema_version=SNAPSHOT_VERSION, kind=kind)


def _check_marked(attrs, path, what, schema, version, kind):
    found = attrs.get("schema")
    if found is None and what == "checkpoint":
        return  # written before checkpoints were versioned: the layout of version 1
    if found is None or text(found) != schema:
        raise InputError(f"{path} is not a granmpi {what} file (schema {found!r}, expected "
                         f"{schema!r})")
    have = int(attrs.get("schema_version", 1))  # unversioned snapshot files: version 1
    if have != version:
        raise InputError(f"{path}: {what} schema version {have}, this granmpi reads version "
                         f"{version}; start afresh with --force")
    have_kind = text(attrs["kind"]) if "kind" in attrs else None
    if kind is not None and have_kind is not None and have_kind != kind:
        raise InputError(f"{path} is the {what} of a '{have_kind}' run "
                         f"({RUNS.get(have_kind, have_kind)}), this is a '{kind}' run "
                         f"({RUNS.get(kind, kind)}): give this run's own file (or --force to "
                         "start afresh)")


def check_checkpoint_file(path, kind=None):
    """InputError unless ``path`` is a readable checkpoint of this version and ``kind``."""
    try:
        with h5py.File(path, "r") as f:
            if "checkpoint" not in f:
                raise InputError(f"{path} is not a granmpi checkpoint (no /checkpoint group)")
            _check_marked(f["checkpoint"].attrs, path, "checkpoint", CHECKPOINT_SCHEMA,
                          CHECKPOINT_VERSION, kind)
    except OSError as exc:
        raise InputError(f"{path}: not a readable checkpoint ({exc})") from None


def check_snapshot_file(path, kind=None):
    """InputError unless ``path`` is a readable snapshot file of this version and ``kind``."""
    try:
        with h5py.File(path, "r") as f:
            _check_marked(f.attrs, path, "snapshot", SNAPSHOT_SCHEMA, SNAPSHOT_VERSION, kind)
    except OSError as exc:
        raise InputError(f"{path}: not a readable snapshot file ({exc})") from None


# ------------------------------------------------------------ readers

def result_groups(f, methods=None):
    """[(model, method, group)] of ``/results`` in file order (``methods``: a subset)."""
    out = []
    for model, group in f.get("results", {}).items():
        for method, g in group.items():
            if isinstance(g, h5py.Group) and (methods is None or method in methods):
                out.append((model, method, g))
    return out


def contact_counts(f):
    """(N,) int64 number of contacts of each particle, from ``/packing/contacts``."""
    n = f["packing/positions"].shape[0]
    return np.bincount(f["packing/contacts"][...].ravel(), minlength=n).astype(np.int64)


# ------------------------------------------------------------ generation files

def _walk_links(group, prefix=""):
    """[(path, link)] of every link below ``group``, groups of this file descended."""
    out = []
    for name in group:
        link = group.get(name, getlink=True)
        path = f"{prefix}/{name}"
        if isinstance(link, h5py.HardLink):
            obj = group[name]
            if isinstance(obj, h5py.Group):
                out += _walk_links(obj, path)
                continue
        out.append((path, link))
    return out


def generation_files(path):
    """Absolute paths of the other files whose datasets ``path`` links to (sorted)."""
    folder = os.path.dirname(os.path.abspath(path))
    found = set()
    with h5py.File(path, "r") as f:
        for _, link in _walk_links(f):
            if isinstance(link, h5py.ExternalLink):
                name = link.filename
                if not os.path.exists(name):  # HDF5's fallback: the name beside the file
                    name = os.path.join(folder, os.path.basename(name))
                found.add(os.path.abspath(name))
    return sorted(found)


def consolidate(path, out):
    """Write ``out``: one self-contained HDF5 file with every dataset of ``path`` in it."""
    tmp = f"{out}.tmp-{os.getpid()}"
    try:
        with h5py.File(path, "r") as src, h5py.File(tmp, "w") as dst:
            for key, value in src.attrs.items():
                dst.attrs[key] = value
            for name in src:
                src.copy(name, dst, name=name, expand_external=True)
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)

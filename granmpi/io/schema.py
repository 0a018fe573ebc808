"""granmpi's HDF5 schema for readers: names, versions, checks and the result walker.

h5py and numpy only: no MPI, no PETSc, so analysis scripts and viewers import
this module (and ``granmpi.io.generations``, ``granmpi.post``) and nothing that
needs MPI (``tests/test_schema.py`` fails if it imports mpi4py, petsc4py or
slepc4py). ``docs/schema.md`` documents every field.

Three kinds of file, each with its own schema name and version:

- result files (``schema = "granmpi"``, ``schema_version`` 1 at the root):
  ``/packing``, ``/modes``, ``/elastic``, ``/results/<model>/<method>``
  (method ``md``, ``exact`` or ``nonlinear``), walked by :func:`result_groups`;
- checkpoints: a result-file root with a ``/checkpoint`` group whose
  attributes ``schema = "granmpi-checkpoint"``, ``schema_version`` and
  ``kind`` (``md``, ``nonlinear``, ``exact``) say what run wrote it;
- snapshot files (``schema = "granmpi-snapshots"``, ``schema_version``,
  ``kind`` at the root).

A result file may keep datasets in generation files beside it (HDF5 external
links; ``granmpi.io.generations``). A file whose generation files are missing
(copied without them) is refused by :func:`open_result` and
:func:`check_schema` with :class:`MissingGenerationError` (:func:`check_links`).
"""

import os

import h5py
import numpy as np

from ..errors import InputError

__all__ = ["SCHEMA", "SCHEMA_VERSION", "CHECKPOINT_SCHEMA", "CHECKPOINT_VERSION",
           "CHECKPOINT_KINDS", "SNAPSHOT_SCHEMA", "SNAPSHOT_VERSION", "GENERATION_MARK",
           "REQUIRED", "text", "schema_version", "check_schema",
           "open_result", "MissingGenerationError", "missing_generations", "check_links",
           "checkpoint_attrs", "snapshot_attrs", "check_checkpoint_file", "check_snapshot_file",
           "result_groups", "contact_counts", "walk_links"]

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


def check_schema(f, path, error=InputError, required=REQUIRED):
    """Raise ``error`` naming ``path`` unless ``f`` is a granmpi file of this version whose
    generation files are there (else :class:`MissingGenerationError`) and which holds
    every dataset of ``required``."""
    if f.attrs.get("schema") != SCHEMA:
        raise error(f"{path}: not a granmpi file (no schema attribute '{SCHEMA}')")
    version = schema_version(f)
    if version != SCHEMA_VERSION:
        raise error(f"{path}: schema version {version}, this granmpi reads version "
                    f"{SCHEMA_VERSION}")
    check_links(f, path)
    for name in required:
        if name not in f:
            raise error(f"{path}: missing required dataset /{name}")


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


class MissingGenerationError(InputError):
    """A result file whose datasets live in generation files that are not there (the file
    was copied or moved without them); the message names them and the cure."""


def missing_generations(f):
    """{linked file name: [dataset paths]} of the external links of ``f`` that do not open.

    HDF5 itself resolves each link (the absolute name, then the same name beside
    the file); one dataset is opened per linked file, the rest share its fate.
    """
    by_file = {}
    for name, link in walk_links(f):
        if isinstance(link, h5py.ExternalLink):
            by_file.setdefault(link.filename, []).append(name)
    missing = {}
    for filename, names in sorted(by_file.items()):
        try:
            f[names[0]].id.close()
        except (KeyError, OSError):
            missing[filename] = names
    return missing


def check_links(f, path):
    """Raise :class:`MissingGenerationError` if a dataset of ``f`` (the open ``path``) links
    to a generation file that is not there: names the dataset, the file and the cure."""
    missing = missing_generations(f)
    if not missing:
        return
    filename, names = next(iter(missing.items()))
    others = sum(len(v) for v in missing.values()) - 1
    more = f" (and {others} more dataset{'' if others == 1 else 's'})" if others else ""
    base = os.path.basename(path)
    raise MissingGenerationError(
        f"{path}: {names[0]}{more} is stored in the generation file "
        f"{os.path.basename(filename)}, which is missing (neither at {filename} nor beside "
        f"{base}; {len(missing)} generation file{'' if len(missing) == 1 else 's'} "
        f"missing in all): {base} was copied or moved without its {base}"
        f"{GENERATION_MARK}* files. The cure: 'granmpi consolidate {base}' where the "
        "original is, beside its generation files, then copy the self-contained file")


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


def _check_version_and_kind(attrs, path, what, schema, version, kind):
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
            _check_version_and_kind(f["checkpoint"].attrs, path, "checkpoint",
                                    CHECKPOINT_SCHEMA, CHECKPOINT_VERSION, kind)
    except OSError as exc:
        raise InputError(f"{path}: not a readable checkpoint ({exc})") from None


def check_snapshot_file(path, kind=None):
    """InputError unless ``path`` is a readable snapshot file of this version and ``kind``."""
    try:
        with h5py.File(path, "r") as f:
            _check_version_and_kind(f.attrs, path, "snapshot", SNAPSHOT_SCHEMA,
                                    SNAPSHOT_VERSION, kind)
    except OSError as exc:
        raise InputError(f"{path}: not a readable snapshot file ({exc})") from None


# ------------------------------------------------------------ readers

def result_groups(f, methods=None):
    """[(model, method, group)] of every ``/results/<model>/<method>`` group of an open file.

    The one walker of result files: linear (``md``, ``exact``) and nonlinear
    (``nonlinear``) results alike, models in file order, and within a model the
    methods in file order, or only those of ``methods`` in that order.
    """
    out = []
    for model, group in f.get("results", {}).items():
        names = list(group) if methods is None else [m for m in methods if m in group]
        for method in names:
            g = group[method]
            if isinstance(g, h5py.Group):
                out.append((model, method, g))
    return out


def contact_counts(f):
    """(N,) int64 number of contacts of each particle, from ``/packing/contacts``."""
    n = f["packing/positions"].shape[0]
    return np.bincount(f["packing/contacts"][...].ravel(), minlength=n).astype(np.int64)


def walk_links(group, prefix=""):
    """[(path, link)] of every link below ``group``, groups of this file descended."""
    out = []
    for name in group:
        link = group.get(name, getlink=True)
        path = f"{prefix}/{name}"
        if isinstance(link, h5py.HardLink):
            obj = group[name]
            if isinstance(obj, h5py.Group):
                out += walk_links(obj, path)
                continue
        out.append((path, link))
    return out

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
transparently; :func:`generation_files` lists the files a result file needs,
:func:`consolidate` writes one self-contained copy, :func:`consolidate_file`
folds them into the file itself (``granmpi consolidate``, and the end of every
writing command) and :func:`stale_generation_files` lists those nothing needs
(a killed writer's). A file whose generation files are missing (copied without
them) is refused by :func:`open_result` with :class:`MissingGenerationError`
(:func:`check_links`).
"""

import os
import socket

import h5py
import numpy as np

from .errors import InputError

__all__ = ["SCHEMA", "SCHEMA_VERSION", "CHECKPOINT_SCHEMA", "CHECKPOINT_VERSION",
           "CHECKPOINT_KINDS", "SNAPSHOT_SCHEMA", "SNAPSHOT_VERSION", "GENERATION_MARK",
           "schema_version", "is_result_file", "check_schema", "open_result",
           "checkpoint_attrs", "snapshot_attrs", "check_checkpoint_file", "check_snapshot_file",
           "result_groups", "contact_counts", "generation_files", "consolidate",
           "consolidate_file", "stale_generation_files", "remove_stale_temporaries", "temporary_name",
           "writer_state", "text", "MissingGenerationError", "missing_generations",
           "check_links"]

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
    check_links(f, path)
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


class MissingGenerationError(InputError):
    """A result file whose datasets live in generation files that are not there (the file
    was copied or moved without them); the message names them and the cure."""


def missing_generations(f):
    """{linked file name: [dataset paths]} of the external links of ``f`` that do not open.

    HDF5 itself resolves each link (the absolute name, then the same name beside
    the file); one dataset is opened per linked file, the rest share its fate.
    """
    by_file = {}
    for name, link in _walk_links(f):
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


def generation_files(path, locking=True):
    """Absolute paths of the other files whose datasets ``path`` links to (sorted).

    ``locking=False`` reads without HDF5's file lock: a file another process may be
    about to open for writing (its read lock would make that open fail).
    """
    folder = os.path.dirname(os.path.abspath(path))
    found = set()
    with h5py.File(path, "r", locking=locking) as f:
        for _, link in _walk_links(f):
            if isinstance(link, h5py.ExternalLink):
                name = link.filename
                if not os.path.exists(name):  # HDF5's fallback: the name beside the file
                    name = os.path.join(folder, os.path.basename(name))
                found.add(os.path.abspath(name))
    return sorted(found)


def _copy_attrs(src, dst):
    """Every attribute of ``src`` onto ``dst``, with its stored type (fixed strings stay)."""
    for key in src.attrs:
        dst.attrs.create(key, src.attrs[key], dtype=src.attrs.get_id(key).dtype)


def temporary_name(path):
    """The temporary this process writes beside ``path``: ``path.tmp-HOST-PID`` (the name
    :func:`remove_stale_temporaries` and the fold's writer check read)."""
    return f"{path}.tmp-{socket.gethostname()}-{os.getpid()}"


def consolidate(path, out):
    """Write ``out``: one self-contained HDF5 file with every dataset of ``path`` in it.

    Written to a temporary beside ``out`` and renamed over it (synced first), so
    ``out`` is whole or untouched; ``out`` may be ``path`` itself.
    """
    tmp = temporary_name(out)
    try:
        with h5py.File(path, "r") as src, h5py.File(tmp, "w") as dst:
            _copy_attrs(src, dst)
            for name in src:
                src.copy(name, dst, name=name, expand_external=True)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


# A temporary FILE.tmp-HOST-PID and a generation FILE.grp-HOST-PID-TOKEN name their
# writer; a writer is "gone" when it ran on this host and no process PID lives here.

def writer_state(host, pid):
    """'gone', 'alive' (a live process PID on this host) or 'elsewhere' (another host)."""
    if host != socket.gethostname():
        return "elsewhere"
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return "gone"
    except PermissionError:  # alive, someone else's
        return "alive"
    return "alive"


def _temporaries(path):
    """[(name, host, pid)] of the writers' temporaries beside ``path``."""
    folder, base = os.path.split(os.path.abspath(path))
    prefix = f"{base}.tmp-"
    out = []
    for name in os.listdir(folder):
        host, _, pid = name[len(prefix):].rpartition("-")
        if name.startswith(prefix) and host and pid.isdigit():
            out.append((os.path.join(folder, name), host, pid))
    return out


def remove_stale_temporaries(path):
    """Delete ``path.tmp-HOST-PID`` files left by killed writers on this host.

    Only this host's files whose process is gone: a temporary of a writer on
    another node (shared file system) or of a live process is left alone.
    """
    for name, host, pid in _temporaries(path):
        if writer_state(host, pid) == "gone":
            try:
                os.remove(name)
            except FileNotFoundError:
                pass


def _generations(path):
    """[(name, host, pid)] of the files ``path.grp-HOST-PID-TOKEN`` (and ``.part``) beside it."""
    folder, base = os.path.split(os.path.abspath(path))
    prefix = base + GENERATION_MARK
    out = []
    for name in sorted(os.listdir(folder)):
        if not name.startswith(prefix):
            continue
        host, pid = None, None
        parts = name[len(prefix):].removesuffix(".part").rsplit("-", 2)
        if len(parts) == 3 and parts[1].isdigit():
            host, pid = parts[0], parts[1]
        out.append((os.path.join(folder, name), host, pid))
    return out


def _hdf5_beside(path):
    """The HDF5 files in the folder of ``path`` other than ``path`` (absolute paths)."""
    folder = os.path.dirname(os.path.abspath(path))
    out = []
    for name in sorted(os.listdir(folder)):
        full = os.path.join(folder, name)
        try:
            if full != os.path.abspath(path) and os.path.isfile(full) and h5py.is_hdf5(full):
                out.append(full)
        except OSError:
            pass
    return out


def _links_of(name):
    """The generation files another file of the folder links to, read without a lock: it
    may be another job's temporary or snapshot file, which its writer reopens "r+"."""
    try:
        return set(generation_files(name, locking=False))
    except (OSError, KeyError, ValueError):  # half written, or not ours: nothing we can see
        return set()


def _sort_out(path, candidates, path_links):
    """(removable, kept: name -> why) of the generation files of ``path``.

    ``candidates`` may go unless a file that stays links to it: ``path`` (through
    ``path_links``) or any other HDF5 file in the folder (a copy, a live writer's
    temporary, another file's generations), repeated until no removal breaks a
    link of a file that stays.
    """
    dead = {name for name, host, pid in _temporaries(path) if writer_state(host, pid) == "gone"}
    links = {f: _links_of(f) for f in _hdf5_beside(path) if f not in dead}
    remove = set(candidates)
    while True:
        holders = {}
        for name in path_links:
            holders.setdefault(name, os.path.basename(path))
        for f, targets in links.items():
            if f not in remove:
                for name in targets:
                    holders.setdefault(name, os.path.basename(f))
        still = remove - set(holders)
        if still == remove:
            break
        remove = still
    kept = {}
    for name, host, pid in _generations(path):
        if name in remove:
            continue
        if name in holders:
            kept[name] = f"{holders[name]} links to it"
        else:
            state = writer_state(host, pid) if host else "unknown"
            kept[name] = {"alive": f"its writer (PID {pid}) is alive",
                          "elsewhere": f"its writer ran on another host ({host})",
                          "unknown": "its name does not say its writer"}.get(state, state)
    return sorted(remove), kept


def _gone(path):
    """The generation files whose writer has finished: gone, or this very process (which
    is not writing while it sorts them out)."""
    return {g for g, host, pid in _generations(path) if host and (
        writer_state(host, pid) == "gone" or host == socket.gethostname()
        and int(pid) == os.getpid())}


def stale_generation_files(path):
    """(stale, kept: name -> why) of the generation files ``path.grp-*`` beside ``path``.

    Stale: its writer is gone (it ran on this host, no process of its PID is
    alive, or it is this process) and no file that stays links to it: not ``path``, not a writer's
    temporary, not any other HDF5 file in the folder (a copy of ``path``, an
    older generation, repeated until nothing left links to a removed file).
    That is what a writer killed between keeping a generation and its rename
    leaves, and the data of a group replaced with ``--force`` once nothing
    links to it.
    """
    return _sort_out(path, _gone(path), set(generation_files(path)))


def consolidate_file(path, prune=False, dry_run=False):
    """Fold every generation file into ``path`` (atomically), then remove what is unneeded.

    ``path`` is rewritten as one self-contained file through a temporary and a
    rename (a kill before the rename leaves it as it was); only after the
    rename are its former generation files removed, with the stale ones
    (:func:`stale_generation_files`), except any that another HDF5 file in
    the folder still links to. ``prune``: remove only the stale ones, fold
    nothing (safe beside a live writer). ``dry_run``: change nothing, report
    what would be done. Refused (InputError) for a missing or foreign file,
    and the fold while a writer's temporary of a live process (or of another
    host) is beside it. Returns a dict:
    ``folded`` (the generation files it needed), ``removed``, ``kept`` (name ->
    why).
    """
    open_result(path).close()
    busy = [name for name, host, pid in _temporaries(path) if writer_state(host, pid) != "gone"]
    if busy and not (dry_run or prune):
        raise InputError(f"{path}: a writer is adding to it ({', '.join(busy)}); consolidate "
                         "when it has finished (or remove the temporary if its writer on "
                         "another host is gone)")
    needed = generation_files(path)
    folded = [] if prune else needed
    if prune:
        remove, kept = stale_generation_files(path)
    else:  # after the fold, path links to nothing: its generations go unless others need them
        own = {g for g, _, _ in _generations(path)}
        remove, kept = _sort_out(path, _gone(path) | (set(needed) & own), set())
    report = dict(folded=folded, removed=remove, kept=kept)
    if dry_run:
        return report
    remove_stale_temporaries(path)
    if folded:
        consolidate(path, path)
        open_result(path).close()  # the new file reads on its own before anything goes
    for name in remove:
        try:
            os.remove(name)
        except FileNotFoundError:
            pass
    return report

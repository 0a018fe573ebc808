"""Generation files: how an update of a result file appears whole without copying it.

A group added to an existing result file is not copied with the rest of the
file. The previous version is kept as an immutable generation file
``FILE.grp-<token>`` beside it (a hard link, no copy: :func:`keep_generation`),
and the new FILE (a temporary ``FILE.tmp-HOST-PID`` until it is renamed,
:func:`temporary_name`) holds the new group's data and HDF5 external links to
the datasets of the older generations (:func:`write_link_index`); h5py follows
them transparently. The MPI side of that, the collective write and the rename,
is ``granmpi.io.hdf5.atomic_h5``.

:func:`generation_files` lists the files a result file needs,
:func:`consolidate` writes one self-contained copy, :func:`consolidate_file`
folds them into the file itself (``granmpi consolidate``, and the end of every
writing command), :func:`stale_generation_files` lists those nothing needs (a
killed writer's) and :func:`remove_stale_temporaries` removes the temporaries
of killed writers. h5py only, no MPI: rank 0 calls these.
"""

import os
import shutil
import socket
import time

import h5py

from ..errors import InputError
from .schema import GENERATION_MARK, open_result, walk_links

__all__ = ["generation_files", "copy_attrs", "temporary_name", "keep_generation",
           "write_link_index", "consolidate", "writer_state", "remove_stale_temporaries",
           "stale_generation_files", "consolidate_file"]


def generation_files(path, locking=True):
    """Absolute paths of the other files whose datasets ``path`` links to (sorted).

    ``locking=False`` reads without HDF5's file lock: a file another process may be
    about to open for writing (its read lock would make that open fail).
    """
    folder = os.path.dirname(os.path.abspath(path))
    found = set()
    with h5py.File(path, "r", locking=locking) as f:
        for _, link in walk_links(f):
            if isinstance(link, h5py.ExternalLink):
                name = link.filename
                if not os.path.exists(name):  # HDF5's fallback: the name beside the file
                    name = os.path.join(folder, os.path.basename(name))
                found.add(os.path.abspath(name))
    return sorted(found)


def copy_attrs(src, dst):
    """Every attribute of ``src`` onto ``dst``, with its stored type (fixed strings stay)."""
    for key in src.attrs:
        dst.attrs.create(key, src.attrs[key], dtype=src.attrs.get_id(key).dtype)


def temporary_name(path):
    """The temporary this process writes beside ``path``: ``path.tmp-HOST-PID`` (the name
    :func:`remove_stale_temporaries` and the fold's writer check read)."""
    return f"{path}.tmp-{socket.gethostname()}-{os.getpid()}"


def keep_generation(path):
    """Give the current ``path`` a second, permanent name beside it; returns that name."""
    name = (f"{path}{GENERATION_MARK}{socket.gethostname()}-{os.getpid()}-"
            f"{time.time_ns():x}")
    try:
        os.link(path, name)
    except OSError:  # no hard links here: a copy, complete before it gets its name
        shutil.copyfile(path, name + ".part")
        os.replace(name + ".part", name)
    return name


def write_link_index(generation, tmp):
    """Write ``tmp``: the groups and attributes of ``generation``, links to its datasets.

    A dataset stored in ``generation`` becomes an external link to it (by
    absolute path; HDF5 falls back to the same name beside the file when the
    folder has moved); a link of ``generation`` is copied as it is, so every
    link points straight at the file that holds the data.
    """
    target = os.path.abspath(generation)
    with h5py.File(generation, "r") as old, h5py.File(tmp, "w") as new:
        _mirror_as_links(old, new, target)


def _mirror_as_links(old, new, target):
    """Copy the groups and attributes of ``old`` into ``new``, its datasets as external
    links to ``target`` and its links as they are."""
    copy_attrs(old, new)
    for name in old:
        link = old.get(name, getlink=True)
        if isinstance(link, h5py.ExternalLink):
            new[name] = h5py.ExternalLink(link.filename, link.path)
        elif isinstance(link, h5py.SoftLink):
            new[name] = h5py.SoftLink(link.path)
        elif isinstance(old[name], h5py.Group):
            _mirror_as_links(old[name], new.create_group(name), target)
        else:
            new[name] = h5py.ExternalLink(target, old[name].name)


def consolidate(path, out):
    """Write ``out``: one self-contained HDF5 file with every dataset of ``path`` in it.

    Written to a temporary beside ``out`` and renamed over it (synced first), so
    ``out`` is whole or untouched; ``out`` may be ``path`` itself.
    """
    tmp = temporary_name(out)
    try:
        with h5py.File(path, "r") as src, h5py.File(tmp, "w") as dst:
            copy_attrs(src, dst)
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


def _writer_temporaries(path):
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
    for name, host, pid in _writer_temporaries(path):
        if writer_state(host, pid) == "gone":
            try:
                os.remove(name)
            except FileNotFoundError:
                pass


def _named_generations(path):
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


def _linked_generations(name):
    """The generation files another file of the folder links to, read without a lock: it
    may be another job's temporary or snapshot file, which its writer reopens "r+"."""
    try:
        return set(generation_files(name, locking=False))
    except (OSError, KeyError, ValueError):  # half written, or not ours: nothing we can see
        return set()


def _removable_generations(path, candidates, path_links):
    """(removable, kept: name -> why) of the generation files of ``path``.

    ``candidates`` may go unless a file that stays links to it: ``path`` (through
    ``path_links``) or any other HDF5 file in the folder (a copy, a live writer's
    temporary, another file's generations), repeated until no removal breaks a
    link of a file that stays.
    """
    dead = {name for name, host, pid in _writer_temporaries(path)
            if writer_state(host, pid) == "gone"}
    links = {f: _linked_generations(f) for f in _hdf5_beside(path) if f not in dead}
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
    for name, host, pid in _named_generations(path):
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


def _finished_generations(path):
    """The generation files whose writer has finished: gone, or this very process (which
    is not writing while it sorts them out)."""
    return {g for g, host, pid in _named_generations(path) if host and (
        writer_state(host, pid) == "gone" or host == socket.gethostname()
        and int(pid) == os.getpid())}


def stale_generation_files(path):
    """(stale, kept: name -> why) of the generation files ``path.grp-*`` beside ``path``.

    Stale: its writer is gone (it ran on this host, no process of its PID is
    alive, or it is this process) and no file that stays links to it: not
    ``path``, not a writer's temporary, not any other HDF5 file in the folder
    (a copy of ``path``, an older generation, repeated until nothing left links
    to a removed file).
    That is what a writer killed between keeping a generation and its rename
    leaves, and the data of a group replaced with ``--force`` once nothing
    links to it.
    """
    return _removable_generations(path, _finished_generations(path), set(generation_files(path)))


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
    busy = [name for name, host, pid in _writer_temporaries(path)
            if writer_state(host, pid) != "gone"]
    if busy and not (dry_run or prune):
        raise InputError(f"{path}: a writer is adding to it ({', '.join(busy)}); consolidate "
                         "when it has finished (or remove the temporary if its writer on "
                         "another host is gone)")
    needed = generation_files(path)
    folded = [] if prune else needed
    if prune:
        remove, kept = stale_generation_files(path)
    else:  # after the fold, path links to nothing: its generations go unless others need them
        own = {g for g, _, _ in _named_generations(path)}
        remove, kept = _removable_generations(
            path, _finished_generations(path) | (set(needed) & own), set())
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

"""granmpi's HDF5 writes and MPI reads: provenance, atomic collective writes, packings,
modes, result groups and checkpoints.

Layout (schema version 1; ``docs/schema.md`` documents every field;
``granmpi.io.schema`` holds the names, versions and MPI-free checks):

- root attributes: ``schema``, ``schema_version``, ``granmpi_version``,
  ``git_hash``, ``petsc4py_version``, ``slepc4py_version``, ``mpi_library``,
  ``h5py_version``, ``numpy_version``, ``n_ranks``, ``command``, ``created``;
- ``/packing/positions`` (N, 3) float64, ``/packing/box`` (3,) float64,
  ``/packing/contacts`` (M, 2) int64 with i < j, sorted; attributes on
  ``/packing`` give the parameters and the quality report.

Files are written collectively (every rank writes its own rows) into a
temporary file beside the target, and renamed only after every rank has
closed it, so a killed job never leaves a half-written or clobbered result.
A group added to an existing file does not copy the file: the previous
version stays as an immutable generation file beside it (a hard link) and
the new version links to its datasets (:func:`atomic_h5`;
``granmpi.io.generations``); the command folds them into one self-contained
file when it ends (``granmpi.stages.fold``).
"""

import datetime
import os
import shlex
import subprocess
import sys
from contextlib import contextmanager

import numpy as np
from mpi4py import MPI

from .. import __version__
from ..errors import InputError
from ..parallel import exscan_int

import h5py  # noqa: E402  (after granmpi set H5PY_ALWAYS_USE_MPI)

from .generations import (keep_generation, remove_stale_temporaries, temporary_name,  # noqa: E402
                          write_link_index)
from .schema import (SCHEMA, SCHEMA_VERSION, check_checkpoint_file,  # noqa: E402
                     check_snapshot_file, checkpoint_attrs, open_result, text)

__all__ = ["provenance", "check_output_path", "h5_open", "atomic_h5", "write_rows",
           "write_packing", "read_packing", "check_group_free", "write_modes", "write_group",
           "read_mode_vectors", "read_modes_hessian", "read_modes_for", "check_checkpoint",
           "check_same_config"]


def _git_hash():
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        out = subprocess.run(["git", "-C", here, "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=10)
        return out.stdout.strip() if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def provenance(comm, command=None):
    """Attributes that make a file describe where it came from (collective-safe)."""
    def version(module):
        try:
            return __import__(module).__version__
        except ImportError:
            return "not installed"

    info = dict(
        schema=SCHEMA,
        schema_version=SCHEMA_VERSION,
        granmpi_version=__version__,
        git_hash=_git_hash(),
        petsc4py_version=version("petsc4py"),
        slepc4py_version=version("slepc4py"),
        mpi_library=MPI.Get_library_version().replace("\x00", "").strip().splitlines()[0],
        h5py_version=h5py.__version__,
        numpy_version=np.__version__,
        n_ranks=comm.Get_size(),
        command=command if command is not None else shlex.join(sys.argv),
        created=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    )
    return comm.bcast(info, root=0)  # identical on every rank


def check_output_path(comm, path, force):
    """Refuse to overwrite an existing file without ``force``; check the folder."""
    problem = None
    if comm.Get_rank() == 0:
        folder = os.path.dirname(os.path.abspath(path))
        if os.path.exists(path) and not force:
            problem = f"output file {path} exists; pass --force to overwrite it"
        elif not os.path.isdir(folder):
            problem = f"output folder {folder} does not exist"
        elif not os.access(folder, os.W_OK):
            problem = f"output folder {folder} is not writable"
    problem = comm.bcast(problem, root=0)
    if problem:
        raise InputError(problem)


def h5_open(comm, path, mode):
    """``h5py.File(path, mode)`` opened by every rank of ``comm`` (the mpio driver on more
    than one rank)."""
    if comm.Get_size() > 1:
        return h5py.File(path, mode, driver="mpio", comm=comm)
    return h5py.File(path, mode)


@contextmanager
def atomic_h5(comm, path, update=False):
    """Open an HDF5 file for a collective write that appears whole or not at all.

    A new file is written to a temporary name beside ``path`` and renamed over
    it once every rank has closed it. With ``update`` the temporary starts as
    the next version of ``path`` without a copy of its data: rank 0 keeps the
    current file as an immutable generation file ``path.grp-<token>`` (a hard
    link; a copy where the file system has none) and writes to the temporary
    its groups and attributes and an external link to each of its datasets.
    What the caller creates is written into the temporary itself; deleting a
    group only unlinks it. Read through ``f`` only what the caller created
    (the linked datasets would be opened for writing): read the rest before.
    A kill at any moment leaves ``path`` as it was or the complete new version.
    """
    tmp = generation = None
    if comm.Get_rank() == 0:
        remove_stale_temporaries(path)
        tmp = temporary_name(path)
        if update:
            generation = keep_generation(path)
            write_link_index(generation, tmp)
    tmp = comm.bcast(tmp, root=0)
    ok = False
    try:
        with h5_open(comm, tmp, "r+" if update else "w") as f:
            yield f
        ok = True
    finally:
        ok = comm.allreduce(ok, op=MPI.LAND)  # written on every rank
        comm.Barrier()
        if comm.Get_rank() == 0:
            if ok:
                os.replace(tmp, path)
            else:
                for name in (tmp, generation):
                    if name and os.path.exists(name):
                        os.remove(name)
        comm.Barrier()


def write_rows(comm, group, name, local, total_rows, dtype=np.float64):
    """Collective write of every rank's rows (in rank order) into one new dataset."""
    local = np.asarray(local, dtype=dtype)
    start = exscan_int(comm, len(local))
    dset = group.create_dataset(name, shape=(total_rows,) + local.shape[1:], dtype=dtype)
    if comm.Get_size() > 1:
        with dset.collective:
            dset[start:start + len(local)] = local
    elif len(local):
        dset[start:start + len(local)] = local
    return dset


def write_packing(comm, path, packing, force=False, command=None):
    """Write a packing as a new granmpi file (collective, atomic)."""
    check_output_path(comm, path, force)
    info = provenance(comm, command)
    with atomic_h5(comm, path) as f:
        for key, value in info.items():
            f.attrs[key] = value
        g = f.create_group("packing")
        write_rows(comm, g, "positions", packing.positions, packing.n, np.float64)
        g.create_dataset("box", data=np.asarray(packing.box, dtype=np.float64))
        order = np.lexsort((packing.contacts[:, 1], packing.contacts[:, 0]))
        write_rows(comm, g, "contacts", packing.contacts[order], packing.n_contacts, np.int64)
        for key in sorted(packing.attrs):
            g.attrs[key] = packing.attrs[key]


def read_packing(comm, path):
    """Read a packing: this rank's contiguous range of particles and its contacts."""
    from ..decomposition import ownership_range
    from ..packing import Packing

    error = None
    if comm.Get_rank() == 0:
        try:
            open_result(path).close()
        except InputError as exc:
            error = str(exc)
    error = comm.bcast(error, root=0)
    if error:
        raise InputError(error)
    with h5_open(comm, path, "r") as f:
        g = f["packing"]
        n = g["positions"].shape[0]
        lo, hi = ownership_range(n, comm.Get_size(), comm.Get_rank())
        positions = g["positions"][lo:hi]
        box = g["box"][...]
        contacts = g["contacts"][...]
        attrs = {k: (v.item() if hasattr(v, "item") else v) for k, v in g.attrs.items()}
    mine = (contacts[:, 0] >= lo) & (contacts[:, 0] < hi)
    return Packing(comm, box, positions, lo, n, contacts[mine], len(contacts), attrs)


def check_group_free(comm, path, groups, force):
    """Refuse to replace existing result groups of ``path`` without ``force``."""
    problem = None
    if comm.Get_rank() == 0:
        with open_result(path) as f:
            present = [g for g in groups if g in f]
        if present and not force:
            problem = (f"{path} already holds /{', /'.join(present)}; pass --force to "
                       "replace them")
    problem = comm.bcast(problem, root=0)
    if problem:
        raise InputError(problem)


def _replace_group(f, name):
    if name in f:
        del f[name]
    return f.create_group(name)


def write_modes(comm, path, modes, moduli=None, store_vectors=False, command=None,
                hessian="unstressed"):
    """Add /modes (and /elastic) to a packing file (collective, atomic).

    ``hessian``: which Hessian the modes are of, 'unstressed' or 'stressed'.

    ``modes.vectors`` holds this rank's rows (K, 3 n_own) of the eigenvectors,
    written to ``/modes/eigenvectors`` (K, 3N) only with ``store_vectors``.
    """
    import json

    n_pairs = len(modes.eigenvalues)
    with atomic_h5(comm, path, update=True) as f:
        g = _replace_group(f, "modes")
        g.create_dataset("eigenvalues", data=np.asarray(modes.eigenvalues, dtype=np.float64))
        g.create_dataset("residuals", data=np.asarray(modes.residuals, dtype=np.float64))
        settings = {k: (v.tolist() if isinstance(v, np.ndarray) else v)
                    for k, v in modes.settings.items()}
        g.attrs["method"] = modes.method
        g.attrs["n_requested"] = int(settings.get("n_requested", n_pairs))
        g.attrs["n_converged"] = n_pairs
        g.attrs["settings"] = json.dumps(settings, sort_keys=True, default=str)
        g.attrs["hessian"] = hessian
        g.attrs["command"] = command if command is not None else shlex.join(sys.argv)
        if store_vectors:
            local = np.ascontiguousarray(modes.vectors, dtype=np.float64)
            n_dofs = comm.allreduce(local.shape[1])
            start = exscan_int(comm, local.shape[1])
            dset = g.create_dataset("eigenvectors", shape=(n_pairs, n_dofs), dtype=np.float64)
            if comm.Get_size() > 1:
                with dset.collective:
                    dset[:, start:start + local.shape[1]] = local
            elif local.size:
                dset[:, start:start + local.shape[1]] = local
        if moduli is not None:
            e = _replace_group(f, "elastic")
            for key, value in moduli.items():
                if np.ndim(value):
                    e.create_dataset(key, data=np.asarray(value))
                else:
                    e.attrs[key] = value


def write_group(comm, path, name, data=None, attrs=None, rows=None, new_file=False,
                command=None, kind=None):
    """Write (or replace) the group ``name`` of ``path`` atomically (collective).

    ``data``: datasets every rank holds whole (written once, identical); ``rows``:
    name -> (this rank's rows, total rows), written in rank order; ``attrs``:
    scalars and strings. ``new_file`` makes a fresh file with provenance
    (checkpoints), else the group is added to the existing granmpi file.
    ``kind`` (``md``, ``nonlinear``, ``exact``): the group is a checkpoint of
    that kind of run and carries its schema, version and kind.
    """
    with atomic_h5(comm, path, update=not new_file) as f:
        if new_file:
            for key, value in provenance(comm, command).items():
                f.attrs[key] = value
        elif name in f:
            del f[name]
        g = f.create_group(name)
        for key, value in (data or {}).items():
            g.create_dataset(key, data=np.asarray(value))
        for key, (local, total) in (rows or {}).items():
            local = np.asarray(local)
            write_rows(comm, g, key, local, total, local.dtype)
        for key, value in (attrs or {}).items():
            g.attrs[key] = value
        if kind is not None:
            g.attrs.update(checkpoint_attrs(kind))


def read_mode_vectors(comm, path, lo, hi):
    """(eigenvalues, this rank's columns 3lo..3hi of /modes/eigenvectors or None) (collective)."""
    with h5_open(comm, path, "r") as f:
        if "modes/eigenvalues" not in f:
            return None, None
        values = f["modes/eigenvalues"][...]
        if "modes/eigenvectors" not in f:
            return values, None
        return values, np.ascontiguousarray(f["modes/eigenvectors"][:, 3 * lo:3 * hi])


def read_modes_hessian(comm, path):
    """The ``hessian`` attribute of /modes ('unstressed' or 'stressed'), None without /modes."""
    with h5_open(comm, path, "r") as f:
        if "modes" not in f:
            return None
        return text(f["modes"].attrs.get("hessian", "unstressed"))


def read_modes_for(comm, path, packing, observe):
    """(eigenvalues, this rank's eigenvector columns) for a run that observes ``observe``.

    Either may be None; K_l ('modes' in observe) needs the stored vectors, and
    their absence is an InputError on every rank, before any work.
    """
    lo = packing.offset
    values, vectors = read_mode_vectors(comm, path, lo, lo + len(packing.positions))
    if "modes" in observe and vectors is None:
        raise InputError(
            f"{path} has no stored eigenvectors (/modes/eigenvectors), which K_l needs: "
            f"run 'granmpi modes {path} --store-vectors' first, or leave 'modes' out of "
            "--observe")
    return values, vectors


def check_checkpoint(comm, path, resume, force, kind=None, snapshots=None):
    """Refuse --resume without a checkpoint, and a fresh start over one without --force.

    With ``kind``, --resume also refuses, by name, a checkpoint (and the
    ``snapshots`` file it continues, when it exists) of another schema
    version or of another kind of run.
    """
    exists = comm.bcast(os.path.exists(path) if comm.Get_rank() == 0 else None, root=0)
    if resume and not exists:
        raise InputError(f"--resume: no checkpoint {path} to resume from")
    if resume and kind is not None:
        problem = None
        if comm.Get_rank() == 0:
            try:
                check_checkpoint_file(path, kind)
                if snapshots and os.path.exists(snapshots):
                    check_snapshot_file(snapshots, kind)
            except InputError as exc:
                problem = f"--resume: {exc}"
        problem = comm.bcast(problem, root=0)
        if problem:
            raise InputError(problem)
    if exists and not resume and not force:
        raise InputError(f"a checkpoint of an earlier run exists ({path}): pass --resume to "
                         "continue it or --force to start afresh")


def check_same_config(path, saved_json, mine_json):
    """InputError naming every parameter that differs between a checkpoint and this run."""
    import json

    saved, mine = json.loads(saved_json), json.loads(mine_json)
    differ = sorted(k for k in set(saved) | set(mine) if saved.get(k) != mine.get(k))
    if differ:
        raise InputError(
            f"--resume: the checkpoint {path} was made with other parameters ("
            + ", ".join(f"{k} = {saved.get(k)!r} there, {mine.get(k)!r} here" for k in differ)
            + ")")

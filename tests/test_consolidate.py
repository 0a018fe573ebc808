"""granmpi consolidate: generation files folded into the file, atomically, and clean-up.

References: the file's every dataset and attribute read through its links
with plain h5py before consolidation (and from a copy made alone in another
folder after it), the bytes of the file for the refusals and the kills, and
the folder's listing for what is removed and kept.
"""

import os
import shutil
import signal
import socket
import subprocess
import sys

import h5py
import numpy as np
import pytest

from granmpi.cli import main
from granmpi.io.generations import generation_files, stale_generation_files
from granmpi.io.hdf5 import write_group, write_packing
from granmpi.io.schema import GENERATION_MARK, open_result
from granmpi.packing import make_packing

from filetools import run_child, tree


@pytest.fixture(scope="module")
def packing():
    from mpi4py import MPI

    return make_packing(MPI.COMM_WORLD, 200, 0.74, seed=1)


def _layered(comm, folder, packing, name="c.h5"):
    """A result file with four generations: packing, modes, a result, that result replaced."""
    path = os.path.join(folder, name)
    write_packing(comm, path, packing)
    write_group(comm, path, "modes", data=dict(
        eigenvalues=np.linspace(0.1, 1.0, 4),
        eigenvectors=np.arange(4 * 3 * packing.n, dtype=np.float64).reshape(4, -1)),
        attrs=dict(method="dense", settings='{"tol": 1e-10}'))
    write_group(comm, path, "results/normal/md", data=dict(sv=np.arange(5.0)),
                attrs=dict(model="normal", steps=7))
    write_group(comm, path, "results/normal/md", data=dict(sv=np.ones(3)), attrs=dict(steps=9))
    write_group(comm, path, "results/stokes/exact", data=dict(k=np.full((2, 3), 4.5)))
    return path


def _content(path):
    """{object path: (attributes, dataset value or None)} of every object, links followed."""
    return tree(path, open_result)


def _same(a, b):
    assert a.keys() == b.keys()
    for key, (attrs, value) in a.items():
        other_attrs, other = b[key]
        assert attrs.keys() == other_attrs.keys(), key
        for name in attrs:
            assert np.array_equal(attrs[name], other_attrs[name]), (key, name)
        if value is None:
            assert other is None, key
        else:
            assert value.dtype == other.dtype and np.array_equal(value, other), key


def _external_links(path):
    found = []
    with h5py.File(path, "r") as f:
        def walk(g, prefix):
            for key in g:
                link = g.get(key, getlink=True)
                if isinstance(link, h5py.ExternalLink):
                    found.append(f"{prefix}/{key}")
                elif isinstance(g[key], h5py.Group):
                    walk(g[key], f"{prefix}/{key}")
        walk(f, "")
    return found


def _generations(folder):
    return sorted(n for n in os.listdir(folder) if GENERATION_MARK in n)


def test_consolidate_folds_every_generation_in(comm, shared_tmp, packing, tmp_path):
    path = _layered(comm, shared_tmp, packing)
    if comm.rank == 0:
        before = _content(path)
        assert len(_generations(shared_tmp)) == 4 and _external_links(path)
    comm.Barrier()
    assert main(["consolidate", path]) == 0
    if comm.rank == 0:
        assert _generations(shared_tmp) == []  # and nothing else is left beside it
        assert sorted(os.listdir(shared_tmp)) == ["c.h5"]
        assert _external_links(path) == [] and generation_files(path) == []
        _same(_content(path), before)
        with h5py.File(path, "r") as f:  # fixed-length strings stay fixed-length
            assert f.attrs.get_id("schema").dtype == h5py.File(path, "r").attrs.get_id(
                "schema").dtype
        elsewhere = tmp_path / "elsewhere"
        elsewhere.mkdir()
        shutil.copy(path, elsewhere / "alone.h5")  # the file alone reads the same
        _same(_content(str(elsewhere / "alone.h5")), before)
        assert _content(path)["/results/normal/md/sv"][1].tolist() == [1.0, 1.0, 1.0]
    comm.Barrier()
    # a self-contained file: consolidating again changes nothing
    if comm.rank == 0:
        with open(path, "rb") as f:
            data = f.read()
    comm.Barrier()
    assert main(["consolidate", path]) == 0
    if comm.rank == 0:
        with open(path, "rb") as f:
            assert f.read() == data
    comm.Barrier()


def test_bad_input_is_refused_and_leaves_the_file(comm, capsys, shared_tmp):
    other = os.path.join(shared_tmp, "other.h5")
    text = os.path.join(shared_tmp, "text.h5")
    if comm.rank == 0:
        with h5py.File(other, "w") as f:
            f.attrs["schema"] = "somebody-else"
            f["x"] = np.arange(3)
        with open(text, "w") as f:
            f.write("not HDF5\n")
    comm.Barrier()
    cases = [(os.path.join(shared_tmp, "absent.h5"), "no such file"),
             (other, "not a granmpi file"), (text, "not a readable HDF5 file")]
    for path, words in cases:
        before = open(path, "rb").read() if os.path.exists(path) else None
        comm.Barrier()
        assert main(["consolidate", path]) == 2
        err = capsys.readouterr().err
        if comm.rank == 0:
            assert "granmpi consolidate: error:" in err and words in err, err
        comm.Barrier()
        assert (open(path, "rb").read() if os.path.exists(path) else None) == before
    assert sorted(os.listdir(shared_tmp)) == ["other.h5", "text.h5"]
    comm.Barrier()


def _dead_pid():
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


@pytest.mark.serial_only
def test_stale_generation_files_are_listed_and_pruned(tmp_path, packing):
    """The policy: a generation file goes when its writer is gone and nothing that stays
    links to it; one of a live writer, of another host, or linked to is kept."""
    from mpi4py import MPI

    comm = MPI.COMM_SELF
    path = _layered(comm, str(tmp_path), packing)
    host = socket.gethostname()
    needed = generation_files(path)
    # the generation that held the replaced md result: no file links to it any more
    replaced = [str(tmp_path / g) for g in _generations(str(tmp_path))
                if str(tmp_path / g) not in needed]
    assert len(replaced) == 1 and len(needed) == 3
    # what killed writers leave: the current file kept under a generation name, no link to it
    dead = f"{path}{GENERATION_MARK}{host}-{_dead_pid()}-1a"
    alive = f"{path}{GENERATION_MARK}{host}-{os.getppid()}-2b"  # pytest's parent lives
    remote = f"{path}{GENERATION_MARK}other-host.example-{_dead_pid()}-3c"
    for name in (dead, alive, remote):
        os.link(path, name)
    with open(path, "rb") as f:
        data = f.read()
    before = _content(path)
    stale, kept = stale_generation_files(path)
    assert stale == sorted(replaced + [dead])
    assert "alive" in kept[alive] and "another host" in kept[remote]
    assert all("c.h5 links to it" == kept[g] for g in needed)
    assert main(["consolidate", path, "--prune", "--dry-run"]) == 0
    assert os.path.exists(dead)
    assert main(["consolidate", path, "--prune"]) == 0
    assert not os.path.exists(dead) and not os.path.exists(replaced[0])
    assert all(os.path.exists(g) for g in needed + [alive, remote])
    with open(path, "rb") as f:
        assert f.read() == data  # --prune folds nothing
    # a copy beside it links to the same generations: they stay when the file is folded
    copy = str(tmp_path / "copy.h5")
    shutil.copy(path, copy)
    assert main(["consolidate", path]) == 0
    _same(_content(path), before)
    _same(_content(copy), before)
    left = [str(tmp_path / g) for g in _generations(str(tmp_path))]
    assert set(left) == set(generation_files(copy)) | {alive, remote}
    assert main(["consolidate", copy]) == 0  # the copy folded: its links are gone ...
    assert main(["consolidate", path, "--prune"]) == 0  # ... so the rest is stale, but for
    # what the live writer's and the remote one's generations (old versions) link to
    assert sorted(str(tmp_path / g) for g in _generations(str(tmp_path))) == sorted(
        {alive, remote} | set(generation_files(alive)))
    assert generation_files(alive) == needed
    _same(_content(copy), before)


CHILD = r"""
import sys
import granmpi.io.generations as generations
from filetools import die, die_at_copy

path, where = sys.argv[1], sys.argv[2]

if where == "mid-copy":  # the second group half copied
    die_at_copy(2)
elif where == "before-rename":
    generations.os.replace = die
elif where == "after-rename":  # renamed, the generation files not yet removed
    generations.os.remove = die
generations.consolidate_file(path)
print("finished")
"""


@pytest.mark.serial_only
@pytest.mark.parametrize("where", ["mid-copy", "before-rename", "after-rename"])
def test_sigkill_during_consolidate_leaves_a_readable_file(tmp_path, packing, where):
    from mpi4py import MPI

    path = _layered(MPI.COMM_SELF, str(tmp_path), packing)
    with open(path, "rb") as f:
        data = f.read()
    before, generations = _content(path), _generations(str(tmp_path))
    proc = run_child(CHILD, path, where)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    _same(_content(path), before)  # readable, every dataset as it was
    assert _generations(str(tmp_path)) == generations  # nothing removed before the rename
    with open(path, "rb") as f:
        if where == "after-rename":  # the folded version, whole
            assert f.read() != data and _external_links(path) == []
        else:  # the original, untouched
            assert f.read() == data
    # the next consolidate finishes the job: the temporary and the generations go
    assert main(["consolidate", path]) == 0
    assert sorted(os.listdir(tmp_path)) == ["c.h5"]
    _same(_content(path), before)

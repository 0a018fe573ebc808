"""The file schema: self-description, refusal of foreign files, atomic writes."""

import os

import h5py
import numpy as np
import pytest

from granmpi.errors import InputError
from granmpi.io.hdf5 import atomic_h5, read_packing, write_group, write_packing
from granmpi.io.schema import open_result
from granmpi.packing import make_packing

from filetools import run_child, tree


@pytest.fixture(scope="module")
def packing():
    from mpi4py import MPI

    return make_packing(MPI.COMM_WORLD, 200, 0.74, seed=1)


def _on_root(comm, fn):
    if comm.rank == 0:
        fn()
    comm.Barrier()


def test_round_trip(comm, shared_tmp, packing):
    path = os.path.join(shared_tmp, "p.h5")
    write_packing(comm, path, packing)
    back = read_packing(comm, path)
    assert back.n == packing.n and back.offset == packing.offset
    assert np.array_equal(back.positions, packing.positions)
    assert comm.allreduce(len(back.contacts)) == packing.n_contacts
    assert back.attrs["q6"] == packing.attrs["q6"]


def test_foreign_truncated_and_incomplete_files_are_refused(comm, shared_tmp, packing):
    good = os.path.join(shared_tmp, "good.h5")
    write_packing(comm, good, packing)
    cases = {}

    def make():
        with h5py.File(os.path.join(shared_tmp, "other.h5"), "w") as f:
            f.attrs["schema"] = "somebody-else"
        with h5py.File(os.path.join(shared_tmp, "future.h5"), "w") as f:
            f.attrs["schema"], f.attrs["schema_version"] = "granmpi", 99
        with open(good, "rb") as src, open(os.path.join(shared_tmp, "cut.h5"), "wb") as dst:
            dst.write(src.read()[: os.path.getsize(good) // 2])
        nocontacts = os.path.join(shared_tmp, "nocontacts.h5")
        with h5py.File(good, "r") as src, h5py.File(nocontacts, "w") as f:
            for k, v in src.attrs.items():
                f.attrs[k] = v
            src.copy("packing/positions", f, "packing/positions")
            src.copy("packing/box", f, "packing/box")

    _on_root(comm, make)
    cases = {"other.h5": "not a granmpi file", "future.h5": "schema version 99",
             "cut.h5": "not a readable HDF5 file", "nocontacts.h5": "/packing/contacts",
             "absent.h5": "no such file"}
    for name, words in cases.items():
        with pytest.raises(InputError, match=words.replace("/", ".")):
            read_packing(comm, os.path.join(shared_tmp, name))
    if comm.rank == 0:
        with pytest.raises(InputError, match="schema version"):
            open_result(os.path.join(shared_tmp, "future.h5"))


def test_failed_write_leaves_previous_file_intact(comm, shared_tmp, packing):
    path = os.path.join(shared_tmp, "p.h5")
    write_packing(comm, path, packing)
    with open(path, "rb") as f:
        before = f.read()
    comm.Barrier()
    with pytest.raises(RuntimeError):
        with atomic_h5(comm, path) as f:
            f.create_group("half")
            raise RuntimeError("killed half way")
    with open(path, "rb") as f:
        assert f.read() == before
    assert [n for n in os.listdir(shared_tmp) if ".tmp-" in n] == []


# -- adding a group to an existing file: no copy, and a kill leaves old or new

def _big_file(comm, folder, packing, name="big.h5", rows=2000):
    """A packing file with a large /modes/eigenvectors (rows x 3N)."""
    path = os.path.join(folder, name)
    write_packing(comm, path, packing)
    write_group(comm, path, "modes", data=dict(
        eigenvectors=np.arange(rows * 3 * packing.n, dtype=np.float64).reshape(rows, -1)))
    return path


def test_adding_a_group_copies_no_other_dataset(comm, shared_tmp, packing):
    from granmpi.io.generations import consolidate, generation_files

    path = _big_file(comm, shared_tmp, packing)
    big = os.path.getsize(path)
    inode = os.stat(path).st_ino
    assert big > 2000 * 3 * packing.n * 8  # the eigenvectors are in the file itself
    comm.Barrier()
    write_group(comm, path, "results/normal/md", data=dict(kinetic_energy=np.arange(7.0)),
                attrs=dict(model="normal"))
    # the new version holds the new group and links; the previous one is kept, not copied
    assert os.path.getsize(path) < 100_000
    kept = generation_files(path)
    assert [os.stat(g).st_ino for g in kept].count(inode) == 1
    assert os.path.getsize(path) + sum(os.path.getsize(g) for g in kept) < 3 * big
    with h5py.File(path, "r") as f:  # plain h5py reads through the links
        link = f["modes"].get("eigenvectors", getlink=True)
        assert isinstance(link, h5py.ExternalLink)
        assert f["modes/eigenvectors"][3, 5] == 3 * 3 * packing.n + 5
        assert f["results/normal/md/kinetic_energy"][()].tolist() == list(range(7))
        assert f["results/normal/md"].attrs["model"] == "normal"
        assert f.attrs["schema"] == "granmpi" and f.attrs["n_ranks"] == comm.size
    back = read_packing(comm, path)
    assert np.array_equal(back.positions, packing.positions)
    # replacing a group, then a self-contained copy with the same content
    write_group(comm, path, "results/normal/md", data=dict(kinetic_energy=np.ones(2)))
    if comm.rank == 0:
        one = os.path.join(shared_tmp, "one.h5")
        consolidate(path, one)
        assert generation_files(one) == []
        with h5py.File(one, "r") as f, h5py.File(path, "r") as g:
            assert f["results/normal/md/kinetic_energy"][()].tolist() == [1.0, 1.0]
            assert np.array_equal(f["modes/eigenvectors"][()], g["modes/eigenvectors"][()])
            assert np.array_equal(f["packing/contacts"][()], g["packing/contacts"][()])
            assert dict(f["packing"].attrs).keys() == dict(g["packing"].attrs).keys()
    comm.Barrier()


@pytest.mark.serial_only
def test_a_moved_folder_still_reads(tmp_path, packing):
    from mpi4py import MPI

    comm = MPI.COMM_SELF
    first = tmp_path / "first"
    first.mkdir()
    path = _big_file(comm, str(first), packing, rows=3)
    write_group(comm, path, "results/stokes/exact", data=dict(sv=np.arange(3.0)))
    moved = tmp_path / "moved"
    os.rename(first, moved)  # the absolute links now miss: HDF5 looks beside the file
    with open_result(str(moved / "big.h5")) as f:
        assert f["modes/eigenvectors"].shape == (3, 3 * packing.n)
        assert np.array_equal(f["packing/positions"][()], packing.positions)
        assert f["results/stokes/exact/sv"][()].tolist() == [0.0, 1.0, 2.0]


CHILD = r"""
import os, sys
import numpy as np
import h5py
import granmpi.io.hdf5 as io
from mpi4py import MPI
from filetools import die, die_after

path, where = sys.argv[1], sys.argv[2]
comm = MPI.COMM_SELF

if where == "after-link":
    io.keep_generation = die_after(io.keep_generation)
elif where == "after-index":
    io.write_link_index = die_after(io.write_link_index)
elif where == "before-rename":
    io.os.replace = die
elif where == "after-rename":
    io.os.replace = die_after(os.replace)
if where == "loop":  # add groups until killed, each 2 MB of its own number
    with h5py.File(path, "r") as f:
        start = len(f.get("results", {}))
    print("ready", flush=True)  # the imports are done: the parent's clock starts here
    for i in range(start, 10_000):
        io.write_group(comm, path, f"results/g{i:04d}/md", attrs=dict(i=i),
                       data=dict(a=np.full(250_000, float(i)), b=np.full(3, float(i))))
        print("wrote", i, flush=True)
else:
    def rows():  # the body: killed half way through writing the new group
        if where == "mid-body":
            die()
        return np.full(5, 9.0)
    class Late(dict):
        def items(self):
            yield "first", np.full(4, 9.0)
            yield "second", rows()
    io.write_group(comm, path, "results/new/md", data=Late(first=0), attrs=dict(done=1))
print("finished")
"""


def _state(path):
    """(groups under /results, every dataset's content) read with plain h5py."""
    objects = tree(path)
    groups = sorted(key.split("/")[2] for key in objects
                    if key.startswith("/results/") and key.count("/") == 2)
    return groups, {key: value for key, (_, value) in objects.items() if value is not None}


def _child(path, where):
    return run_child(CHILD, path, where, wait=False)


@pytest.mark.serial_only
@pytest.mark.parametrize("where", ["after-link", "after-index", "mid-body", "before-rename",
                                   "after-rename"])
def test_sigkill_at_each_step_of_an_update_leaves_old_or_new(tmp_path, packing, where):
    import signal

    from mpi4py import MPI

    path = str(tmp_path / "k.h5")
    write_packing(MPI.COMM_SELF, path, packing)
    write_group(MPI.COMM_SELF, path, "results/old/md", data=dict(x=np.arange(3.0)))
    groups, before = _state(path)
    proc = _child(path, where)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == -signal.SIGKILL, err
    groups_after, after = _state(path)
    with open_result(path):
        pass
    if where == "after-rename":  # the new version is complete
        assert groups_after == ["new", "old"]
        assert after.pop("/results/new/md/first").tolist() == [9.0] * 4
        assert after.pop("/results/new/md/second").tolist() == [9.0] * 5
    else:  # the old one is intact
        assert groups_after == ["old"]
    assert after.keys() == before.keys()
    for key, value in before.items():
        assert np.array_equal(after[key], value), key
    # and the next update works and keeps everything
    write_group(MPI.COMM_SELF, path, "results/next/md", data=dict(y=np.ones(2)))
    assert _state(path)[0] == sorted(set(groups_after) | {"next"})


@pytest.mark.serial_only
def test_sigkill_at_random_moments_of_repeated_updates(tmp_path, packing):
    import random
    import signal
    import time

    from mpi4py import MPI

    path = str(tmp_path / "loop.h5")
    write_packing(MPI.COMM_SELF, path, packing)
    rng = random.Random(17)
    seen = 0
    for k in range(6):
        proc = _child(path, "loop")
        # no assumption on how long the imports or an update take under load: the clock
        # starts when the child says it is ready, and every other round only once an update
        # has been renamed into place, so some kills fall after one (progress is certain)
        # and the others anywhere from the first update on
        wait_for, line = ("ready" if k % 2 == 0 else "wrote"), ""
        for line in proc.stdout:
            if line.startswith(wait_for):
                break
        time.sleep(rng.uniform(0.0, 0.4))  # an update takes milliseconds to 0.1 s
        proc.send_signal(signal.SIGKILL)
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == -signal.SIGKILL  # killed, not finished or failed
        groups, data = _state(path)
        # every group written so far, each whole, and nothing else
        assert groups == [f"g{i:04d}" for i in range(len(groups))]
        for i in range(len(groups)):
            assert np.all(data[f"/results/g{i:04d}/md/a"] == i)
            assert data[f"/results/g{i:04d}/md/a"].shape == (250_000,)
            assert data[f"/results/g{i:04d}/md/b"].tolist() == [float(i)] * 3
        assert np.array_equal(data["/packing/positions"], packing.positions)
        assert len(groups) >= seen
        seen = len(groups)
        # every update the child saw returned is in the file (the rename is durable)
        wrote = [int(w.split()[1]) for w in (line + out).splitlines() if w.startswith("wrote")]
        assert all(i < len(groups) for i in wrote), (wrote, len(groups))
    assert seen >= 3  # the kills did land between and during updates

"""The file schema: self-description, refusal of foreign files, atomic writes."""

import os

import h5py
import numpy as np
import pytest

from granmpi.errors import InputError
from granmpi.io import atomic_h5, open_result, read_packing, write_packing
from granmpi.packing import make_packing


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
        with h5py.File(good, "r") as src, h5py.File(os.path.join(shared_tmp, "nocontacts.h5"), "w") as f:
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

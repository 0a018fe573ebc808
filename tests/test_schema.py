"""granmpi.io.schema: MPI-free, and the versions of checkpoints and snapshot files."""

import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

from granmpi.errors import InputError
from granmpi.io.hdf5 import check_checkpoint, write_group
from granmpi.io.schema import (CHECKPOINT_SCHEMA, SNAPSHOT_SCHEMA, check_checkpoint_file,
                               check_snapshot_file, contact_counts, open_result,
                               result_groups, snapshot_attrs)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

BLOCK = """
import sys
for name in ("mpi4py", "petsc4py", "slepc4py"):
    sys.modules[name] = None      # any import of them now raises ImportError
"""


def _python(code):
    env = dict(os.environ, PYTHONPATH=ROOT)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          timeout=300)


@pytest.mark.serial_only
def test_schema_and_analysis_import_without_mpi_or_petsc():
    code = BLOCK + f"""
sys.path.insert(0, {os.path.join(ROOT, 'analysis')!r})
import granmpi.io.schema, granmpi.io.generations, granmpi.io.export, granmpi.post
import aggregate, md_report, packing_report, paper_figures, campaign_report
from granmpi.io import open_result, schema  # the package imports what is asked for only
assert all(sys.modules.get(n) is None for n in ("mpi4py", "petsc4py", "slepc4py"))
try:
    import granmpi.io.hdf5
except ImportError:
    print("io needs MPI")        # the block works: the collective writes import mpi4py
"""
    run = _python(code)
    assert run.returncode == 0, run.stderr
    assert "io needs MPI" in run.stdout


@pytest.mark.serial_only
def test_the_import_check_catches_an_mpi_import():
    # the same block makes a module that imports mpi4py fail: the check above can fail
    run = _python(BLOCK + "import granmpi.parallel")
    assert run.returncode != 0 and "import of mpi4py halted" in run.stderr


def test_open_result_and_contact_counts(tmp_path):
    path = str(tmp_path / "r.h5")
    contacts = np.array([[0, 1], [0, 3], [1, 2], [1, 3]], dtype=np.int64)
    with h5py.File(path, "w") as f:
        f.attrs.update(schema="granmpi", schema_version=1)
        f["packing/positions"] = np.zeros((5, 3))
        f["packing/box"] = np.ones(3)
        f["packing/contacts"] = contacts
    with open_result(path) as f:
        assert contact_counts(f).tolist() == [2, 3, 1, 2, 0]
    with h5py.File(path, "r+") as f:
        f.attrs["schema_version"] = 7
    with pytest.raises(InputError, match="schema version 7"):
        open_result(path)


def test_result_groups_walks_linear_and_nonlinear_results(tmp_path):
    path = str(tmp_path / "r.h5")
    with h5py.File(path, "w") as f:
        for name in ("stokes/md", "normal/nonlinear", "normal/md", "normal/exact"):
            f.create_group(f"results/{name}")
        f["results/normal/notes"] = np.zeros(2)  # a dataset beside the groups: not a result
    with h5py.File(path, "r") as f:
        found = [(model, method) for model, method, _ in result_groups(f)]
        assert found == [("normal", "exact"), ("normal", "md"), ("normal", "nonlinear"),
                         ("stokes", "md")]  # file order (HDF5: by name)
        ordered = result_groups(f, ("md", "exact", "nonlinear"))
        assert [(m, me) for m, me, _ in ordered] == [("normal", "md"), ("normal", "exact"),
                                                       ("normal", "nonlinear"), ("stokes", "md")]
        assert [g.name for _, _, g in result_groups(f, ("exact",))] == ["/results/normal/exact"]

def _checkpoint(comm, path, kind, **extra):
    write_group(comm, path, "checkpoint", data=dict(x=np.arange(3)), attrs=dict(step=4),
                new_file=True, kind=kind)
    if extra and comm.rank == 0:
        with h5py.File(path, "r+") as f:
            f["checkpoint"].attrs.update(extra)
    comm.Barrier()


def test_checkpoints_carry_their_schema_kind_and_version(comm, shared_tmp):
    path = os.path.join(shared_tmp, "c.ckpt.h5")
    _checkpoint(comm, path, "md")
    with h5py.File(path, "r") as f:
        a = f["checkpoint"].attrs
        assert (a["schema"], a["schema_version"], a["kind"]) == (CHECKPOINT_SCHEMA, 1, "md")
        assert f.attrs["schema"] == "granmpi"  # the root keeps the result-file provenance
    check_checkpoint(comm, path, True, False, kind="md")  # its own kind resumes
    with pytest.raises(InputError, match=r"c\.ckpt\.h5 is the checkpoint of a 'md' run "
                                         r"\(granmpi md --dynamics linear\), this is a "
                                         r"'nonlinear' run \(granmpi md --dynamics nonlinear\)"):
        check_checkpoint(comm, path, True, False, kind="nonlinear")
    with pytest.raises(InputError, match="'exact' run"):
        check_checkpoint(comm, path, True, False, kind="exact")
    future = os.path.join(shared_tmp, "f.ckpt.h5")
    _checkpoint(comm, future, "exact", schema_version=2)
    with pytest.raises(InputError, match=r"f\.ckpt\.h5: checkpoint schema version 2"):
        check_checkpoint(comm, future, True, False, kind="exact")


def test_unversioned_checkpoints_and_foreign_files(tmp_path):
    legacy = str(tmp_path / "old.ckpt.h5")
    with h5py.File(legacy, "w") as f:  # as granmpi wrote them before versions
        f.attrs.update(schema="granmpi", schema_version=1)
        f.create_group("checkpoint").attrs["step"] = 3
    check_checkpoint_file(legacy, "md")
    other = str(tmp_path / "other.h5")
    with h5py.File(other, "w") as f:
        f.create_group("checkpoint").attrs["schema"] = "somebody-else"
    with pytest.raises(InputError, match="other.h5 is not a granmpi checkpoint file"):
        check_checkpoint_file(other, "md")
    with pytest.raises(InputError, match="not a readable checkpoint"):
        with open(str(tmp_path / "junk.h5"), "w") as f:
            f.write("not hdf5")
        check_checkpoint_file(str(tmp_path / "junk.h5"), "md")


def test_snapshot_files_carry_kind_and_version(comm, shared_tmp):
    ckpt = os.path.join(shared_tmp, "s.ckpt.h5")
    snap = os.path.join(shared_tmp, "s.snapshots.h5")
    _checkpoint(comm, ckpt, "nonlinear")
    if comm.rank == 0:
        with h5py.File(snap, "w") as f:
            f.attrs.update(snapshot_attrs("md"))
    comm.Barrier()
    with h5py.File(snap, "r") as f:
        assert (f.attrs["schema"], f.attrs["schema_version"]) == (SNAPSHOT_SCHEMA, 1)
    check_snapshot_file(snap, "md")
    # resuming a nonlinear run whose snapshot file is a linear run's
    with pytest.raises(InputError, match=r"s\.snapshots\.h5 is the snapshot of a 'md' run"):
        check_checkpoint(comm, ckpt, True, False, kind="nonlinear", snapshots=snap)
    comm.Barrier()  # every rank has read it
    if comm.rank == 0:
        with h5py.File(snap, "r+") as f:
            f.attrs["schema_version"] = 5
    comm.Barrier()
    with pytest.raises(InputError, match="snapshot schema version 5"):
        check_snapshot_file(snap, "md")

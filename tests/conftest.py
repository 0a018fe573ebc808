"""Test set-up shared by serial and ``mpirun -n P`` runs.

Under MPI every rank runs every test; assertions are made on globally reduced
values so all ranks agree. A failure on any rank is printed and aborts the
whole job, so a failed collective never hangs CI (the Makefile keeps only rank
0's standard output).
"""

import shutil
import sys
import tempfile

import pytest
from mpi4py import MPI

COMM = MPI.COMM_WORLD

def pytest_runtest_logreport(report):
    if report.failed and COMM.Get_size() > 1:
        sys.stderr.write(f"\n[rank {COMM.Get_rank()}] FAILED {report.nodeid}\n{report.longreprtext}\n")
        sys.stderr.flush()
        COMM.Abort(1)


def pytest_configure(config):
    config.addinivalue_line("markers", "invariance: rank-invariance checks, also run on 3 ranks")
    config.addinivalue_line("markers", "serial_only: spawns processes; runs only without mpirun")


def pytest_collection_modifyitems(config, items):
    if COMM.Get_size() == 1:
        return
    skip = pytest.mark.skip(reason="spawns its own processes; run without mpirun")
    for item in items:
        if "serial_only" in item.keywords:
            item.add_marker(skip)


@pytest.fixture
def comm():
    return COMM


@pytest.fixture
def shared_tmp():
    """A temporary folder made on rank 0 and shared by every rank."""
    path = tempfile.mkdtemp(prefix="granmpi-test-") if COMM.Get_rank() == 0 else None
    path = COMM.bcast(path, root=0)
    yield path
    COMM.Barrier()
    if COMM.Get_rank() == 0:
        shutil.rmtree(path, ignore_errors=True)


@pytest.fixture(scope="module")
def hessian(packing):
    """The unstressed Hessian of the requesting module's ``packing`` fixture."""
    from granmpi.operators import assemble_hessian

    h = assemble_hessian(packing)
    yield h
    h.destroy()


@pytest.fixture(scope="module")
def dense_h(hessian):
    from granmpi.operators import to_dense

    return to_dense(hessian)


def gather_rows(comm, local):
    """Concatenate every rank's rows in rank order, on every rank."""
    import numpy as np

    parts = comm.allgather(np.asarray(local))
    return np.concatenate(parts)

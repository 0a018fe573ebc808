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
        sys.stderr.write(f"\n[rank {COMM.Get_rank()}] FAILED {report.nodeid}\n"
                         f"{report.longreprtext}\n")
        sys.stderr.flush()
        COMM.Abort(1)


# The tests that took 4 s or more each in `pytest --durations=0` (serial, on the
# 2-core machine under load): marked ``slow`` here, so that ``make test-fast``
# (``-m "not slow"``) leaves them out while the full suite runs them all.
SLOW = (
    "tests/test_scripts.py::test_md_template_runs_modes_md_and_resumes",
    "tests/test_scripts.py::test_mpirun_template_makes_distinct_samples",
    "tests/test_exact.py::test_exact_sampler_and_dpdvv_agree",
    "tests/test_exact.py::test_tangential_dynamics_reproduces_the_lyapunov_covariance",
    "tests/test_exact.py::test_stressed_stokes_sampling_has_the_equipartition_of_K",
    "tests/test_exact.py::test_samples_agree_with_the_expected_values",
    "tests/test_analysis.py::test_mini_campaign_script_end_to_end",
    "tests/test_analysis.py::test_snapshot_psi_is_eq16",
    "tests/test_analysis.py::test_figures_and_report_from_a_summary",
    "tests/test_modes.py::test_lowest_shell_is_transverse_plane_waves",
    "tests/test_md.py::test_killed_process_resumes_to_the_uninterrupted_result",
    "tests/test_md.py::test_stokes_equipartition_and_flat_sv",
    "tests/test_md.py::test_normal_model_kinetic_energy_and_centre_of_mass",
    "tests/test_stressed.py::test_md_stokes_equipartition_on_the_stressed_modes",
    "tests/test_stressed.py::test_exact_sampler_with_the_stressed_hessian",
    "tests/test_cli.py::test_more_ranks_than_domains",
    "tests/test_sampling.py::test_empirical_covariance_converges_to_the_exact_one",
    # 20 s or more each on the idle machine (kill loops), so that test-fast stays under 2 min
    "tests/test_reliability.py::test_sigkill_at_many_points_leaves_the_file_intact",
    "tests/test_io.py::test_sigkill_at_random_moments_of_repeated_updates",
)


def pytest_configure(config):
    config.addinivalue_line("markers", "invariance: rank-invariance checks, also run on 3 ranks")
    config.addinivalue_line("markers", "serial_only: spawns processes; runs only without mpirun")
    config.addinivalue_line("markers", "slow: 4 s or more each; left out by make test-fast")


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.nodeid.startswith(SLOW):
            item.add_marker(pytest.mark.slow)
    if COMM.Get_size() == 1:
        return
    skip = pytest.mark.skip(reason="spawns its own processes; run without mpirun")
    for item in items:
        if "serial_only" in item.keywords:
            item.add_marker(skip)


@pytest.fixture
def comm():
    return COMM


def _shared_folder():
    """A temporary folder made on rank 0 and shared by every rank; removed afterwards."""
    path = tempfile.mkdtemp(prefix="granmpi-test-") if COMM.Get_rank() == 0 else None
    path = COMM.bcast(path, root=0)
    yield path
    COMM.Barrier()
    if COMM.Get_rank() == 0:
        shutil.rmtree(path, ignore_errors=True)


shared_tmp = pytest.fixture(_shared_folder)
module_tmp = pytest.fixture(scope="module")(_shared_folder)


def stored_packing(folder, name, n, seed, phi=0.74):
    """A packing file with every mode stored (dense LAPACK): (path, eigenvalues)."""
    import os

    import numpy as np

    from granmpi.io import write_modes, write_packing
    from granmpi.modes import lowest_modes
    from granmpi.operators import assemble_hessian, destroying
    from granmpi.packing import make_packing

    path = os.path.join(folder, name)
    packing = make_packing(COMM, n, phi, seed=seed)
    write_packing(COMM, path, packing)
    with destroying(assemble_hessian(packing)) as H:
        modes = lowest_modes(COMM, H, "all", method="dense", keep_vectors=True)
    write_modes(COMM, path, modes, store_vectors=True)
    return path, np.asarray(modes.eigenvalues)


def assert_same_run(a, b, attrs):
    """Two run_md results: every dataset bitwise equal (nan too), and the named attributes."""
    import numpy as np

    for key in a["data"]:
        assert np.array_equal(a["data"][key], b["data"][key], equal_nan=True), key
    for key in attrs:
        assert a["attrs"][key] == b["attrs"][key], key


def copy_shared(src, folder, name):
    """Copy a file into the shared folder on rank 0 (collective)."""
    import os

    dst = os.path.join(folder, name)
    if COMM.Get_rank() == 0:
        shutil.copyfile(src, dst)
    COMM.Barrier()
    return dst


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


def hessian_system(n, seed, phi=0.74):
    """A module-scoped fixture ``system`` (assign it to that name in the test module):
    (packing, H, dense H) of ``make_packing(COMM, n, phi, seed=seed)``; H destroyed after."""

    @pytest.fixture(scope="module", name="system")
    def system():
        from granmpi.operators import assemble_hessian, to_dense
        from granmpi.packing import make_packing

        p = make_packing(COMM, n, phi, seed=seed)
        H = assemble_hessian(p)
        yield p, H, to_dense(H)
        H.destroy()

    return system


def gather_rows(comm, local):
    """Concatenate every rank's rows in rank order, on every rank."""
    import numpy as np

    parts = comm.allgather(np.asarray(local))
    return np.concatenate(parts)

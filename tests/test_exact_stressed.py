"""``granmpi sample --hessian-model stressed`` with contact damping: the stage end to end.

The reference is written here: the stationary velocity covariance of
``m u'' + Gamma u' + K u = F^R`` from scipy's dense Lyapunov solver in the
eigenbasis of the gathered stressed K (every mode), Gamma the gathered
dashpot matrix. The stage's dense path must equal it; its reduced path must
lie within its own recorded error estimate of it.
"""

import os

import h5py
import numpy as np
import pytest
import scipy.linalg
from mpi4py import MPI

from granmpi.cli import main
from granmpi.errors import InputError
from granmpi.exact import ExactConfig, run_exact
from granmpi.io import read_packing, write_modes, write_packing
from granmpi.log import get_logger
from granmpi.modes import lowest_modes
from granmpi.operators import assemble_hessian, damping_operator, destroying, to_dense
from granmpi.packing import make_packing

from conftest import copy_shared, stored_packing

COMM = MPI.COMM_WORLD
LOG = get_logger(COMM)
N, SEED, B, ETA = 64, 11, 1e-4, 0.158
N_MODES = 24


@pytest.fixture(scope="module")
def stressed(module_tmp):
    """A packing with its 24 lowest stressed modes stored, and the dense reference."""
    path = os.path.join(module_tmp, "stressed-base.h5")
    write_packing(COMM, path, make_packing(COMM, N, 0.74, seed=SEED))
    packing = read_packing(COMM, path)
    with destroying(assemble_hessian(packing, stressed=True)) as K:
        modes = lowest_modes(COMM, K, N_MODES, method="dense")
        Kd = to_dense(K)
        with damping_operator("normal", K, packing, eta_n=ETA) as d:
            Gd = to_dense(d.matrix)
    write_modes(COMM, path, modes, store_vectors=True, hessian="stressed")
    kap, E = np.linalg.eigh(Kd)
    kap, E = kap[3:], E[:, 3:]
    r = len(kap)
    A = np.block([[np.zeros((r, r)), np.eye(r)], [-np.diag(kap), -(E.T @ Gd @ E)]])
    D = np.zeros((2 * r, 2 * r))
    D[r:, r:] = 2 * B * np.eye(r)
    S = scipy.linalg.solve_continuous_lyapunov(A, -D)
    cvv = E @ (0.5 * (S + S.T))[r:, r:] @ E.T
    return dict(path=path, cvv=cvv, E=E[:, :N_MODES], G=Gd, kappa=kap[:N_MODES],
                x=np.concatenate(COMM.allgather(packing.positions)), box=packing.box)


def _lowest_shell(ref):
    acc = 0.0
    for nv in np.eye(3):
        arg = 2 * np.pi * (ref["x"] / ref["box"]) @ nv
        for part in (np.cos(arg), np.sin(arg)):
            for a in range(3):
                w = np.zeros((N, 3))
                w[:, a] = part
                w = w.ravel()
                acc += w @ ref["cvv"] @ w
    return acc / (N * 3)


def _config(**kw):
    return ExactConfig(**{**dict(model="normal", samples=40, B=B, eta_n=ETA, seed=5,
                                 hessian_model="stressed", q_max=3.0), **kw})


def _result(path):
    with h5py.File(path, "r") as f:
        g = f["results/normal/exact"]
        return {k: g[k][()] for k in g}, dict(g.attrs)


def test_dense_path_is_the_lyapunov_solution(stressed, module_tmp):
    path = copy_shared(stressed["path"], module_tmp, "dense.h5")
    run_exact(COMM, path, _config(stressed_method="dense"), LOG)
    data, attrs = _result(path)
    assert attrs["method"] == "dense Lyapunov"
    E = stressed["E"]
    expected = 0.5 * np.einsum("al,ab,bl->l", E, stressed["cvv"], E)
    np.testing.assert_allclose(data["kinetic_energy_expected"], expected, rtol=1e-8)
    np.testing.assert_allclose(data["sv_expected"][0], _lowest_shell(stressed), rtol=1e-8)
    # the theory lines: the damping each mode feels, and the paper's law with K's eigenvalues
    felt = np.einsum("al,ab,bl->l", E, stressed["G"], E)
    np.testing.assert_allclose(data["mode_damping_felt"], felt, rtol=1e-10)
    np.testing.assert_allclose(data["kinetic_energy_felt"], B / (2 * felt), rtol=1e-10)
    np.testing.assert_allclose(data["kinetic_energy_naive"], B / (2 * ETA * stressed["kappa"]),
                               rtol=1e-8)


def test_reduced_path_lies_within_its_estimate(stressed, module_tmp):
    path = copy_shared(stressed["path"], module_tmp, "reduced.h5")
    run_exact(COMM, path, _config(stressed_method="reduced", reduced_modes=48,
                                  reduced_tol=0.5), LOG)
    data, attrs = _result(path)
    assert attrs["method"] == "reduced Lyapunov"
    assert attrs["reduced_n"] == 48 and attrs["reduced_error_estimate"] <= 0.5
    assert attrs["setup_seconds"] > 0  # the modes and solves of the set-up, recorded
    E = stressed["E"]
    exact = 0.5 * np.einsum("al,ab,bl->l", E, stressed["cvv"], E)
    # the largest relative error is below the recorded estimate (the largest relative change
    # from n / 2 to n over the same values), which per value is only of the same size
    estimate = attrs["reduced_error_estimate"]
    assert np.max(np.abs(data["kinetic_energy_expected"] / exact - 1)) <= estimate
    assert abs(data["sv_expected"][0] / _lowest_shell(stressed) - 1) <= estimate
    # the samples agree with the expected values they were drawn from
    ratio = data["kinetic_energy"] / data["kinetic_energy_expected"]
    assert 0.7 < np.mean(ratio) < 1.3


def test_n_equal_to_the_stored_modes_checks_the_lower_half(stressed, module_tmp):
    """--reduced-modes n on n stored modes (one modes run used whole): the estimate covers
    the n / 2 modes both solutions hold in their block, and bounds their true error; the
    upper half has no estimate (nan), not one that measures the half solution's error."""
    path = copy_shared(stressed["path"], module_tmp, "n-stored.h5")
    run_exact(COMM, path, _config(stressed_method="reduced", reduced_modes=N_MODES,
                                  reduced_max_modes=N_MODES, reduced_tol=0.99, samples=4),
              LOG)
    data, attrs = _result(path)
    half = N_MODES // 2
    assert attrs["reduced_n"] == N_MODES and attrs["reduced_checked_modes"] == half
    change = data["kinetic_energy_expected_change"]
    assert np.all(np.isfinite(change[:half])) and np.all(np.isnan(change[half:]))
    E = stressed["E"]
    exact = 0.5 * np.einsum("al,ab,bl->l", E, stressed["cvv"], E)
    error = np.abs(data["kinetic_energy_expected"] / exact - 1)
    estimate = attrs["reduced_error_estimate"]
    assert np.max(error[:half]) <= estimate
    assert abs(data["sv_expected"][0] / _lowest_shell(stressed) - 1) <= estimate


def test_an_n_whose_memory_is_not_free_is_refused_before_it_starts(stressed, module_tmp,
                                                                  monkeypatch, capsys):
    """The reduced method's floor of memory (K's modes' basis, the 3N x n blocks) against
    the node's free memory: more than is free stops the stage, exit 2, nothing written."""
    import granmpi.parallel

    path = copy_shared(stressed["path"], module_tmp, "memory.h5")
    rows = 3 * N // COMM.Get_size()
    # room for n = 8 (V and G: 2 blocks of 8 columns; the 24 stored modes are loaded) but
    # not for the n = 16 the doubling goes to next (the estimate of n = 8 is far above 1e-9)
    monkeypatch.setattr(granmpi.parallel, "available_bytes", lambda comm: 8.0 * rows * 17)
    code = main(["sample", path, "--model", "normal", "--hessian-model", "stressed",
                 "--stressed-method", "reduced", "--reduced-modes", "8",
                 "--reduced-tol", "1e-9", "--samples", "3"])
    assert code == 2
    if COMM.Get_rank() == 0:
        assert "n = 16 modes of K needs at least" in capsys.readouterr().err
    with h5py.File(path, "r") as f:
        assert "results" not in f


def test_the_node_reports_free_memory_below_its_total():
    from granmpi.parallel import available_bytes

    with open("/proc/meminfo") as f:
        total = next(1024.0 * float(line.split()[1]) for line in f
                     if line.startswith("MemTotal:"))
    free = available_bytes(COMM)
    assert 0 < free <= total


def test_the_tolerance_doubles_n_until_it_holds(stressed, module_tmp):
    path = copy_shared(stressed["path"], module_tmp, "doubling.h5")
    run_exact(COMM, path, _config(stressed_method="reduced", reduced_modes=8,
                                  reduced_tol=0.05), LOG)
    data, attrs = _result(path)
    assert attrs["reduced_n"] > 8 and attrs["reduced_error_estimate"] <= 0.05


def test_a_tolerance_out_of_reach_is_an_error_and_writes_nothing(stressed, module_tmp):
    path = copy_shared(stressed["path"], module_tmp, "unmet.h5")
    code = main(["sample", path, "--model", "normal", "--hessian-model", "stressed",
                 "--stressed-method", "reduced", "--reduced-modes", "8",
                 "--reduced-max-modes", "16", "--reduced-tol", "1e-9", "--samples", "3"])
    assert code == 2
    with h5py.File(path, "r") as f:
        assert "results" not in f


def test_stored_modes_of_the_other_hessian_are_refused(module_tmp):
    path, _ = stored_packing(module_tmp, "unstressed-modes.h5", N, SEED)
    with pytest.raises(InputError, match="unstressed Hessian"):
        run_exact(COMM, path, _config(), LOG)
    code = main(["sample", path, "--model", "normal", "--hessian-model", "stressed",
                 "--samples", "3"])
    assert code == 2
    with h5py.File(path, "r") as f:
        assert "results" not in f


@pytest.mark.parametrize("model", ["tangential", "mixed"])
def test_every_contact_model_is_sampled_with_k(stressed, module_tmp, model):
    """Dense and reduced paths agree within the reduced path's estimate."""
    out = {}
    for method in ("dense", "reduced"):
        path = copy_shared(stressed["path"], module_tmp, f"{model}-{method}.h5")
        cfg = ExactConfig(model=model, samples=10, B=B, eta_n=ETA, eta_t=0.1, eta_s=0.05,
                          seed=5, hessian_model="stressed", q_max=3.0, stressed_method=method,
                          reduced_modes=96, reduced_tol=0.5)
        run_exact(COMM, path, cfg, LOG)
        with h5py.File(path, "r") as f:
            g = f[f"results/{model}/exact"]
            out[method] = {k: g[k][()] for k in g}
    r, d = out["reduced"], out["dense"]
    error = np.max(np.abs(r["kinetic_energy_expected"] / d["kinetic_energy_expected"] - 1))
    assert error <= np.max(r["kinetic_energy_expected_change"] / r["kinetic_energy_expected"])
    assert error < 0.02


def test_job_runs_stressed_normal_sampling():
    from granmpi.job import parse_job

    job = parse_job(dict(modes=dict(hessian_model="stressed"),  # K_l on K's modes
                         exact=dict(models=["stokes", "normal"], hessian_model="stressed",
                                    stressed_method="reduced", reduced_tol=0.02)))
    assert job["exact"]["stressed_method"] == "reduced"
    with pytest.raises(InputError, match="stressed_method"):
        parse_job(dict(exact=dict(stressed_method="sparse")))
    with pytest.raises(InputError, match="stressed_method = dense"):
        parse_job(dict(packing=dict(n=4000), exact=dict(models=["normal"],
                                                         hessian_model="stressed",
                                                         stressed_method="dense")))


def test_a_chain_resumes_bitwise(stressed, module_tmp):
    """--reduced-gap: the samples are one trajectory; a run stopped after 7 samples and
    resumed from its checkpoint (which holds the trajectory) gives the whole run's results."""
    cfg = _config(stressed_method="reduced", reduced_modes=8, reduced_tol=0.99, samples=16,
                  reduced_relax=3.0, reduced_gap=1.0)
    whole = copy_shared(stressed["path"], module_tmp, "chain-whole.h5")
    a = run_exact(COMM, whole, cfg, LOG)
    parts = copy_shared(stressed["path"], module_tmp, "chain-parts.h5")
    assert run_exact(COMM, parts, cfg, LOG, stop_at=7) is None
    b = run_exact(COMM, parts, cfg, LOG, resume=True)
    for key in a["data"]:
        assert np.array_equal(a["data"][key], b["data"][key], equal_nan=True), key
    assert a["attrs"]["reduced_gap"] == 1.0 and a["attrs"]["reduced_sampling"] == "chain"
    # independent draws (no gap) are another set of samples
    other = copy_shared(stressed["path"], module_tmp, "chain-none.h5")
    c = run_exact(COMM, other, _config(stressed_method="reduced", reduced_modes=8,
                                       reduced_tol=0.99, samples=16, reduced_relax=3.0,
                                       reduced_gap=0.0), LOG)
    assert not np.array_equal(a["data"]["kinetic_energy"], c["data"]["kinetic_energy"])


def test_without_relaxation_the_draws_are_independent(stressed, module_tmp):
    """--reduced-relax 0: no dynamics, so no chain whatever --reduced-gap says: the same
    samples as with --reduced-gap 0."""
    out = []
    for gap in (5.0, 0.0):
        path = copy_shared(stressed["path"], module_tmp, f"no-relax-{gap}.h5")
        out.append(run_exact(COMM, path, _config(stressed_method="reduced", reduced_modes=8,
                                                 reduced_tol=0.99, samples=6, reduced_relax=0.0,
                                                 reduced_gap=gap), LOG))
    assert out[0]["attrs"]["reduced_sampling"] == "independent"
    for key in out[1]["data"]:
        assert np.array_equal(out[0]["data"][key], out[1]["data"][key], equal_nan=True), key

"""The structured modal Lyapunov solve against LAPACK, the equation itself and analytic cases."""

import numpy as np
import pytest
from mpi4py import MPI

from granmpi.lyapunov import bartels_stewart, modal_lyapunov
from granmpi.operators import assemble_hessian, damping_operator, destroying, to_dense
from granmpi.packing import make_packing

COMM = MPI.COMM_SELF


def _residual(kappa, g, mass, B, S):
    """Largest entry of A S + S A^T + D over 2 B / m^2, A and D formed explicitly."""
    n = len(kappa)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-np.diag(kappa) / mass, -g / mass]])
    D = np.zeros((2 * n, 2 * n))
    D[n:, n:] = 2 * B / mass**2 * np.eye(n)
    return np.abs(A @ S + S @ A.T + D).max() / (2 * B / mass**2)


def _random_system(n, seed, coupling):
    rng = np.random.default_rng(seed)
    kappa = np.sort(rng.uniform(0.01, 5.0, n))
    a = rng.standard_normal((n, n))
    g = coupling * (a @ a.T) / n + np.diag(rng.uniform(0.05, 1.0, n))
    return kappa, g


@pytest.mark.parametrize("coupling", [0.05, 0.5, 2.0])
def test_random_non_commuting_system_solves_the_equation(coupling):
    kappa, g = _random_system(60, 3, coupling)
    S, info = modal_lyapunov(kappa, g, 1.7, 3e-4)
    assert info["method"] == "structured GMRES"
    assert _residual(kappa, g, 1.7, 3e-4, S) < 1e-9
    ref = bartels_stewart(kappa, g, 1.7, 3e-4)
    assert np.abs(S - ref).max() < 1e-9 * np.abs(ref).max()
    assert np.allclose(S, S.T, atol=0)
    assert np.linalg.eigvalsh(S).min() > 0  # a covariance


def test_diagonal_damping_gives_each_mode_its_own_law():
    """g diagonal (commuting): <a^2> = B / (d kappa), <a'^2> = B / (m d), no correlations."""
    kappa = np.array([0.3, 1.0, 2.5, 4.0])
    d = np.array([0.2, 0.5, 0.1, 0.9])
    m, B = 2.0, 1e-3
    S, info = modal_lyapunov(kappa, np.diag(d), m, B)
    n = len(kappa)
    np.testing.assert_allclose(np.diag(S)[:n], B / (d * kappa), rtol=1e-12)
    np.testing.assert_allclose(np.diag(S)[n:], B / (m * d), rtol=1e-12)
    off = S - np.diag(np.diag(S))
    assert np.abs(off).max() < 1e-12 * np.abs(S).max()
    assert info["iterations"] <= 1


@pytest.mark.parametrize("model", ["normal", "tangential", "mixed"])
def test_stressed_packing_matches_lapack(model):
    """K's modes of a jammed packing and each contact damping, against Bartels-Stewart."""
    p = make_packing(COMM, 60, 0.74, seed=5)
    with destroying(assemble_hessian(p, stressed=True)) as K:
        damping = damping_operator(model, K, p, eta_s=0.1, eta_n=0.158, eta_t=0.07)
        with destroying(damping):
            Gd = to_dense(damping.matrix) + damping.scale * np.eye(3 * p.n)
        kap, E = np.linalg.eigh(to_dense(K))
    kap, E = kap[3:], E[:, 3:]
    g = E.T @ Gd @ E
    S, info = modal_lyapunov(kap, g, 1.0, 1e-4)
    assert info["method"] == "structured GMRES", info
    assert info["residual"] < 1e-9
    ref = bartels_stewart(kap, g, 1.0, 1e-4)
    assert np.abs(S - ref).max() < 1e-9 * np.abs(ref).max()
    assert _residual(kap, g, 1.0, 1e-4, S) < 1e-9


def test_an_unconverged_solve_falls_back_to_lapack():
    kappa, g = _random_system(40, 4, 2.0)
    S, info = modal_lyapunov(kappa, g, 1.0, 1e-4, restart=1, maxiter=1)
    assert info["method"] == "Bartels-Stewart" and info["residual"] > 1e-9
    assert _residual(kappa, g, 1.0, 1e-4, S) < 1e-9


def test_a_free_mode_is_left_to_lapack():
    kappa, g = _random_system(20, 4, 0.3)
    kappa[0] = -1e-3  # not a minimum: the preconditioner's law does not apply
    _, info = modal_lyapunov(kappa, g, 1.0, 1e-4)
    assert info["method"] == "Bartels-Stewart"

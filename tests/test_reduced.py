"""The reduced Lyapunov sampler of the stressed K against dense references.

References, written here in numpy and LAPACK on gathered matrices: the
stationary covariance of (u, v) from scipy's dense Lyapunov solve in K's
eigenbasis (every mode, the damping's full matrix), and the reduced
approximation written out with an explicit basis Q of the complement of
V, ``(B/m) Q (Q^T Gamma Q)^-1 Q^T``, where the sampler uses the
block-inverse identity and CG. Assertions are on gathered values.
"""

import numpy as np
import pytest
from mpi4py import MPI

from granmpi.errors import InputError
from granmpi.modes import FloppyError, lowest_modes
from granmpi.operators import (assemble_hessian, damping_factor, damping_operator, destroying,
                               to_dense)
from granmpi.packing import make_packing
from granmpi.lyapunov import bartels_stewart
from granmpi.reduced import ReducedSampler, relative_change

from conftest import gather_rows

COMM = MPI.COMM_WORLD
N, SEED, B, ETA_N, ETA_T, ETA_S = 64, 3, 1e-4, 0.158, 0.1, 0.05


@pytest.fixture(scope="module")
def packing():
    return make_packing(COMM, N, 0.74, seed=SEED)


@pytest.fixture(scope="module")
def K(packing):
    mat = assemble_hessian(packing, stressed=True)
    yield mat
    mat.destroy()


def _gamma_dense(model, K, packing):
    with damping_operator(model, K, packing, eta_s=ETA_S, eta_n=ETA_N, eta_t=ETA_T) as d:
        g = to_dense(d.matrix)
        return g + d.scale * np.eye(len(g))


def _dense_truth(Kd, Gd):
    """Velocity covariance (3N x 3N) on the complement of the translations, every mode."""
    kap, E = np.linalg.eigh(Kd)
    kap, E = kap[3:], E[:, 3:]
    S = bartels_stewart(kap, E.T @ Gd @ E, 1.0, B)
    r = len(kap)
    return E @ S[r:, r:] @ E.T


def _reduced_reference(Kd, Gd, n, damped_translations):
    """The reduced approximation with an explicit complement basis Q."""
    kap, E = np.linalg.eigh(Kd)
    V = E[:, 3:3 + n]
    S = bartels_stewart(kap[3:3 + n], V.T @ Gd @ V, 1.0, B)
    Q = E[:, 3 + n:] if not damped_translations else np.hstack([E[:, :3], E[:, 3 + n:]])
    return V @ S[n:, n:] @ V.T + B * Q @ np.linalg.inv(Q.T @ Gd @ Q) @ Q.T


def _sampler(packing, K, model, n, need_u=False, comm=COMM):
    modes = lowest_modes(comm, K, n, method="dense")
    damping = damping_operator(model, K, packing, eta_s=ETA_S, eta_n=ETA_N, eta_t=ETA_T)
    s = ReducedSampler(packing, K, damping, modes.eigenvalues, modes.vectors, B, seed=7,
                       eta_n=ETA_N, eta_t=ETA_T, rtol=1e-12, need_u=need_u)
    return s, damping, modes


def _columns(packing, modes, count):
    """The first modes and a plane wave of the lowest shell, as this rank's columns."""
    x = packing.positions
    wave = np.zeros((len(x), 3))
    wave[:, 1] = np.cos(2 * np.pi * x[:, 0] / packing.box[0])
    return np.hstack([modes.vectors[:count].T, wave.reshape(-1, 1)])


def _gathered(cols):
    return gather_rows(COMM, cols.reshape(-1, 3, cols.shape[1])).reshape(-1, cols.shape[1])


@pytest.mark.parametrize("model", ["normal", "tangential"])
def test_damping_factor_squares_to_the_dashpots(packing, K, model):
    with destroying(damping_factor(packing, ETA_N, ETA_T if model == "tangential" else 0.0)) as C:
        Cd = to_dense(C)
    Gd = _gamma_dense(model, K, packing)
    assert Cd.shape[0] == packing.n_contacts * (3 if model == "tangential" else 1)
    assert np.abs(Cd.T @ Cd - Gd).max() < 1e-14


@pytest.mark.parametrize("model", ["normal", "tangential"])
def test_every_mode_reproduces_the_dense_lyapunov_solution(packing, K, model):
    """With n = 3N - 3 nothing is left out: the sampler's quadratic forms are exact."""
    Kd, Gd = to_dense(K), _gamma_dense(model, K, packing)
    truth = _dense_truth(Kd, Gd)
    s, damping, modes = _sampler(packing, K, model, 3 * N - 3)
    with destroying(s, damping):
        cols = _columns(packing, modes, 5)
        full, _ = s.quadratic(cols)
    w = _gathered(cols)
    rows = w.reshape(-1, 3, w.shape[1])
    rows -= rows.mean(axis=0)
    expected = np.einsum("ac,ab,bc->c", w, truth, w)
    np.testing.assert_allclose(full, expected, rtol=1e-8)


@pytest.mark.parametrize("model,damped", [("normal", False), ("tangential", False),
                                          ("mixed", True)])
def test_few_modes_match_the_explicit_complement(packing, K, model, damped):
    """n = 12: the block-inverse complement equals (B/m) Q (Q^T Gamma Q)^-1 Q^T."""
    Kd, Gd = to_dense(K), _gamma_dense(model, K, packing)
    ref = _reduced_reference(Kd, Gd, 12, damped)
    s, damping, modes = _sampler(packing, K, model, 12)
    with destroying(s, damping):
        cols = _columns(packing, modes, 4)
        full, half = s.quadratic(cols)
    w = _gathered(cols)
    if not damped:
        rows = w.reshape(-1, 3, w.shape[1])
        rows -= rows.mean(axis=0)
    np.testing.assert_allclose(full, np.einsum("ac,ab,bc->c", w, ref, w), rtol=1e-8)
    ref_half = _reduced_reference(Kd, Gd, 6, damped)
    np.testing.assert_allclose(half, np.einsum("ac,ab,bc->c", w, ref_half, w), rtol=1e-8)


def test_estimate_bounds_the_error_against_the_dense_solution(packing, K):
    """The change from n/2 to n is at least the true error at n (normal model)."""
    Kd, Gd = to_dense(K), _gamma_dense("normal", K, packing)
    truth = _dense_truth(Kd, Gd)
    for n in (16, 32, 64):
        s, damping, modes = _sampler(packing, K, "normal", n)
        with destroying(s, damping):
            cols = _columns(packing, modes, n // 4)
            full, half = s.quadratic(cols)
        w = _gathered(cols)
        rows = w.reshape(-1, 3, w.shape[1])
        rows -= rows.mean(axis=0)
        exact = np.einsum("ac,ab,bc->c", w, truth, w)
        error = np.max(np.abs(full / exact - 1))
        assert error <= relative_change(full, half), (n, error, relative_change(full, half))


@pytest.mark.parametrize("model", ["normal", "mixed"])
def test_samples_have_the_reduced_covariance(packing, K, model):
    """Sample means of (e . v)^2 against the quadratic forms, within 5 standard errors."""
    s, damping, modes = _sampler(packing, K, model, 24)
    count = 1500
    with destroying(s, damping):
        cols = _columns(packing, modes, 6)
        full, _ = s.quadratic(cols)
        if model == "normal":
            rows = cols.reshape(-1, 3, cols.shape[1])
            rows -= COMM.allreduce(rows.sum(axis=0)) / N
        proj = np.empty((count, cols.shape[1]))
        for i in range(count):
            s.sample(i)
            proj[i] = COMM.allreduce(cols.T @ s.v.getArray(readonly=True))
    sq = proj**2
    err = sq.std(axis=0) / np.sqrt(count)
    assert np.all(np.abs(sq.mean(axis=0) - full) < 5 * err), (sq.mean(axis=0), full, err)


def test_displacements_carry_the_reduced_block_and_the_complement(packing, K):
    """u: V^T u has the reduced S_uu; the complement part is orthogonal to V."""
    s, damping, modes = _sampler(packing, K, "normal", 20, need_u=True)
    count = 800
    with destroying(s, damping):
        V = s.V
        a = np.empty((count, 20))
        leak = 0.0
        for i in range(count):
            s.sample(i)
            u = s.u.getArray(readonly=True)
            a[i] = COMM.allreduce(V.T @ u)
            rest = u - V @ a[i]
            leak = max(leak, abs(COMM.allreduce(float(rest.sum()))))
            assert COMM.allreduce(float(rest @ rest)) > 0
        S_uu = s.full.S[:20, :20]
    var = (a**2).mean(axis=0)
    err = (a**2).std(axis=0) / np.sqrt(count)
    assert np.all(np.abs(var - np.diag(S_uu)) < 5 * err)
    assert leak < 1e-10


def test_the_series_is_the_inverse_square_root_on_the_complement(packing, K):
    """sqrt(m) K_Q^(-1/2) y against LAPACK's K on the complement of 20 modes."""
    s, damping, modes = _sampler(packing, K, "normal", 20, need_u=True)
    Kd = to_dense(K)
    kap, E = np.linalg.eigh(Kd)
    Q = E[:, 23:]
    with destroying(s, damping):
        rng = np.random.default_rng(5)
        y_all = rng.standard_normal(3 * N)
        lo = 3 * packing.offset
        y = y_all[lo:lo + 3 * len(packing.positions)].copy()
        out = gather_rows(COMM, s._series(y).reshape(-1, 3)).ravel()
    expected = Q @ ((Q.T @ y_all) / np.sqrt(kap[23:]))
    assert np.abs(out - expected).max() < 1e-7 * np.abs(expected).max()


@pytest.mark.invariance
def test_samples_do_not_depend_on_the_rank_count(packing, K):
    """Sample 3 on this communicator against the same packing on one rank (every rank)."""
    s, damping, modes = _sampler(packing, K, "tangential", 16, need_u=True)
    with destroying(s, damping):
        s.sample(3)
        world = [gather_rows(COMM, vec.getArray(readonly=True).copy()) for vec in (s.u, s.v)]
    alone = make_packing(MPI.COMM_SELF, N, 0.74, seed=SEED)
    K1 = assemble_hessian(alone, stressed=True)
    s1, d1, _ = _sampler(alone, K1, "tangential", 16, need_u=True, comm=MPI.COMM_SELF)
    with destroying(s1, d1, K1):
        s1.sample(3)
        serial = [vec.getArray(readonly=True).copy() for vec in (s1.u, s1.v)]
    for a, b in zip(world, serial):
        assert np.allclose(a, b, rtol=1e-7, atol=1e-8 * np.abs(b).max())


def test_a_negative_eigenvalue_is_refused_naming_the_largest_force(packing, K):
    modes = lowest_modes(COMM, K, 4, method="dense")
    with damping_operator("normal", K, packing, eta_n=ETA_N) as damping:
        kappa = modes.eigenvalues.copy()
        kappa[0] = -1e-3
        with pytest.raises(FloppyError, match="largest force"):
            ReducedSampler(packing, K, damping, kappa, modes.vectors, B, 1, eta_n=ETA_N)


def test_the_unstressed_hessian_is_refused(packing):
    H = assemble_hessian(packing)
    with destroying(H), damping_operator("normal", H, packing, eta_n=ETA_N) as damping:
        with pytest.raises(InputError, match="stressed"):
            ReducedSampler(packing, H, damping, np.ones(4),
                           np.zeros((4, 3 * len(packing.positions))),
                           B, 1, eta_n=ETA_N)


@pytest.mark.parametrize("method", ["chebyshev", "sinvert-checked", "sinvert-block"])
def test_modes_of_k_match_lapack(method):
    """The lowest modes of the stressed K by granmpi's iterative methods, against LAPACK."""
    p = make_packing(COMM, 400, 0.74, seed=2)
    with destroying(assemble_hessian(p, stressed=True)) as K:
        lam = np.linalg.eigvalsh(to_dense(K))[3:43]
        found = lowest_modes(COMM, K, 40, method=method, positions=p.positions, box=p.box)
    assert np.max(np.abs(found.eigenvalues / lam - 1)) < 1e-8


def test_a_k_that_is_not_positive_semi_definite_names_the_largest_force(packing, K):
    with destroying(K.duplicate(copy=True)) as shifted:
        shifted.setAttr("granmpi_stressed", True)
        shifted.setAttr("granmpi_max_force", 3.5e-7)
        shifted.shift(-0.05)  # below lambda_1 of K: negative eigenvalues
        for method in ("dense", "sinvert-checked"):
            with pytest.raises(FloppyError, match="largest force is 3.500e-07"):
                lowest_modes(COMM, shifted, 6, method=method)


def test_relaxation_carries_the_draw_to_the_dense_steady_state(packing, K):
    """Relaxing each draw (8 modes of K) by 60 time units of the full dynamics keeps the
    sample mean of v_i . v_j over contacts at the dense truth (the relaxed samples differ
    from the draws; the draws' own bias is measured at N = 1000 in docs/stressed.md)."""
    Kd, Gd = to_dense(K), _gamma_dense("normal", K, packing)
    truth = _dense_truth(Kd, Gd).reshape(N, 3, N, 3)
    pairs = np.concatenate(COMM.allgather(np.asarray(packing.contacts).reshape(-1, 2)))
    exact = sum(truth[pairs[:, 0], a, pairs[:, 1], a] for a in range(3)).mean()
    count, out = 300, {}
    for relax in (0.0, 60.0):
        modes = lowest_modes(COMM, K, 8, method="dense")
        damping = damping_operator("normal", K, packing, eta_n=ETA_N)
        s = ReducedSampler(packing, K, damping, modes.eigenvalues, modes.vectors, B, seed=3,
                           eta_n=ETA_N, need_u=False, relax_time=relax)
        with destroying(s, damping):
            corr = np.empty(count)
            for i in range(count):
                s.sample(i)
                v = gather_rows(COMM, s.v.getArray(readonly=True).reshape(-1, 3))
                corr[i] = (v[pairs[:, 0]] * v[pairs[:, 1]]).sum(axis=1).mean()
        out[relax] = (corr.mean(), corr.std() / np.sqrt(count))
    mean, err = out[60.0]
    assert abs(mean - exact) < 5 * err, (out, exact)
    assert out[0.0][0] != mean


def test_auto_takes_sinvert_checked_for_k_where_it_can():
    from granmpi.modes import default_method

    assert default_method(192000, 2, 300, True) == "chebyshev"
    assert default_method(192000, 2, 300, True, stressed=True) == "sinvert-checked"
    assert default_method(1_536_000, 2, 300, True, stressed=True) == "chebyshev"


def test_a_chain_keeps_the_dense_steady_state(packing, K):
    """A chain (8 modes of K; the first sample relaxed by 60, each next one the trajectory's
    state with the reduced block drawn afresh, evolved by 5): the sample mean of v_i . v_j
    over contacts, and of the kinetic energy in the 8 modes, at the dense truth, with errors
    from batch means (consecutive samples share the complement's slow part)."""
    Kd, Gd = to_dense(K), _gamma_dense("normal", K, packing)
    truth = _dense_truth(Kd, Gd)
    t4 = truth.reshape(N, 3, N, 3)
    pairs = np.concatenate(COMM.allgather(np.asarray(packing.contacts).reshape(-1, 2)))
    exact_corr = sum(t4[pairs[:, 0], a, pairs[:, 1], a] for a in range(3)).mean()
    modes = lowest_modes(COMM, K, 8, method="dense")
    E = _gathered(modes.vectors.T)
    exact_k = 0.5 * np.einsum("al,ab,bl->", E, truth, E)
    damping = damping_operator("normal", K, packing, eta_n=ETA_N)
    s = ReducedSampler(packing, K, damping, modes.eigenvalues, modes.vectors, B, seed=3,
                       eta_n=ETA_N, need_u=False, relax_time=60.0, relax_gap=5.0)
    count, batch = 400, 20
    with destroying(s, damping):
        corr, kin = np.empty(count), np.empty(count)
        for i in range(count):
            s.sample(i)
            assert s.chain_at == i
            v = gather_rows(COMM, s.v.getArray(readonly=True).reshape(-1, 3))
            corr[i] = (v[pairs[:, 0]] * v[pairs[:, 1]]).sum(axis=1).mean()
            kin[i] = 0.5 * ((E.T @ v.ravel()) ** 2).sum()
    for values, exact in ((corr, exact_corr), (kin, exact_k)):
        means = values.reshape(-1, batch).mean(axis=1)
        err = means.std(ddof=1) / np.sqrt(len(means))
        assert abs(values.mean() - exact) < 4 * err, (values.mean(), err, exact)


def test_a_chain_continues_bitwise_from_its_state(packing, K):
    modes = lowest_modes(COMM, K, 8, method="dense")

    def sampler():
        damping = damping_operator("normal", K, packing, eta_n=ETA_N)
        return damping, ReducedSampler(packing, K, damping, modes.eigenvalues, modes.vectors,
                                       B, seed=3, eta_n=ETA_N, need_u=False, relax_time=2.0,
                                       relax_gap=1.0)

    d1, a = sampler()
    d2, b = sampler()
    with destroying(a, b, d1, d2):
        for i in range(3):
            a.sample(i)
        state = a.chain_state()
        a.sample(3)
        b.restore_chain(state)
        b.sample(3)
        assert np.array_equal(a.v.getArray(), b.v.getArray())
        assert np.array_equal(a.u.getArray(), b.u.getArray())
        with pytest.raises(InputError, match="gap"):
            ReducedSampler(packing, K, d1, modes.eigenvalues, modes.vectors, B, seed=3,
                           eta_n=ETA_N, relax_gap=1.0)

"""granmpi's block Krylov-Schur (granmpi/modes/krylov.py) against dense LAPACK."""

import numpy as np
import pytest

from granmpi.modes.blocks import deterministic_block
from granmpi.modes.krylov import Chebyshev, Negated, ShiftInvert, block_krylov_schur
from granmpi.modes.result import zero_threshold
from granmpi.modes.shift_invert import shift_target
from granmpi.operators import assemble_hessian, to_dense
from granmpi.packing import make_packing

from conftest import gather_rows, hessian_system

system = hessian_system(200, seed=5)


def _operators(comm, H, dense):
    """Block products with H and (H - sigma I)^-1 of this rank's rows, by dense numpy."""
    lo, hi = H.getOwnershipRange()
    sigma = shift_target(zero_threshold(H, 1e-9))
    inverse = np.linalg.inv(dense - sigma * np.eye(len(dense)))

    def full(x):
        return gather_rows(comm, x)

    return (lambda x: (inverse @ full(x))[lo:hi], lambda x: (dense @ full(x))[lo:hi], sigma)


def _translations(comm, H, n):
    lo, hi = H.getOwnershipRange()
    return (np.kron(np.ones((n, 1)), np.eye(3)) / np.sqrt(n))[lo:hi]


def _assert_lapack_pairs(comm, p, dense, r, ref, tol, floor):
    """A thick-restarted solve's pairs are LAPACK's ``ref``: eigenvalues to 1e-9, dense
    residuals within tol, the reported residuals the dense ones above ``floor``,
    orthonormal vectors with no translation in them. Returns the dense residuals."""
    nev = len(ref)
    assert r.converged >= nev and r.restarts >= 1
    assert np.allclose(r.values, ref, rtol=1e-9, atol=0)
    y = gather_rows(comm, r.vectors)
    true = np.linalg.norm(dense @ y - y * r.values, axis=0)
    assert np.all(true <= tol * r.values * 1.01)
    assert np.all(np.abs(r.residuals - true) <= 1e-3 * true + floor)
    assert np.abs(y.T @ y - np.eye(nev)).max() < 1e-12
    translations = np.kron(np.ones((p.n, 1)), np.eye(3)) / np.sqrt(p.n)
    assert np.abs(translations.T @ y).max() < 1e-10  # the translations stay out
    return true


@pytest.mark.parametrize("block, basis, keep", [(8, 96, 48), (4, 40, 24), (12, 60, 36)])
def test_lowest_pairs_against_lapack(comm, system, block, basis, keep):
    """The nev lowest eigenpairs of H above the translations equal LAPACK's, with thick
    restarts (the basis holds far fewer columns than the space); the residuals it reports
    from its Krylov decomposition are the dense ||H y - lambda y||; orthonormal vectors."""
    p, H, dense = system
    nev = 20
    apply_a, apply_h, sigma = _operators(comm, H, dense)
    lo, hi = H.getOwnershipRange()
    ref = np.linalg.eigvalsh(dense)[3:3 + nev]
    tol = 1e-8
    r = block_krylov_schur(comm, apply_a, ShiftInvert(sigma, apply_h),
                           deterministic_block(lo, hi, block), nev, tol, basis, keep, 100,
                           constraints=_translations(comm, H, p.n))
    # the decomposition's residuals are the true ones above the rounding floor of the
    # dense inverse (about 1e-11 here: what a pair converged far past tol shows)
    true = _assert_lapack_pairs(comm, p, dense, r, ref, tol, floor=3e-11)
    assert true.max() > 1e-2 * tol * r.values.max()  # some pair is above the floor
    assert r.applications % block == 0 and r.products > 0


def test_an_exhausted_space_ends_with_exact_pairs(comm):
    """A basis as large as the whole complement of the translations: the space becomes
    invariant (the next block is dependent and dropped), and every pair is exact."""
    p = make_packing(comm, 40, 0.74, seed=2)
    H = assemble_hessian(p)
    try:
        dense = to_dense(H)
        n = len(dense)
        apply_a, apply_h, sigma = _operators(comm, H, dense)
        lo, hi = H.getOwnershipRange()
        nev = n - 9
        r = block_krylov_schur(comm, apply_a, ShiftInvert(sigma, apply_h),
                               deterministic_block(lo, hi, 8), nev, 1e-9, n, nev, 5,
                               constraints=_translations(comm, H, p.n))
    finally:
        H.destroy()
    ref = np.linalg.eigvalsh(dense)[3:3 + nev]
    assert r.converged >= nev and r.restarts == 0
    assert r.applications <= n - 3 + 8  # at most one dependent block beyond the space
    assert np.allclose(r.values, ref, rtol=1e-9, atol=1e-12)


def test_bad_sizes_are_refused(comm, system):
    p, H, dense = system
    apply_a, apply_h, sigma = _operators(comm, H, dense)
    lo, hi = H.getOwnershipRange()
    with pytest.raises(ValueError, match="nev <= keep"):
        block_krylov_schur(comm, apply_a, ShiftInvert(sigma, apply_h),
                           deterministic_block(lo, hi, 8), 20, 1e-9, 24, 16, 10)


def test_chebyshev_filter_is_the_polynomial_of_h(comm, system):
    """T_d((c - H) / e) x by the three-term recurrence equals the polynomial applied to the
    eigenvalues (numpy's Chebyshev series on LAPACK's spectrum), and the eigenvalue map
    inverts it below the cut."""
    from numpy.polynomial import chebyshev as C

    p, H, dense = system
    lo, hi = H.getOwnershipRange()
    values, vectors = np.linalg.eigh(dense)
    cut, upper, degree = values[40], values[-1] * 1.01, 9
    filt = Chebyshev(lambda x: (dense @ gather_rows(comm, x))[lo:hi], cut, upper, degree)
    x = deterministic_block(0, len(dense), 3)
    series = C.chebval((0.5 * (upper + cut) - values) / (0.5 * (upper - cut)),
                       [0] * degree + [1])
    ref = vectors @ (series[:, None] * (vectors.T @ x))
    got = gather_rows(comm, filt(x[lo:hi]))
    assert np.abs(got - ref).max() <= 1e-10 * np.abs(ref).max()
    assert np.all(np.abs(series[40:]) <= 1 + 1e-12) and np.all(series[:40] > 1)
    assert np.allclose(filt.eigenvalues(series[3:40]), values[3:40], rtol=1e-9, atol=0)
    with pytest.raises(ValueError, match="cut"):
        Chebyshev(filt.apply_h, upper, cut, 3)


@pytest.mark.parametrize("transform", ["negated", "chebyshev"])
def test_lowest_pairs_from_products_only_against_lapack(comm, system, transform):
    """The same block Krylov-Schur on A = -H (plain block Lanczos) and on a Chebyshev filter
    of H: LAPACK's nev lowest pairs with thick restarts; the residuals it stops on are
    the dense ||H y - lambda y||, and no column of the translations enters."""
    p, H, dense = system
    nev, tol = 20, 1e-8
    lo, hi = H.getOwnershipRange()
    values = np.linalg.eigvalsh(dense)
    ref = values[3:3 + nev]

    def apply_h(x):
        return (dense @ gather_rows(comm, x))[lo:hi]

    if transform == "negated":
        apply_a, tr = (lambda x: -apply_h(x)), Negated()
    else:
        apply_a = tr = Chebyshev(apply_h, values[3 + 32], values[-1] * 1.01, 6)
    r = block_krylov_schur(comm, apply_a, tr, deterministic_block(lo, hi, 8), nev, tol,
                           48, 28, 500, constraints=_translations(comm, H, p.n))
    _assert_lapack_pairs(comm, p, dense, r, ref, tol, floor=1e-13)
    # the residual tests: free for -H (the decomposition's), products of the Ritz vectors
    # with H for the filter
    assert (r.products == 0) if transform == "negated" else (r.products >= nev)

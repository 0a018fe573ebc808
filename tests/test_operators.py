"""Distributed operators against dense numpy references from gathered positions.

References are built here from the gathered positions and O(N^2) brute-force
contacts, never from granmpi.operators. Dense copies are gathered on every
rank, so every assertion is on values that all ranks share.
"""

import dataclasses

import numpy as np
import pytest
from mpi4py import MPI
from petsc4py import PETSc

from granmpi.contacts import brute_force
from granmpi.errors import InputError
from granmpi.operators import (DAMPING_MODELS, Damping, assemble_hessian, contact_hessian,
                               compatibility_matrix, contact_geometry,
                               damping_operator, destroying, to_dense)
from granmpi.packing import Packing, make_packing

from conftest import gather_rows
from references import brute_force_contacts, dense_operator

N, PHI, SEED = 300, 0.74, 3
ETA_S, ETA_N, ETA_T = 0.3, 0.2, 0.07


@pytest.fixture(scope="module")
def packing():
    return make_packing(MPI.COMM_WORLD, N, PHI, seed=SEED, spring_constant=1.7)


@pytest.fixture(scope="module")
def ref(packing):
    """Brute-force contacts and dense operators from the gathered positions."""
    x = gather_rows(packing.comm, packing.positions)
    box, sigma, k = packing.box, packing.attrs["diameter"], packing.attrs["spring_constant"]
    i, j, n, r, nn = brute_force_contacts(x, box, sigma)
    perp = np.eye(3) - nn
    tension = (k * (sigma - r) / r)[:, None, None]
    a = np.zeros((len(i), x.shape[0], 3))
    a[np.arange(len(i)), i] = n
    a[np.arange(len(i)), j] = -n
    return dict(
        x=x, i=i, j=j, n=n, r=r, k=k, sigma=sigma,
        H=dense_operator(x.shape[0], i, j, -k * nn),
        K=dense_operator(x.shape[0], i, j, -(k * nn - tension * perp)),
        Gt=dense_operator(x.shape[0], i, j, -ETA_T * perp),
        Gn_t=dense_operator(x.shape[0], i, j, -(ETA_N * nn + ETA_T * perp)),
        A=a.reshape(len(i), -1))


def _close(a, b, rel=1e-12):
    return np.abs(a - b).max() <= rel * np.abs(b).max()


def _annihilates(mat):
    """The attached null space passes NullSpace.test (wrappers destroyed here)."""
    with destroying(mat.getNullSpace()) as nullspace:
        return nullspace.test(mat)


def _vec(mat, values, offset):
    v = mat.createVecs("right")
    lo = 3 * offset
    with v as a:
        a[:] = values[lo:lo + v.getLocalSize()]
    return v


# ------------------------------------------------------------- geometry

def test_contact_geometry_matches_brute_force(packing, ref):
    i, j, n, r = contact_geometry(packing)
    pairs = gather_rows(packing.comm, np.stack([i, j], axis=1))
    assert np.array_equal(pairs, np.stack([ref["i"], ref["j"]], axis=1))
    assert np.abs(gather_rows(packing.comm, n) - ref["n"]).max() < 1e-12
    assert np.abs(gather_rows(packing.comm, r) - ref["r"]).max() < 1e-12
    assert len(pairs) == packing.n_contacts


def test_stale_contacts_raise_on_every_rank(packing):
    """One rank's contacts differ: every rank raises (nobody hangs)."""
    contacts = packing.contacts[1:] if packing.comm.rank == 0 else packing.contacts
    stale = dataclasses.replace(packing, contacts=contacts)
    with pytest.raises(InputError, match="packing.contacts"):
        contact_geometry(stale)
    with pytest.raises(InputError, match="packing.contacts"):
        assemble_hessian(stale)


# ------------------------------------------------------------- Hessian

def test_hessian_matches_dense_reference(dense_h, ref):
    assert _close(dense_h, ref["H"])


def test_hessian_layout_and_exact_preallocation(packing, hessian):
    info = hessian.getInfo()  # summed over ranks
    assert info["nz_unneeded"] == 0 and info["mallocs"] == 0
    assert info["nz_used"] == 9 * (N + 2 * packing.n_contacts)
    assert hessian.getSize() == (3 * packing.n, 3 * packing.n)
    assert hessian.getBlockSize() == 3 and "aij" in hessian.getType()
    lo = 3 * packing.offset
    assert hessian.getOwnershipRange() == (lo, lo + 3 * len(packing.positions))
    assert hessian.getOptionsPrefix() == "granmpi_hessian_"


def test_hessian_is_k_at_a(packing, dense_h, ref):
    with destroying(compatibility_matrix(packing)) as a:
        assert a.getSize() == (packing.n_contacts, 3 * packing.n)
        assert a.getInfo()["nz_unneeded"] == 0
        dense_a = to_dense(a)
    assert _close(dense_a, ref["A"])
    assert _close(ref["k"] * dense_a.T @ dense_a, dense_h)


def test_trace_is_k_n_z(packing, dense_h, ref):
    z = packing.attrs["z"]
    assert z == 2.0 * len(ref["i"]) / packing.n
    assert np.trace(dense_h) == pytest.approx(ref["k"] * packing.n * z, rel=1e-12)


def test_three_zero_modes_and_translation_null_space(hessian, dense_h, ref):
    assert np.bincount(np.r_[ref["i"], ref["j"]]).min() >= 4  # rattlers were removed
    ev = np.linalg.eigvalsh(dense_h)
    zero = np.abs(ev) < 1e-10 * ev[-1]
    assert zero.sum() == 3 and ev[3] > 1e-6 * ev[-1]
    assert _annihilates(hessian)
    with destroying(hessian.getNullSpace(), hessian.getNearNullSpace(),
                    hessian.createVecs("left")) as (nullspace, near, out):
        translations, near_vecs = nullspace.getVecs(), near.getVecs()  # near: for GAMG
        assert len(translations) == 3 and len(near_vecs) == 3
        for t in translations:
            assert t.norm() == pytest.approx(1.0, rel=1e-14)
            hessian.mult(t, out)
            assert out.norm() < 1e-12
        for v in translations + near_vecs:  # our references, not the null space's
            v.destroy()


def test_hessian_is_symmetric(hessian, dense_h):
    assert np.array_equal(dense_h, dense_h.T)
    assert hessian.isSymmetric(0.0)
    assert hessian.isSymmetricKnown() == (True, True)


# ------------------------------------------------------------- stressed Hessian

@pytest.fixture(scope="module")
def dense_k(packing):
    with destroying(assemble_hessian(packing, stressed=True)) as k:
        assert _annihilates(k) and k.isSymmetric(0.0)
        assert k.getInfo()["nz_unneeded"] == 0
        return to_dense(k)


def test_stressed_hessian_matches_reference_and_is_psd(dense_k, dense_h, ref):
    assert _close(dense_k, ref["K"])
    assert not _close(dense_k, dense_h, rel=1e-6)
    ev = np.linalg.eigvalsh(dense_k)
    assert (np.abs(ev) < 1e-10 * ev[-1]).sum() == 3
    assert ev[3] > -1e-10  # a minimum: nothing negative beyond the translations


def test_stressed_hessian_is_minus_the_force_derivative(packing, dense_k, ref):
    """Central differences of brute-force forces, an independent physics check."""
    x, h, k = ref["x"], 1e-6, ref["k"]
    for col in (0, 1, 2, 3 * (N // 2) + 1, 3 * N - 1):
        step = np.zeros_like(x)
        step.flat[col] = h
        fp, _ = brute_force(x + step, packing.box, ref["sigma"], k)
        fm, _ = brute_force(x - step, packing.box, ref["sigma"], k)
        derivative = -(fp - fm).ravel() / (2 * h)
        assert np.abs(derivative - dense_k[:, col]).max() < 1e-7 * k


# ------------------------------------------------------------- damping

def test_tangential_damping_matches_reference_and_does_not_commute(packing, hessian, dense_h, ref):
    with damping_operator("tangential", hessian, packing, eta_n=0.0, eta_t=ETA_T) as g:
        assert g.scale == 0 and g.hessian_factor == 0
        assert _annihilates(g.matrix)
        gt = to_dense(g.matrix)
    with damping_operator("tangential", hessian, packing, eta_n=ETA_N, eta_t=ETA_T) as g:
        gnt = to_dense(g.matrix)
    assert _close(gt, ref["Gt"]) and _close(gnt, ref["Gn_t"])
    scale = np.abs(gt).max() * np.abs(dense_h).max()
    assert np.abs(gt @ dense_h - dense_h @ gt).max() > 1e-3 * scale
    gn = ETA_N / ref["k"] * dense_h
    assert (np.abs(gn @ dense_h - dense_h @ gn).max()
            < 1e-13 * np.abs(gn).max() * np.abs(dense_h).max())


@pytest.mark.parametrize("model", DAMPING_MODELS)
def test_damping_mult_matches_dense_gamma(packing, hessian, dense_h, ref, model):
    identity = np.eye(3 * packing.n)
    expected = {"stokes": ETA_S * identity, "normal": ETA_N / ref["k"] * dense_h,
                "mixed": ETA_S * identity + ETA_N / ref["k"] * dense_h,
                "tangential": ref["Gn_t"]}[model]
    values = np.random.default_rng(1).standard_normal(3 * packing.n)
    v = _vec(hessian, values, packing.offset)
    out = v.duplicate()
    out.set(np.nan)  # mult must overwrite, never read, the output
    with damping_operator(model, hessian, packing, eta_s=ETA_S, eta_n=ETA_N, eta_t=ETA_T) as g:
        assert isinstance(g, Damping) and (g.matrix is None) == (model != "tangential")
        g.mult(hessian, v, out)
    result = gather_rows(packing.comm, out.getArray().copy())
    v.destroy()
    out.destroy()
    assert _close(result, expected @ values)


@pytest.mark.parametrize("kwargs,words", [
    (dict(model="viscous"), ["viscous", "stokes"]),
    (dict(model="stokes", eta_s=-0.1), ["eta_s"]),
    (dict(model="normal", eta_n=float("nan")), ["eta_n"]),
    (dict(model="mixed", eta_t=-1.0), ["eta_t"]),
    (dict(model="tangential", eta_t=0.0), ["eta_t", "positive"]),
])
def test_bad_damping_input_raises(packing, hessian, kwargs, words):
    with pytest.raises(InputError) as info:
        damping_operator(hessian=hessian, packing=packing, **kwargs)
    for word in words:
        assert word in str(info.value)


@pytest.mark.parametrize("model", ["normal", "mixed"])
def test_normal_dashpots_with_the_stressed_hessian_are_a_separate_matrix(packing, ref, model):
    # with the stressed K, Gamma is still eta_s I + (eta_n/k) H (unstressed H), held apart
    with destroying(assemble_hessian(packing, stressed=True)) as k:
        with damping_operator(model, k, packing, eta_s=ETA_S, eta_n=ETA_N) as damping:
            assert damping.matrix is not None and damping.hessian_factor == 0.0
            eta_s = ETA_S if model == "mixed" else 0.0
            assert damping.scale == eta_s
            expected = ETA_N / ref["k"] * ref["H"]
            assert np.abs(to_dense(damping.matrix) - expected).max() < 1e-13


# ------------------------------------------------------------- types and helpers

@pytest.mark.parametrize("mat_type", ["baij", "sbaij"])
def test_matrix_type_from_the_options_database(packing, dense_h, mat_type):
    prefix = f"test_operators_{mat_type}_"
    options = PETSc.Options()
    options.setValue(prefix + "mat_type", mat_type)
    try:
        with destroying(assemble_hessian(packing, prefix=prefix)) as h:
            assert mat_type in h.getType()
            assert h.getInfo()["nz_unneeded"] == 0 and h.getInfo()["mallocs"] == 0
            assert np.array_equal(to_dense(h), dense_h)
    finally:
        options.delValue(prefix + "mat_type")


@pytest.mark.parametrize("build,mat_type", [(assemble_hessian, "dense"),
                                            (compatibility_matrix, "baij")])
def test_unsupported_matrix_type_raises(packing, build, mat_type):
    prefix = f"test_operators_bad_{mat_type}_"
    PETSc.Options().setValue(prefix + "mat_type", mat_type)
    try:
        with pytest.raises(InputError, match=f"{prefix}mat_type \\w*{mat_type}"):
            build(packing, prefix=prefix)
    finally:
        PETSc.Options().delValue(prefix + "mat_type")


def test_to_dense_refuses_large_matrices(comm):
    big = PETSc.Mat().createAIJ(30003, nnz=1, comm=comm)
    big.assemble()
    with destroying(big):
        with pytest.raises(InputError, match="30003"):
            to_dense(big)


@pytest.mark.invariance
@pytest.mark.parametrize("stressed", [False, True])
def test_same_hessian_on_any_rank_count(packing, stressed):
    """Against a serial packing; and bitwise, from the very same positions."""
    serial = make_packing(MPI.COMM_SELF, N, PHI, seed=SEED, spring_constant=1.7)
    x = gather_rows(packing.comm, packing.positions)
    contacts = gather_rows(packing.comm, packing.contacts)
    same = Packing(MPI.COMM_SELF, packing.box, x, 0, packing.n, contacts,
                   packing.n_contacts, dict(packing.attrs))
    with destroying(assemble_hessian(packing, stressed), assemble_hessian(serial, stressed),
                    assemble_hessian(same, stressed)) as (h, hs, h1):
        dense, dense_serial, dense_same = to_dense(h), to_dense(hs), to_dense(h1)
    drift = np.abs(x - serial.positions).max()  # the packing's own invariance
    assert drift <= 1e-9
    assert np.abs(dense - dense_serial).max() <= 1e-12 + 100 * drift
    assert np.array_equal(dense, dense_same)


# ------------------------------------------------------------- matrix-free H

@pytest.mark.parametrize("stressed", [False, True])
def test_contact_hessian_matches_dense_reference(packing, ref, stressed):
    """mult, multAdd (also in place), multTranspose and the diagonal against the dense H/K."""
    dense = ref["K" if stressed else "H"]
    rng = np.random.default_rng(5)
    xs, ws = rng.normal(size=(2, 3, dense.shape[0]))
    with destroying(contact_hessian(packing, stressed)) as mat:
        assert mat.getSize() == (3 * packing.n, 3 * packing.n)
        assert mat.getOwnershipRange() == (3 * packing.offset,
                                           3 * (packing.offset + len(packing.positions)))
        assert mat.getAttr("granmpi_stressed") is stressed
        assert _annihilates(mat)
        for x, w in zip(xs, ws):
            with destroying(_vec(mat, x, packing.offset), _vec(mat, w, packing.offset),
                            mat.createVecs("left")) as (xv, wv, yv):
                want = dense @ x
                mat.mult(xv, yv)
                assert _close(gather_rows(packing.comm, yv.getArray()), want, 1e-13)
                mat.multTranspose(xv, yv)
                assert _close(gather_rows(packing.comm, yv.getArray()), want, 1e-13)
                mat.multAdd(xv, wv, yv)
                assert _close(gather_rows(packing.comm, yv.getArray()), want + w, 1e-13)
                mat.multAdd(xv, wv, wv)  # y = w + H x in place
                assert _close(gather_rows(packing.comm, wv.getArray()), want + w, 1e-13)
        with destroying(mat.getDiagonal()) as d:
            assert _close(gather_rows(packing.comm, d.getArray()), np.diag(dense), 1e-14)


@pytest.mark.invariance
def test_contact_hessian_is_bitwise_the_same_on_any_rank_count(packing):
    """Each row sums its partners in global order: the product does not depend on the split."""
    x = gather_rows(packing.comm, packing.positions)
    contacts = gather_rows(packing.comm, packing.contacts)
    same = Packing(MPI.COMM_SELF, packing.box, x, 0, packing.n, contacts,
                   packing.n_contacts, dict(packing.attrs))
    v = np.random.default_rng(8).normal(size=3 * packing.n)
    with destroying(contact_hessian(packing), contact_hessian(same)) as (mat, serial):
        with destroying(_vec(mat, v, packing.offset), mat.createVecs("left"),
                        _vec(serial, v, 0), serial.createVecs("left")) as (xv, yv, xs, ys):
            mat.mult(xv, yv)
            serial.mult(xs, ys)
            assert np.array_equal(gather_rows(packing.comm, yv.getArray()), ys.getArray())

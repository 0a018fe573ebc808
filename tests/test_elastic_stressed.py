"""Sound speeds from the wave tensor (H and the stressed K) against the strain moduli of
the unstressed network, a dense pseudo-inverse, a quadrature over directions and a
single-rank run of the same packing."""

import numpy as np
import pytest
from mpi4py import MPI

from granmpi.elastic import elastic_moduli, isotropic_wave_moduli, wave_speeds, wave_tensor
from granmpi.operators import assemble_hessian, destroying
from granmpi.packing import Packing, make_packing

from conftest import gather_rows
from references import brute_force_contacts, dense_operator


@pytest.fixture(scope="module")
def system():
    p = make_packing(MPI.COMM_WORLD, 200, 0.74, seed=13)
    H, K = assemble_hessian(p), assemble_hessian(p, stressed=True)
    yield p, H, K
    H.destroy()
    K.destroy()


def _sphere_average(f, order=8):
    """<f(q)> over unit vectors q: Gauss-Legendre in cos(theta) times a uniform phi grid
    (exact for polynomials of degree below ``order``)."""
    z, w = np.polynomial.legendre.leggauss(order)
    phi = 2 * np.pi * np.arange(2 * order) / (2 * order)
    total = 0.0
    for zi, wi in zip(z, w):
        s = np.sqrt(1 - zi * zi)
        for ph in phi:
            total += wi / 2 / len(phi) * f(np.array([s * np.cos(ph), s * np.sin(ph), zi]))
    return total


def _quadrature_moduli(form):
    """(rho c_L^2, rho c_T^2) of a 9 x 9 form by averaging the acoustic tensor over q."""
    A = form.reshape(3, 3, 3, 3)

    def acoustic(q):
        return np.einsum("abcd,b,d->ac", A, q, q)

    longitudinal = _sphere_average(lambda q: q @ acoustic(q) @ q)
    trace = _sphere_average(lambda q: np.trace(acoustic(q)))
    return longitudinal, (trace - longitudinal) / 2


def _dense_reference(p, stressed):
    """Affine and relaxed 9 x 9 forms from brute-force contacts, a dense K and lstsq."""
    x = gather_rows(p.comm, p.positions)
    k, sigma = p.attrs["spring_constant"], p.attrs["diameter"]
    i, j, n, r, nn = brute_force_contacts(x, np.asarray(p.box), sigma)
    t = -k * (sigma - r) / r if stressed else np.zeros_like(r)
    kc = k * nn + t[:, None, None] * (np.eye(3) - nn)  # the contact's form
    dense = dense_operator(p.n, i, j, -kc)
    d = r[:, None] * n  # x_i - x_j, minimum image
    affine = np.zeros((9, 9))
    xi = np.zeros((3 * p.n, 9))
    for col in range(9):
        F = np.zeros((3, 3))
        F.flat[col] = 1.0
        force = np.einsum("cab,cb->ca", kc, d @ F.T)  # K_c F d_c
        field = np.zeros((p.n, 3))
        np.add.at(field, i, force)
        np.add.at(field, j, -force)
        xi[:, col] = field.ravel()
        for col2 in range(9):
            G = np.zeros((3, 3))
            G.flat[col2] = 1.0
            affine[col, col2] = np.einsum("ca,cab,cb->", d @ F.T, kc, d @ G.T)
    sol = np.linalg.lstsq(dense, xi, rcond=1e-12)[0]
    return affine, affine - xi.T @ sol


def test_isotropic_average_formulas_against_a_quadrature():
    rng = np.random.default_rng(3)
    form = rng.normal(size=(9, 9))
    form = form + form.T
    cl2, ct2 = isotropic_wave_moduli(form)
    ql2, qt2 = _quadrature_moduli(form)
    assert cl2 == pytest.approx(ql2, rel=1e-12)
    assert ct2 == pytest.approx(qt2, rel=1e-12)


def test_unstressed_wave_speeds_are_the_strain_moduli(system):
    p, H, _ = system
    m = elastic_moduli(p, H)
    w = wave_speeds(p, H)
    assert not w["stressed"]
    A = w["wave_tensor"].reshape(3, 3, 3, 3)  # depends on sym(F) only
    assert np.abs(A - A.transpose(1, 0, 2, 3)).max() < 1e-9 * np.abs(A).max()
    rho = m["density"]
    assert w["rho_c_L2"] == pytest.approx(m["bulk_modulus"] + 4 * m["shear_modulus"] / 3,
                                          rel=1e-9)
    assert w["rho_c_T2"] == pytest.approx(m["shear_modulus"], rel=1e-9)
    assert w["c_L"] == pytest.approx(m["c_L"], rel=1e-9)
    assert w["c_T"] == pytest.approx(m["c_T"], rel=1e-9)
    assert w["rho_c_L2_affine"] == pytest.approx(
        m["bulk_modulus_affine"] + 4 * m["shear_modulus_affine"] / 3, rel=1e-12)
    assert w["rho_c_T2_affine"] == pytest.approx(m["shear_modulus_affine"], rel=1e-12)
    assert w["density"] == pytest.approx(rho, rel=1e-15)


@pytest.mark.parametrize("stressed", [False, True])
def test_wave_tensor_against_dense_lstsq(system, stressed):
    p, H, K = system
    mat = K if stressed else H
    affine, relaxed, its = wave_tensor(p, mat, rtol=1e-12)
    ref_aff, ref_rel = _dense_reference(p, stressed)
    scale = np.abs(ref_rel).max()
    assert np.abs(affine - ref_aff).max() < 1e-12 * np.abs(ref_aff).max()
    assert np.abs(relaxed - ref_rel).max() < 1e-8 * scale
    V = np.prod(p.box)
    rho = p.n * p.attrs["mass"] / V
    cl2, ct2 = _quadrature_moduli(ref_rel / V)
    w = wave_speeds(p, mat, rtol=1e-12)
    assert w["c_L"] == pytest.approx(np.sqrt(cl2 / rho), rel=1e-8)
    assert w["c_T"] == pytest.approx(np.sqrt(ct2 / rho), rel=1e-8)
    assert len(its) == 9 and np.all(its > 0)
    # plane waves cost energy: the acoustic tensor Q(q) is positive definite for every q
    # (the 9 x 9 form of K is not: a rotation lowers the energy against the repulsive
    # prestress to second order)
    A = relaxed.reshape(3, 3, 3, 3)
    for q in np.random.default_rng(0).normal(size=(20, 3)):
        assert np.linalg.eigvalsh(np.einsum("abcd,b,d->ac", A, q, q)).min() > 0
    if stressed:  # the prestress is felt: the form is not a function of sym(F)
        A = relaxed.reshape(3, 3, 3, 3)
        assert np.abs(A - A.transpose(1, 0, 2, 3)).max() > 1e-6 * scale


def test_rotations_feel_the_prestress_only(system):
    """A rigid rotation W (antisymmetric) stretches no contact to first order: K_c W r_c =
    -f_c W n_c, whose sum is W times the net force, zero at force balance, so nothing relaxes,
    and the energy is the prestress term alone, W_ab W_ad sigma_bd with the virial stress
    sigma = -(1/V) sum_c f_c r_c n_c n_c^T (repulsive contacts: negative)."""
    p, _, K = system
    x = gather_rows(p.comm, p.positions)
    k, sigma0 = p.attrs["spring_constant"], p.attrs["diameter"]
    _, _, n, r, nn = brute_force_contacts(x, np.asarray(p.box), sigma0)
    V = np.prod(p.box)
    stress = -np.einsum("c,cab->ab", k * (sigma0 - r) * r, nn) / V
    affine, relaxed, _ = wave_tensor(p, K)
    for a, b in ((0, 1), (0, 2), (1, 2)):
        W = np.zeros((3, 3))
        W[a, b], W[b, a] = 1 / np.sqrt(2), -1 / np.sqrt(2)
        expected = np.einsum("ab,ad,bd->", W, W, stress)
        assert W.ravel() @ affine @ W.ravel() / V == pytest.approx(expected, rel=1e-10)
        assert W.ravel() @ relaxed @ W.ravel() / V == pytest.approx(expected, rel=1e-8)


def test_stressed_sound_speeds_are_below_the_unstressed_ones(system):
    p, H, K = system
    h, s = wave_speeds(p, H), wave_speeds(p, K)
    assert s["stressed"]
    assert 0 < s["c_T"] < h["c_T"] and 0 < s["c_L"] < h["c_L"]  # repulsive prestress softens


def test_failed_solve_is_a_convergence_error(system):
    from granmpi.errors import ConvergenceError

    p, _, K = system
    with pytest.raises(ConvergenceError, match="did not converge"):
        wave_speeds(p, K, max_it=2)


@pytest.mark.invariance
@pytest.mark.parametrize("stressed", [False, True])
def test_same_speeds_on_any_rank_count(system, stressed):
    p, H, K = system
    comm = p.comm
    x = gather_rows(comm, p.positions)
    contacts = gather_rows(comm, p.contacts)
    same = Packing(MPI.COMM_SELF, p.box, x, 0, p.n, contacts, p.n_contacts, dict(p.attrs))
    w = wave_speeds(p, K if stressed else H, rtol=1e-12)
    with destroying(assemble_hessian(same, stressed=stressed)) as m1:
        w1 = wave_speeds(same, m1, rtol=1e-12)
    for key in ("c_L", "c_T", "rho_c_L2", "rho_c_T2"):
        assert w[key] == pytest.approx(w1[key], rel=1e-10), key
    for key in ("rho_c_L2_affine", "rho_c_T2_affine"):
        assert w[key] == w1[key], key  # exact sums: bitwise

"""Elastic moduli against direct formulas and a dense pseudo-inverse."""

import numpy as np
import pytest
from mpi4py import MPI
from scipy.spatial.transform import Rotation

from granmpi.elastic import BULK_STRAIN, elastic_moduli, shear_strains, strain_energies
from granmpi.operators import assemble_hessian, compatibility_matrix, contact_geometry, to_dense
from granmpi.packing import make_packing

from conftest import gather_rows


@pytest.fixture(scope="module")
def system():
    p = make_packing(MPI.COMM_WORLD, 300, 0.74, seed=11)
    H = assemble_hessian(p)
    yield p, H
    H.destroy()


def _geometry(p):
    _, _, n, r = contact_geometry(p)
    return gather_rows(p.comm, n), gather_rows(p.comm, r)


def test_affine_part_against_born_formulas(system):
    p, H = system
    n, r = _geometry(p)
    V, k = np.prod(p.box), p.attrs["spring_constant"]
    m = elastic_moduli(p, H)
    assert m["bulk_modulus_affine"] == pytest.approx(k * (r**2).sum() / (9 * V), rel=1e-12)
    born_xy = k * (r**2 * n[:, 0] ** 2 * n[:, 1] ** 2).sum() / V  # simple shear xy
    affine, _, _ = strain_energies(p, H, shear_strains()[:1])
    assert 2 * affine[0] / V == pytest.approx(born_xy, rel=1e-12)


def test_non_affine_relaxation_against_dense_pseudo_inverse(system):
    p, H = system
    n, r = _geometry(p)
    A = compatibility_matrix(p)
    Ad, Hd = to_dense(A), to_dense(H)
    A.destroy()
    k = p.attrs["spring_constant"]
    strains = [BULK_STRAIN] + shear_strains()
    affine, relaxed, _ = strain_energies(p, H, strains, rtol=1e-12)
    Hplus = np.linalg.pinv(Hd, rcond=1e-10, hermitian=True)
    for eps, e_aff, e_rel in zip(strains, affine, relaxed):
        b = r * np.einsum("ca,ab,cb->c", n, eps, n)
        xi = k * Ad.T @ b
        assert e_aff == pytest.approx(0.5 * k * b @ b, rel=1e-12)
        assert e_rel == pytest.approx(0.5 * k * b @ b - 0.5 * xi @ Hplus @ xi, rel=1e-8)
        assert 0 < e_rel < e_aff  # relaxation lowers the energy, the network stays rigid


def test_shear_modulus_does_not_depend_on_strain_axes(system):
    p, H = system
    volume = np.prod(p.box)
    m = elastic_moduli(p, H)
    spread = m["shear_components"].std()
    for seed in range(3):
        R = Rotation.random(random_state=seed).as_matrix()
        _, relaxed, _ = strain_energies(p, H, shear_strains(R))
        G_rot = 2 * relaxed / volume
        assert G_rot.mean() == pytest.approx(m["shear_modulus"], rel=1e-8)  # trace: exact
        assert np.all(np.abs(G_rot - m["shear_modulus"]) < 5 * spread)


def test_sound_speeds_and_density(system):
    p, H = system
    m = elastic_moduli(p, H)
    rho = p.n * p.attrs["mass"] / np.prod(p.box)
    assert m["density"] == pytest.approx(rho)
    assert m["c_T"] == pytest.approx(np.sqrt(m["shear_modulus"] / rho))
    assert m["c_L"] == pytest.approx(np.sqrt((m["bulk_modulus"] + 4 * m["shear_modulus"] / 3)
                                             / rho))
    assert 0 < m["shear_modulus"] < m["shear_modulus_affine"]
    assert 0 < m["bulk_modulus"] < m["bulk_modulus_affine"]

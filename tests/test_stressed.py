"""The stressed linearisation (``--hessian-model stressed``) against dense numpy references.

References are written here from the gathered positions and O(N^2)
brute-force contacts: the stressed Hessian K (with the prestress term), the
unstressed H, a finite-difference Hessian of the harmonic energy, the
dense DPD-VV of the paper notes with K and Gamma = eta_s I + (eta_n/k) H,
and K^(-1/2) from LAPACK. Assertions are on gathered values, the same on
every rank.
"""

import os

import h5py
import numpy as np
import pytest
from mpi4py import MPI

from granmpi.cli import main
from granmpi.contacts import brute_force
from granmpi.dynamics import Integrator
from granmpi.errors import InputError
from granmpi.io import write_packing
from granmpi.log import get_logger
from granmpi.dynamics import MDConfig, run_md
from granmpi.observables import ModeKineticEnergyCalculator
from granmpi.operators import (assemble_hessian, contact_hessian, damping_operator, destroying,
                               to_dense)
from granmpi.packing import make_packing
from granmpi.sampling import ExactSampler, inverse_sqrt

from conftest import copy_shared, gather_rows
from references import brute_force_contacts, dense_operator, dpdvv_reference

COMM = MPI.COMM_WORLD
N, SEED = 64, 3
LOG = get_logger(COMM)


@pytest.fixture(scope="module")
def packing():
    return make_packing(COMM, N, 0.74, seed=SEED)


@pytest.fixture(scope="module")
def ref(packing):
    """Dense H and K from brute-force contacts of the gathered positions."""
    x = gather_rows(COMM, packing.positions)
    box, sigma, k = packing.box, packing.attrs["diameter"], packing.attrs["spring_constant"]
    i, j, n, r, nn = brute_force_contacts(x, box, sigma)
    t = (k * (sigma - r) / r)[:, None, None]

    def dense(blocks):
        return dense_operator(len(x), i, j, blocks)

    return dict(x=x, box=box, k=k, H=dense(-k * nn), K=dense(-(k * nn - t * (np.eye(3) - nn))))


def test_stressed_hessian_is_the_finite_difference_hessian_of_the_energy(packing, ref):
    x, box = ref["x"], ref["box"]
    n = len(x)
    step = 1e-6
    fd = np.empty((3 * n, 3 * n))
    for col in range(3 * n):
        e = np.zeros(3 * n)
        e[col] = step
        fp = brute_force(x + e.reshape(n, 3), box)[0].ravel()
        fm = brute_force(x - e.reshape(n, 3), box)[0].ravel()
        fd[:, col] = -(fp - fm) / (2 * step)
    assert np.abs(fd - fd.T).max() < 1e-6
    assert np.abs(ref["K"] - fd).max() < 1e-6 * np.abs(fd).max()
    # the prestress term is not small against the rounding: H is far from fd
    assert np.abs(ref["H"] - fd).max() > 1e-3 * np.abs(fd).max()
    for build in (assemble_hessian, contact_hessian):
        with destroying(build(packing, stressed=True)) as K:
            assert K.getAttr("granmpi_stressed")
            dense = _dense_of(K, packing)
            assert np.abs(dense - fd).max() < 1e-6 * np.abs(fd).max()


def _dense_of(mat, packing):
    """A dense copy of any Mat (also matrix-free) by products with the unit vectors."""
    x, y = mat.createVecs()
    n3 = mat.getSize()[0]
    lo, hi = mat.getOwnershipRange()
    out = np.empty((n3, n3))
    for col in range(n3):
        with x as a:
            a[:] = 0.0
            if lo <= col < hi:
                a[col - lo] = 1.0
        mat.mult(x, y)
        out[:, col] = gather_rows(COMM, y.getArray(readonly=True))
    x.destroy()
    y.destroy()
    return out


def _initial(n, seed=5):
    rng = np.random.default_rng(seed)
    u = 1e-2 * rng.standard_normal((n, 3))
    v = 1e-2 * rng.standard_normal((n, 3))
    return u.ravel(), (v - v.mean(axis=0)).ravel()


@pytest.mark.parametrize("model,build", [("stokes", contact_hessian), ("normal", contact_hessian),
                                         ("mixed", assemble_hessian),
                                         ("tangential", contact_hessian)])
def test_stressed_dpdvv_matches_the_dense_reference(packing, ref, model, build):
    mass, dt, B, seed = 1.0, 0.02, 1e-3, 11
    eta = dict(eta_s=0.3, eta_n=0.4, eta_t=0.1)
    n = packing.n
    K, H = ref["K"], ref["H"]
    gamma = {"stokes": eta["eta_s"] * np.eye(3 * n), "normal": eta["eta_n"] * H,
             "mixed": eta["eta_s"] * np.eye(3 * n) + eta["eta_n"] * H}.get(model)
    u0, v0 = _initial(n)
    lo, hi = 3 * packing.offset, 3 * (packing.offset + len(packing.positions))
    with destroying(build(packing, stressed=True)) as Kmat:
        with damping_operator(model, Kmat, packing, **eta) as damping:
            if model == "tangential":
                gamma = to_dense(damping.matrix)
            with Integrator(Kmat, damping, mass, dt, B, seed, packing.offset,
                            len(packing.positions)) as integ:
                integ.restore(dict(u=u0[lo:hi], v=v0[lo:hi], step=0))
                integ.run(40)
                u = gather_rows(COMM, integ.u.getArray())
                v = gather_rows(COMM, integ.v.getArray())
                remove = integ.remove_mean_force
    ru, rv = dpdvv_reference(K, gamma, u0, v0, 40, dt, mass, B, seed, remove)
    assert np.abs(u - ru).max() <= 1e-10 * np.abs(ru).max()
    assert np.abs(v - rv).max() <= 1e-10 * np.abs(rv).max()
    # with H in place of K the trajectory is measurably different
    hu, _ = dpdvv_reference(H, gamma, u0, v0, 40, dt, mass, B, seed, remove)
    assert np.abs(hu - ru).max() > 1e4 * np.abs(u - ru).max()


def test_inverse_sqrt_against_lapack(packing, ref):
    K = ref["K"]
    lam, vec = np.linalg.eigh(K)
    assert lam[3] > 1e-6 and np.abs(lam[:3]).max() < 1e-10  # rigid: translations only
    f = np.zeros_like(lam)
    f[3:] = lam[3:] ** -0.5
    z = np.random.default_rng(1).standard_normal(3 * packing.n)
    expected = vec @ (f * (vec.T @ z))
    lo, hi = 3 * packing.offset, 3 * (packing.offset + len(packing.positions))
    with destroying(contact_hessian(packing, stressed=True)) as Kmat:
        rhs, out = Kmat.createVecs()
        rhs.setArray(z[lo:hi])
        it = inverse_sqrt(Kmat, rhs, out, rtol=1e-10)
        got = gather_rows(COMM, out.getArray())
        rhs.destroy()
        out.destroy()
    assert 5 < it < 3 * packing.n
    assert np.abs(got - expected).max() < 1e-8 * np.abs(expected).max()


def test_exact_sampler_with_the_stressed_hessian(packing, ref):
    B, eta_s = 1e-4, 0.4
    lam, vec = np.linalg.eigh(ref["K"])
    lo, hi = 3 * packing.offset, 3 * (packing.offset + len(packing.positions))
    with destroying(assemble_hessian(packing, stressed=True)) as K:
        for model in ("normal", "mixed"):
            with damping_operator(model, K, packing) as damping:
                with pytest.raises(InputError, match="only the stokes model"):
                    ExactSampler(packing, K, damping, B, 0)
        with damping_operator("stokes", K, packing, eta_s=eta_s) as damping, \
                ExactSampler(packing, K, damping, B, 7) as sampler:
            proj = ModeKineticEnergyCalculator(COMM, vec[lo:hi, 3:].T, 1.0)
            kin, pot, n_s = 0.0, 0.0, 200
            for s in range(n_s):
                sampler.sample(s)
                kin = kin + proj.sample(sampler.v)
                u = gather_rows(COMM, sampler.u.getArray())
                pot += 0.5 * u @ ref["K"] @ u
    kin /= n_s
    expected = B / (2 * eta_s)
    # each mode's K_l is (B / (2 eta_s)) chi^2_1 / 1: relative error sqrt(2 / n_s) per mode
    assert abs(kin.mean() / expected - 1) < 4 * np.sqrt(2 / (n_s * len(kin)))
    chi2 = np.mean(((kin - expected) / (expected * np.sqrt(2 / n_s))) ** 2)
    assert 0.7 < chi2 < 1.3, chi2
    # u K u / 2 = (B / (2 eta_s)) (3N - 3) in the mean: equipartition of the stressed modes
    pot_expected = expected * (3 * packing.n - 3)
    assert abs(pot / n_s / pot_expected - 1) < 4 * np.sqrt(2 / (n_s * (3 * packing.n - 3)))


@pytest.fixture(scope="module")
def stressed_file(module_tmp, packing):
    """A packing file with every mode of the stressed K stored, via granmpi modes."""
    path = os.path.join(module_tmp, "stressed.h5")
    write_packing(COMM, path, packing)
    assert main(["modes", path, "--nev", "all", "--method", "dense", "--store-vectors",
                 "--hessian-model", "stressed"]) == 0
    return path


def test_modes_of_the_stressed_hessian(stressed_file, ref):
    lam = np.linalg.eigvalsh(ref["K"])[3:]
    with h5py.File(stressed_file, "r") as f:
        stored = f["modes/eigenvalues"][()]
        assert f["modes"].attrs["hessian"] == "stressed"
        assert f["elastic"].attrs["bulk_modulus"] > 0
    assert np.abs(stored - lam).max() < 1e-10 * lam.max()
    assert np.abs(stored - np.linalg.eigvalsh(ref["H"])[3:]).max() > 1e-4


def test_elastic_holds_the_stressed_sound_speeds(stressed_file, packing, module_tmp):
    from granmpi.elastic import STRESSED_ELASTIC, elastic_moduli, wave_speeds

    with destroying(assemble_hessian(packing)) as H, \
            destroying(assemble_hessian(packing, stressed=True)) as K:
        unstressed, waves = elastic_moduli(packing, H), wave_speeds(packing, K)
    with h5py.File(stressed_file, "r") as f:
        e = f["elastic"]
        for key in ("c_L", "c_T", "bulk_modulus", "shear_modulus"):  # still H's moduli
            assert e.attrs[key] == pytest.approx(unstressed[key], rel=1e-9), key
        for key in ("c_L", "c_T", "rho_c_L2", "rho_c_T2", "cg_rtol"):
            assert e.attrs[f"{key}_stressed"] == pytest.approx(waves[key], rel=1e-9), key
        assert e["cg_iterations_stressed"].shape == (9,)
        assert e.attrs["c_T_stressed"] < e.attrs["c_T"]
    plain = os.path.join(module_tmp, "unstressed.h5")  # unstressed runs write none of them
    write_packing(COMM, plain, packing)
    assert main(["modes", plain, "--nev", "6", "--method", "dense"]) == 0
    with h5py.File(plain, "r") as f:
        assert not [k for k in list(f["elastic"].attrs) + list(f["elastic"])
                    if k.endswith("_stressed")]
        assert {f"{k}_stressed" for k in STRESSED_ELASTIC}.isdisjoint(f["elastic"].attrs)


def test_md_stokes_equipartition_on_the_stressed_modes(stressed_file, module_tmp):
    path = copy_shared(stressed_file, module_tmp, "md-stokes.h5")
    cfg = MDConfig(model="stokes", eta_s=0.5, steps=100_000, sample_every=10,
                   observe=("modes",), hessian_model="stressed")
    out = run_md(COMM, path, cfg, LOG)
    data, attrs = out["data"], out["attrs"]
    assert attrs["hessian_model"] == "stressed" and attrs["modes_hessian_model"] == "stressed"
    assert attrs["dynamics"] == "linear"
    expected = cfg.B / (2 * cfg.eta_s)
    k, err = data["kinetic_energy"], data["kinetic_energy_err"]
    chi2 = np.mean(((k - expected) / err) ** 2)
    assert 0.5 < chi2 < 1.8, chi2
    with h5py.File(path, "r") as f:
        assert f["results/stokes/md"].attrs["hessian_model"] == "stressed"


def test_md_warns_when_the_modes_are_of_the_other_hessian(stressed_file, module_tmp):
    path = copy_shared(stressed_file, module_tmp, "md-mismatch.h5")
    cfg = MDConfig(model="normal", steps=200, equil=0, sample_every=10, observe=("modes",))
    out = run_md(COMM, path, cfg, LOG)
    assert "stored modes are those of the stressed Hessian" in out["attrs"]["warnings"]
    assert out["attrs"]["hessian_model"] == "unstressed"


@pytest.mark.parametrize("n_modes", [1, 12])
def test_stressed_stokes_u_with_the_modes_of_k_is_k_to_the_minus_half(packing, ref, n_modes):
    """With K's lowest modes given, u is sqrt(B / eta_s) K^(-1/2) P z exactly on their span
    and by the Chebyshev series beyond: the same u as LAPACK's K^(-1/2) of the same z."""
    from granmpi.noise import normal_forces

    B, eta_s, seed = 1e-4, 0.4, 5
    lam, vec = np.linalg.eigh(ref["K"])
    f = np.zeros_like(lam)
    f[3:] = lam[3:] ** -0.5
    lo, hi = 3 * packing.offset, 3 * (packing.offset + len(packing.positions))
    modes = (lam[3:3 + n_modes], vec[lo:hi, 3:3 + n_modes].T)
    with destroying(assemble_hessian(packing, stressed=True)) as K, \
            damping_operator("stokes", K, packing, eta_s=eta_s) as damping, \
            ExactSampler(packing, K, damping, B, seed, modes=modes) as sampler, \
            ExactSampler(packing, K, damping, B, seed, need_u=False) as bare:
        for index in (0, 3):
            sampler.sample(index)
            bare.sample(index)
            u = gather_rows(COMM, sampler.u.getArray())
            v = gather_rows(COMM, sampler.v.getArray())
            assert np.array_equal(v, gather_rows(COMM, bare.v.getArray()))
            assert not gather_rows(COMM, bare.u.getArray()).any()  # u not asked for: none
            z = normal_forces(seed, 8 * index + 1, np.arange(packing.n)).ravel()
            expected = np.sqrt(B / eta_s) * vec @ (f * (vec.T @ z))
            assert np.abs(u - expected).max() < 1e-7 * np.abs(expected).max()
        assert bare.iterations == []  # no solve at all without u
        assert sampler.iterations == [sampler._series.products] * 2  # one series a sample
    with pytest.raises(InputError, match="positive eigenvalues"):
        with destroying(assemble_hessian(packing, stressed=True)) as K, \
                damping_operator("stokes", K, packing, eta_s=eta_s) as damping:
            ExactSampler(packing, K, damping, B, seed, modes=(lam[:4], vec[lo:hi, :4].T))

"""``granmpi sample``: expected values against dense formulas, samples against both,
and the exact path against DPD-VV.

References written here: dense pseudo-inverses of the gathered Hessian for
the expected S_v(q) (``(B k / (m eta_n N)) sum_a w_a^H H^+ w_a``, and with
Gamma^-1 in the mixed model), K_l = B / (2 gamma_l), and scipy's continuous
Lyapunov solver for the tangential model. DPD-VV runs are compared with the
exact values after the time-step bias of ``granmpi.theory`` (which
tests/test_theory.py checks against direct single-mode simulation).
"""


import h5py
import numpy as np
import pytest
from mpi4py import MPI
from scipy import stats

import granmpi.exact as exact_module
from granmpi.errors import InputError
from granmpi.exact import ExactConfig, dense_lyapunov, run_exact
from granmpi.io import read_packing
from granmpi.log import get_logger
from granmpi.dynamics import MDConfig, run_md
from granmpi.operators import assemble_hessian, damping_operator, destroying, to_dense
from granmpi.theory import dpdvv_kinetic_energy

from conftest import copy_shared, stored_packing
from loglines import LogLines

COMM = MPI.COMM_WORLD
LOG = get_logger(COMM)
N, SEED = 48, 5


@pytest.fixture(scope="module")
def folder(module_tmp):
    return module_tmp


@pytest.fixture(scope="module")
def base(folder):
    path, lam = stored_packing(folder, "base.h5", N, SEED)
    packing = read_packing(COMM, path)
    with destroying(assemble_hessian(packing)) as H:
        dense = to_dense(H)
    x = np.concatenate(COMM.allgather(packing.positions))
    return path, lam, dense, x, packing.box


@pytest.fixture(scope="module")
def larger(folder):
    """A packing of a few hundred particles with every mode stored: (path, eigenvalues)."""
    return stored_packing(folder, "larger.h5", 200, 7)


def _copy(base, folder, name):
    return copy_shared(base[0], folder, name)


def _dense_sv(op_inv, x, box, waves, scale):
    out = []
    for g in range(len(waves.q)):
        acc = 0.0
        for nv in waves.n[waves.group == g]:
            phase = np.exp(-2j * np.pi * (x / box) @ nv)
            for a in range(3):
                w = np.zeros((len(x), 3), complex)
                w[:, a] = phase
                w = w.ravel()
                acc += (w.conj() @ op_inv @ w).real
        out.append(scale * acc / waves.counts[g])
    return np.array(out)


@pytest.mark.parametrize("model", ["normal", "mixed", "stokes"])
def test_expected_values_against_dense_formulas(base, folder, model):
    path = _copy(base, folder, f"expected-{model}.h5")
    cfg = ExactConfig(model=model, samples=40, eta_s=0.2, eta_n=0.5, q_max=5.0,
                      expected_sv="all")
    out = run_exact(COMM, path, cfg, LOG)
    d = out["data"]
    _, lam, h, x, box = base
    m, B, n3 = 1.0, cfg.B, len(h)
    gamma = {"normal": cfg.eta_n * h, "mixed": cfg.eta_s * np.eye(n3) + cfg.eta_n * h,
             "stokes": cfg.eta_s * np.eye(n3)}[model]
    inv = np.linalg.pinv(gamma, rcond=1e-10, hermitian=True)
    from granmpi.observables import WaveVectors
    waves = WaveVectors(box, cfg.q_max, cfg.sv_shells, cfg.sv_per_bin)
    ref = _dense_sv(inv, x, box, waves, B / (m * N))
    assert np.allclose(d["sv_expected"], ref, rtol=1e-7)
    g_l = {"normal": cfg.eta_n * lam, "mixed": cfg.eta_s + cfg.eta_n * lam,
           "stokes": cfg.eta_s + 0 * lam}[model]
    assert np.allclose(d["kinetic_energy_expected"], B / (2 * g_l), rtol=1e-12)
    with h5py.File(path, "r") as f:
        g = f[f"results/{model}/exact"]
        assert set(g) >= {"kinetic_energy", "kinetic_energy_err", "sv_q", "sv", "sv_err",
                          "psi", "kinetic_energy_expected", "sv_expected"}


@pytest.mark.parametrize("model", ["normal", "mixed"])
def test_samples_agree_with_the_expected_values(base, folder, model):
    path = _copy(base, folder, f"sampled-{model}.h5")
    cfg = ExactConfig(model=model, samples=1500, eta_s=0.2, eta_n=0.5, q_max=5.0,
                      expected_sv="all")
    d = run_exact(COMM, path, cfg, LOG)["data"]
    # K_l: the modes are independent (Gamma is diagonal in the mode basis), so the sum of
    # z^2 over the k modes is chi^2_k, with err^2 between once and twice the true variance
    # of the mean (BlockAverage keeps its fitted correction in [e_j^2, 2 e_j^2]): bounds
    # from the 0.05 % and 99.95 % quantiles, the lower one halved
    z = (d["kinetic_energy"] - d["kinetic_energy_expected"]) / d["kinetic_energy_err"]
    k = len(z)
    low, high = 0.5 * stats.chi2.ppf(5e-4, k) / k, stats.chi2.ppf(1 - 5e-4, k) / k
    assert low < np.mean(z ** 2) < high, (np.mean(z ** 2), low, high)
    # S_v: a few bins (6 here), correlated through the common samples, so no chi^2_k: each
    # bin's z is normal, and Bonferroni's bound holds under any correlation (familywise 1e-3;
    # over 30 sampler seeds the mean z^2 ranged from 0.21 to 3.0: chi^2 bounds of 0.6 and
    # 1.5 on 6 bins fail half the seeds)
    z = (d["sv"] - d["sv_expected"]) / d["sv_err"]
    assert np.abs(z).max() < stats.norm.isf(5e-4 / len(z)), z
    for name in ("kinetic_energy", "sv"):
        tau = d[f"{name}_tau"]  # independent samples: 1/2, up to the estimator's noise
        assert abs(np.median(tau) - 0.5) < 0.1 and tau.max() < 1.0


def test_exact_sampler_and_dpdvv_agree(larger, folder):
    """Normal model, N = 200: DPD-VV K_l and S_v against the exact values (bias included)."""
    eta_n, dt = 1.0, 0.01
    md_path = _copy(larger, folder, "md-vs-exact.h5")
    md = run_md(COMM, md_path, MDConfig(model="normal", eta_n=eta_n, dt=dt, steps=80_000,
                                        sample_every=10, sv_every=50, psi_every=500,
                                        q_max=5.0), LOG)["data"]
    ex = run_exact(COMM, md_path, ExactConfig(model="normal", eta_n=eta_n, samples=200,
                                              q_max=5.0, expected_sv="all"), LOG)["data"]
    lam = larger[1]
    biased = dpdvv_kinetic_energy(lam, eta_n * lam, 1.0, dt, 1e-4)
    well = 1.0 / (eta_n * lam) < 80_000 * dt / 50
    chi2 = np.mean(((md["kinetic_energy"] - biased) / md["kinetic_energy_err"])[well] ** 2)
    assert 0.5 < chi2 < 1.8, chi2
    assert np.allclose(biased, ex["kinetic_energy_expected"], rtol=0.02)  # bias is small
    # S_v(dt) = sum over modes of the biased 2 K_l(dt) / m |w_a . e_l|^2 / N: every mode is
    # stored here, so the DPD-VV bias of S_v (about 2 %, from the stiff modes) is exact too
    with h5py.File(md_path, "r") as f:
        e = f["modes/eigenvectors"][()]
        x, box = f["packing/positions"][()], f["packing/box"][()]
    from granmpi.observables import WaveVectors
    waves = WaveVectors(box, 5.0, 10, 64)
    n = len(x)
    sv_dt = []
    for g in range(len(waves.q)):
        acc = 0.0
        for nv in waves.n[waves.group == g]:
            phase = np.exp(-2j * np.pi * (x / box) @ nv)
            proj = np.abs(e.reshape(len(e), n, 3).transpose(0, 2, 1) @ phase) ** 2  # (l, a)
            acc += (2 * biased / 1.0) @ proj.sum(axis=1) / n
        sv_dt.append(acc / waves.counts[g])
    sv_dt = np.array(sv_dt)
    assert np.allclose(sv_dt / ex["sv_expected"], 1, atol=0.05)  # the bias is a few %
    # the groups share their soft modes, so their deviations are correlated: few effective
    # degrees of freedom, a loose bound on the mean chi^2 and a per-group one
    z = (md["sv"] - sv_dt) / md["sv_err"]
    assert np.mean(z * z) < 5.0 and np.abs(z).max() < 4.0, z
    # the exact sampler's own estimate agrees with its expected values
    assert np.mean(((ex["sv"] - ex["sv_expected"]) / ex["sv_err"]) ** 2) < 2.5
    assert np.allclose(md["sv_q"], ex["sv_q"])


def test_default_expected_sv_is_the_lowest_shell_with_an_estimate_first(base, folder):
    """The default does only what the collapse check needs: the lowest shell, 6 solves per
    vector, its cost estimated (from its own solve count) before the solves run."""
    path = _copy(base, folder, "default-expected.h5")
    cfg = ExactConfig(model="normal", samples=20, eta_n=0.5, q_max=5.0)
    assert cfg.expected_sv == "lowest"
    with LogLines(LOG) as lines:
        d = run_exact(COMM, path, cfg, LOG)["data"]
    _, lam, h, x, box = base
    from granmpi.observables import WaveVectors
    waves = WaveVectors(box, cfg.q_max, cfg.sv_shells, cfg.sv_per_bin)
    assert np.isfinite(d["sv_expected"][0]) and np.all(np.isnan(d["sv_expected"][1:]))
    inv = np.linalg.pinv(cfg.eta_n * h, rcond=1e-10, hermitian=True)
    ref = _dense_sv(inv, x, box, waves, cfg.B / N)
    assert np.isclose(d["sv_expected"][0], ref[0], rtol=1e-7)
    if COMM.Get_rank() == 0:
        solves = 6 * int(waves.counts[0])
        said = [m for m in lines.lines if m.startswith(f"expected S_v: {solves} CG solves, one")]
        assert len(said) == 1, lines.lines


def test_tangential_dynamics_reproduces_the_lyapunov_covariance(base, folder):
    eta_n, eta_t = 1.0, 0.6
    path = _copy(base, folder, "tangential.h5")
    ex = run_exact(COMM, path, ExactConfig(model="tangential", eta_n=eta_n, eta_t=eta_t,
                                           samples=300, q_max=5.0), LOG)["data"]
    # the dense sampler's samples agree with the covariance they come from
    chi2 = np.mean(((ex["kinetic_energy"] - ex["kinetic_energy_expected"])
                    / ex["kinetic_energy_err"]) ** 2)
    assert 0.5 < chi2 < 1.6, chi2
    md = run_md(COMM, path, MDConfig(model="tangential", eta_n=eta_n, eta_t=eta_t, dt=0.01,
                                     steps=80_000, equil=20_000, sample_every=10,
                                     sv_every=50, psi_every=500, q_max=5.0), LOG)["data"]
    ok = md["kinetic_energy_reliable"]
    assert ok.sum() > 0.7 * len(ok)
    # DPD-VV bias (about 1.6 % here, systematic): the one-mode formula with the Rayleigh
    # quotients gamma_l = e_l^T Gamma e_l, exact only for commuting damping, so an estimate
    packing = read_packing(COMM, path)
    with destroying(assemble_hessian(packing)) as H:
        with damping_operator("tangential", H, packing, eta_n=eta_n, eta_t=eta_t) as damping:
            g = to_dense(damping.matrix)
    with h5py.File(path, "r") as f:
        e = f["modes/eigenvectors"][()]
    lam = base[1]
    gam = np.einsum("la,ab,lb->l", e, g, e)
    bias = dpdvv_kinetic_energy(lam, gam, 1.0, 0.01, 1e-4) / (1e-4 / (2 * gam))
    expected = ex["kinetic_energy_expected"] * bias
    chi2 = np.mean(((md["kinetic_energy"] - expected) / md["kinetic_energy_err"])[ok] ** 2)
    assert 0.5 < chi2 < 1.8, chi2
    assert abs(np.mean(md["kinetic_energy"] / expected) - 1) < 0.01
    # not equipartition, and not the normal model's 1/lambda law either
    assert not np.allclose(ex["kinetic_energy_expected"], 1e-4 / (2 * eta_n * lam), rtol=0.1)


def test_dense_lyapunov_solves_the_equation():
    rng = np.random.default_rng(2)
    n = 4
    a = rng.standard_normal((3 * n, 3 * n))
    h = a @ a.T
    t = np.zeros((3 * n, 3))
    for k in range(3):
        t[k::3, k] = 1
    p = np.eye(3 * n) - t @ t.T / n
    h, g = p @ h @ p, p @ (0.3 * h + np.diag(rng.random(3 * n))) @ p
    q, s = dense_lyapunov(h, g, 1.3, 2e-3)
    r = 3 * n - 3
    hr, gr = q.T @ h @ q, q.T @ g @ q
    A = np.block([[np.zeros((r, r)), np.eye(r)], [-hr / 1.3, -gr / 1.3]])
    D = np.zeros((2 * r, 2 * r))
    D[r:, r:] = 2 * 2e-3 / 1.3**2 * np.eye(r)
    assert np.abs(A @ s + s @ A.T + D).max() < 1e-10 * np.abs(D).max()
    assert np.allclose(q.T @ t, 0, atol=1e-12)


def test_exact_resume_is_bitwise(base, folder):
    cfg = ExactConfig(model="normal", samples=30, q_max=4.0)
    whole = _copy(base, folder, "ex-whole.h5")
    a = run_exact(COMM, whole, cfg, LOG)
    parts = _copy(base, folder, "ex-parts.h5")
    assert run_exact(COMM, parts, cfg, LOG, stop_at=11) is None
    b = run_exact(COMM, parts, cfg, LOG, resume=True)
    for key in a["data"]:
        assert np.array_equal(a["data"][key], b["data"][key], equal_nan=True), key


def test_tangential_refused_beyond_the_dense_limit(base, folder, monkeypatch):
    monkeypatch.setattr(exact_module, "DENSE_LYAPUNOV_N", 10)
    path = _copy(base, folder, "too-big.h5")
    with pytest.raises(InputError, match="dense Lyapunov"):
        run_exact(COMM, path, ExactConfig(model="tangential", samples=5), LOG)


def test_stressed_stokes_sampling_has_the_equipartition_of_K(base, folder):
    """Stokes drag with the stressed K: Sigma_uu = (B / eta_s) K^+, so <u.K u> / 2 =
    (B / 2 eta_s)(3N - 3) exactly, whatever K is; sampling u from the unstressed H^+
    instead would give (B / 2 eta_s) tr(H^+ K), which the dense check below tells apart."""
    path = _copy(base, folder, "stressed.h5")
    B, eta = 1e-4, 0.158
    config = ExactConfig(model="stokes", samples=400, B=B, eta_s=eta, seed=3,
                         observe=("energy",), hessian_model="stressed")
    a = run_exact(COMM, path, config, LOG, force=True)["attrs"]
    assert a["hessian_model"] == "stressed"
    n = len(base[3])
    expected = B / (2 * eta) * (3 * n - 3) / n
    assert abs(a["potential_energy_per_particle"] - expected) < \
        4 * a["potential_energy_per_particle_err"]
    assert abs(a["kinetic_energy_per_particle"] - 3 * B / (2 * eta)) < \
        4 * a["kinetic_energy_per_particle_err"]
    # the unstressed alternative is far off: tr(H^+ K) differs from 3N - 3 by many errors
    packing = read_packing(COMM, path)
    with destroying(assemble_hessian(packing, stressed=True)) as K:
        k = to_dense(K)
    wrong = B / (2 * eta) * np.trace(np.linalg.pinv(base[2], rcond=1e-10) @ k) / n
    assert abs(wrong - expected) > 10 * a["potential_energy_per_particle_err"]


@pytest.mark.parametrize("model", ["normal", "mixed", "tangential"])
def test_stressed_exact_sampling_takes_every_damping_model(model):
    """(tests/test_exact_stressed.py checks the values.)"""
    assert ExactConfig(model=model, hessian_model="stressed").check().stressed_method == "auto"
    with pytest.raises(InputError, match="stressed-method"):
        ExactConfig(model=model, hessian_model="stressed", stressed_method="sparse").check()

"""DPD-VV against dense numpy references written here, on 1 and 2 ranks.

The references use ``to_dense`` of the operators and the same normal numbers
(``noise.normal_forces``), and do the five DPD-VV steps of the paper notes on
full 3N arrays. Amplification matrices are built here by applying those steps
to basis vectors, never from granmpi.dynamics. Every rank gathers the whole
state, so assertions are on values that all ranks share.
"""

from contextlib import contextmanager

import numpy as np
import pytest
from mpi4py import MPI
from petsc4py import PETSc

from granmpi.dynamics import (Integrator, largest_eigenvalue, limit_from_spectrum,
                              mode_stability_limit, mode_stable, stability_limit)
from granmpi.errors import InputError
from granmpi.operators import (assemble_hessian, contact_hessian, damping_operator, destroying,
                               to_dense)
from granmpi.packing import Packing, make_packing

from conftest import gather_rows
from references import dpdvv_reference

N, PHI, SEED = 80, 0.74, 1
MASS, DT, B, NOISE_SEED = 1.3, 0.02, 2e-3, 2024
MODELS = {"stokes": dict(eta_s=0.3), "normal": dict(eta_n=0.4),
          "mixed": dict(eta_s=0.2, eta_n=0.3), "tangential": dict(eta_n=0.2, eta_t=0.1)}
PRODUCTS = dict(stokes=1, normal=2, mixed=2, tangential=3)
UNDAMPED_TRANSLATIONS = ("normal", "tangential")


@pytest.fixture(scope="module")
def packing():
    return make_packing(MPI.COMM_WORLD, N, PHI, seed=SEED)


@pytest.fixture(scope="module", params=["assembled", "contacts"])
def hessian(request, packing):
    """Every test runs with the assembled H and with the matrix-free contact H."""
    build = assemble_hessian if request.param == "assembled" else contact_hessian
    with destroying(build(packing)) as h:
        yield h


@pytest.fixture(scope="module")
def dense_h(packing):
    """The reference: the assembled H, dense (checked against brute force in test_operators)."""
    with destroying(assemble_hessian(packing)) as h:
        return to_dense(h)


@contextmanager
def _system(packing, H, model, dt=DT, **kwargs):
    with damping_operator(model, H, packing, **MODELS[model]) as damping:
        with Integrator(H, damping, MASS, dt, B, NOISE_SEED, packing.offset,
                        len(packing.positions), **kwargs) as integ:
            yield damping, integ


def _dense_gamma(damping, dense_h):
    gamma = damping.scale * np.eye(len(dense_h)) + damping.hessian_factor * dense_h
    if damping.matrix is not None:
        gamma = gamma + to_dense(damping.matrix)
    return gamma


def _initial(n, seed=5):
    """A displaced, moving start with zero total momentum (full 3N arrays)."""
    rng = np.random.default_rng(seed)
    u = 1e-2 * rng.standard_normal((n, 3))
    v = 1e-2 * rng.standard_normal((n, 3))
    return u.ravel(), (v - v.mean(axis=0)).ravel()


def _rows(packing, full):
    return full[3 * packing.offset:3 * (packing.offset + len(packing.positions))]


def _start(integ, packing, u, v):
    integ.restore(dict(u=_rows(packing, u), v=_rows(packing, v), step=0))


def _gathered(comm, integ):
    return (gather_rows(comm, integ.u.getArray()), gather_rows(comm, integ.v.getArray()))


def _reference(dense_h, gamma, u, v, n_steps, remove_mean, dt=DT):
    """The five DPD-VV steps, dense."""
    return dpdvv_reference(dense_h, gamma, u, v, n_steps, dt, MASS, B, NOISE_SEED, remove_mean)


def _map(dense_h, gamma, dt, mass=MASS):
    """The 6N x 6N DPD-VV map of (u, v) without noise, from the five steps."""
    n = len(dense_h)
    eye, h = np.eye(n), dt / (2 * mass)
    # rows of each quantity as (coefficient of u, coefficient of v)
    v_half = (-h * dense_h, eye - h * gamma)
    u_new = (eye + dt * v_half[0], dt * v_half[1])
    v_new = tuple(vh - h * dense_h @ un - h * gamma @ vh for vh, un in zip(v_half, u_new))
    return np.block([[u_new[0], u_new[1]], [v_new[0], v_new[1]]])


def _radius(matrix):
    return np.abs(np.linalg.eigvals(matrix)).max(axis=-1)


def _mode_maps(lam, gamma, mass, dt):
    """2 x 2 maps of single modes (arrays broadcast), from the five steps."""
    lam, gamma, mass, dt = np.broadcast_arrays(*(np.asarray(x, dtype=float)
                                                 for x in (lam, gamma, mass, dt)))
    h = dt / (2 * mass)
    out = np.empty(lam.shape + (2, 2))
    for col, (u, v) in enumerate(((1.0, 0.0), (0.0, 1.0))):
        u, v = np.full(lam.shape, u), np.full(lam.shape, v)
        v = v + h * (-lam * u - gamma * v)
        u = u + dt * v
        v = v + h * (-lam * u - gamma * v)
        out[..., 0, col], out[..., 1, col] = u, v
    return out


# ------------------------------------------------------------------ (a)

@pytest.mark.parametrize("model", list(MODELS))
def test_fifty_steps_match_the_dense_reference(comm, packing, hessian, dense_h, model):
    u0, v0 = _initial(packing.n)
    with _system(packing, hessian, model) as (damping, integ):
        _start(integ, packing, u0, v0)
        integ.run(50)
        u, v = _gathered(comm, integ)
        gamma = _dense_gamma(damping, dense_h)
        assert integ.remove_mean_force == (model in UNDAMPED_TRANSLATIONS)
        assert integ.step_count == 50
    ref_u, ref_v = _reference(dense_h, gamma, u0, v0, 50, model in UNDAMPED_TRANSLATIONS)
    assert np.abs(u - ref_u).max() <= 1e-10 * np.abs(ref_u).max()
    assert np.abs(v - ref_v).max() <= 1e-10 * np.abs(ref_v).max()
    # the test has teeth: forces, damping and noise all moved the state
    assert np.abs(ref_v - v0).max() > 0.3 * np.abs(v0).max()
    undamped = _reference(dense_h, 0.0 * gamma, u0, v0, 50, model in UNDAMPED_TRANSLATIONS)[1]
    assert np.abs(undamped - ref_v).max() > 1e3 * np.abs(v - ref_v).max()


@pytest.mark.parametrize("model", list(MODELS))
def test_products_per_step_and_callback(packing, hessian, model):
    PETSc.Log.begin()
    events = [PETSc.Log.Event(name) for name in ("MatMult", "MatMultAdd")]

    def products():  # MatMultAdd is logged alone, not also as a MatMult
        return sum(event.getPerfInfo()["count"] for event in events)

    seen = []
    with _system(packing, hessian, model) as (_, integ):
        before = products()
        integ.run(10, callback=lambda step, u, v: seen.append((step, u is integ.u, v is integ.v)))
        count = products() - before
        assert integ.products_per_step == PRODUCTS[model]
    assert count == 10 * PRODUCTS[model]
    assert seen == [(step, True, True) for step in range(1, 11)]


# ------------------------------------------------------------------ (b)

@pytest.mark.invariance
@pytest.mark.parametrize("model", list(MODELS))
def test_same_trajectory_on_any_rank_count(comm, packing, hessian, model):
    """Against a COMM_SELF run of the very same packing."""
    x = gather_rows(comm, packing.positions)
    contacts = gather_rows(comm, packing.contacts)
    same = Packing(MPI.COMM_SELF, packing.box, x, 0, packing.n, contacts,
                   packing.n_contacts, dict(packing.attrs))
    u0, v0 = _initial(packing.n, seed=8)
    with _system(packing, hessian, model) as (_, integ):
        _start(integ, packing, u0, v0)
        integ.run(50)
        u, v = _gathered(comm, integ)
        f_r = gather_rows(comm, integ.state()["f_r"])
    with destroying(assemble_hessian(same)) as h1, _system(same, h1, model) as (_, serial):
        _start(serial, same, u0, v0)
        serial.run(50)
        u1, v1 = serial.u.getArray().copy(), serial.v.getArray().copy()
        f_r1 = serial.state()["f_r"]
    # keyed by particle; the mean removed differs between rank counts by rounding only
    assert np.abs(f_r - f_r1).max() <= 1e-14 * np.abs(f_r1).max()
    assert np.abs(u - u1).max() <= 1e-12 * np.abs(u1).max()
    assert np.abs(v - v1).max() <= 1e-12 * np.abs(v1).max()


# ------------------------------------------------------------------ (c)

@pytest.mark.parametrize("model", UNDAMPED_TRANSLATIONS)
def test_centre_of_mass_stays_at_rest(comm, packing, hessian, model):
    with _system(packing, hessian, model) as (_, integ):
        integ.run(200)
        u, v = _gathered(comm, integ)
    momentum = v.reshape(-1, 3).sum(axis=0)
    assert np.abs(momentum).max() < 1e-12
    assert np.abs(u.reshape(-1, 3).sum(axis=0)).max() < 1e-12
    assert np.abs(v).max() > 1e-3  # while the particles do move
    with _system(packing, hessian, model, remove_mean_force=False) as (_, raw):
        raw.run(200)
        _, v_raw = _gathered(comm, raw)
    assert np.abs(v_raw.reshape(-1, 3).sum(axis=0)).max() > 1e-2  # the raw noise drifts


def test_a_moving_start_is_refused_when_the_mean_force_is_removed(packing, hessian):
    u0, v0 = _initial(packing.n)
    v0 = (v0.reshape(-1, 3) + [1e-3, 0, 0]).ravel()
    with _system(packing, hessian, "normal") as (_, integ):
        with pytest.raises(InputError, match="total momentum"):
            _start(integ, packing, u0, v0)
    with _system(packing, hessian, "normal", remove_mean_force=False) as (_, integ):
        _start(integ, packing, u0, v0)  # allowed with raw noise


def test_stokes_equipartition(comm, packing, hessian):
    """Fluctuation-dissipation: m <v^2> = B / eta_s per component in the Stokes model."""
    eta_s, dt = MODELS["stokes"]["eta_s"], 0.05
    samples = []
    with _system(packing, hessian, "stokes", dt=dt) as (_, integ):
        integ.run(400)  # t = 20: the kinetic energy relaxes as exp(-2 eta_s t / m)
        integ.run(2400, callback=lambda step, u, v: samples.append(
            (v.getArray(readonly=True) ** 2).sum()) if step % 10 == 0 else None)
    kinetic = comm.allreduce(MASS * np.array(samples).mean() / (3 * packing.n))
    assert kinetic == pytest.approx(B / eta_s, rel=0.06)  # about 3 standard errors


# ------------------------------------------------------------------ (d)

@pytest.mark.parametrize("model", list(MODELS))
def test_dt_above_the_stability_limit_is_refused(packing, hessian, dense_h, model):
    with damping_operator(model, hessian, packing, **MODELS[model]) as damping:
        limit = stability_limit(hessian, damping, MASS)
        gamma = _dense_gamma(damping, dense_h)
    with pytest.raises(InputError, match=f"stability limit {limit:.6g}"):
        with _system(packing, hessian, model, dt=1.01 * limit):
            pass
    with _system(packing, hessian, model, dt=0.9 * limit) as (_, integ):
        assert integ.limit == pytest.approx(limit, rel=1e-9)
        integ.run(20)
        assert np.isfinite(integ.u.norm()) and np.isfinite(integ.v.norm())
    # the real map: stable below (the translations' Jordan block of the
    # undamped models gives 1 + O(sqrt(eps))), unstable above when Gamma
    # commutes with H (for 'tangential' the limit is an estimate)
    assert _radius(_map(dense_h, gamma, 0.98 * limit)) <= 1 + 1e-6
    if model != "tangential":
        assert _radius(_map(dense_h, gamma, 1.02 * limit)) > 1 + 1e-3


def test_largest_eigenvalue_is_a_tight_upper_bound(hessian, dense_h):
    exact = np.linalg.eigvalsh(dense_h)[-1]
    bound = largest_eigenvalue(hessian)
    assert exact * (1 - 1e-13) <= bound <= exact * (1 + 1e-8)


# ------------------------------------------------------------------ (e)

def test_single_mode_condition_against_the_2x2_map():
    rng = np.random.default_rng(11)
    n = 4000
    lam = 10 ** rng.uniform(-3, 3, n)
    gamma = np.where(rng.random(n) < 0.2, 0.0, 10 ** rng.uniform(-3, 3, n))
    mass = 10 ** rng.uniform(-1, 1, n)
    dt = 10 ** rng.uniform(-1.5, 1, n) * np.sqrt(mass / lam)
    # undamped stable modes have rho = 1 exactly: allow rounding above 1
    stable = [_radius(_mode_maps(lam, gamma, mass, f * dt)) <= 1 + 1e-10
              for f in (1 - 1e-6, 1, 1 + 1e-6)]
    clear = (stable[0] == stable[1]) & (stable[1] == stable[2])  # not at the boundary
    predicted = np.array([mode_stable(*args) for args in zip(lam, gamma, mass, dt)])
    assert clear.sum() > 0.99 * n and 0.2 * n < predicted.sum() < 0.8 * n
    assert np.array_equal(predicted[clear], stable[1][clear])


def test_single_mode_limit_against_the_2x2_map():
    rng = np.random.default_rng(12)
    for _ in range(100):
        lam, mass = 10 ** rng.uniform(-2, 2), 10 ** rng.uniform(-1, 1)
        gamma = 0.0 if rng.random() < 0.2 else 10 ** rng.uniform(-3, 2)
        limit = mode_stability_limit(lam, gamma, mass)
        below = limit * np.linspace(1e-3, 1 - 1e-7, 200)
        assert _radius(_mode_maps(lam, gamma, mass, below)).max() <= 1 + 1e-12
        assert _radius(_mode_maps(lam, gamma, mass, limit * (1 + 1e-6))) > 1
    # undamped: the velocity-Verlet limit 2 / omega
    assert mode_stability_limit(4.0, 0.0, 1.0) == pytest.approx(1.0, rel=1e-12)


@pytest.mark.parametrize("scale, hessian_factor, gamma_max", [
    (0.3, 0.0, None), (0.0, 0.4, None), (0.2, 0.3, None), (2.0, 0.1, None),
    (0.0, 1.0, None),  # an unstable band opens below lambda_max
    (0.5, 0.0, 0.0), (0.0, 0.0, 1.5), (0.2, 0.0, 3.0)])
def test_spectrum_limit_against_every_mode(scale, hessian_factor, gamma_max):
    mass, lam_max = 1.7, 2.3
    limit = limit_from_spectrum(mass, lam_max, scale, hessian_factor, gamma_max)
    lam = np.linspace(0, lam_max, 2001)
    if gamma_max is None:  # commuting: gamma = scale + factor * lambda
        gamma = scale + hessian_factor * lam
    else:  # every pair
        lam, gamma = np.meshgrid(lam[::40], scale + np.linspace(0, gamma_max, 51))
    for factor in np.linspace(0.01, 0.999, 20):
        assert _radius(_mode_maps(lam, gamma, mass, factor * limit)).max() <= 1 + 1e-12
    assert _radius(_mode_maps(lam, gamma, mass, 1.01 * limit)).max() > 1
    if (scale, hessian_factor) == (0.0, 1.0):  # not set by the stiffest mode
        assert limit < 0.9 * mode_stability_limit(lam_max, hessian_factor * lam_max, mass)


# ------------------------------------------------------------------ (f)

@pytest.mark.parametrize("model", list(MODELS))
def test_state_and_restore_continue_bitwise(packing, hessian, model):
    u0, v0 = _initial(packing.n, seed=9)
    with _system(packing, hessian, model) as (_, first):
        _start(first, packing, u0, v0)
        first.run(30)
        saved = first.state()
        first.run(20)
        end = first.state()
        first.restore(saved)
        first.run(20)
        again = first.state()
    with _system(packing, hessian, model) as (_, fresh):  # as after a restart
        fresh.restore(saved)
        fresh.run(20)
        restarted = fresh.state()
    assert saved["step"] == 30 and end["step"] == again["step"] == restarted["step"] == 50
    for key in ("u", "v", "f_d", "f_r"):
        assert np.array_equal(end[key], again[key]) and np.array_equal(end[key], restarted[key])


def test_restore_refuses_a_foreign_state(packing, hessian):
    u0, v0 = _initial(packing.n)
    with _system(packing, hessian, "mixed") as (_, integ):
        _start(integ, packing, u0, v0)
        integ.run(5)
        saved = integ.state()
        with pytest.raises(InputError, match="f_d"):
            integ.restore(dict(saved, f_d=1.1 * saved["f_d"]))
        with pytest.raises(InputError, match="entries"):
            integ.restore(dict(saved, u=np.zeros(len(saved["u"]) + 3)))
        integ.restore(saved)  # still usable


def test_bad_integrator_arguments(packing, hessian):
    n_own = len(packing.positions)
    with damping_operator("normal", hessian, packing) as damping:
        with pytest.raises(InputError, match="gid_offset"):
            Integrator(hessian, damping, MASS, DT, B, 0, packing.offset + 1, n_own)
        for kwargs in (dict(mass=0.0), dict(dt=-1.0), dict(B=-1e-4), dict(seed=-1),
                       dict(dt=float("nan"))):
            args = dict(mass=MASS, dt=DT, B=B, seed=0)
            args.update(kwargs)
            with pytest.raises(InputError):
                Integrator(hessian, damping, args["mass"], args["dt"], args["B"], args["seed"],
                           packing.offset, n_own)
    with destroying(assemble_hessian(packing, stressed=True)) as stressed:
        with damping_operator("normal", hessian, packing) as damping:
            with pytest.raises(InputError, match="unstressed"):
                Integrator(stressed, damping, MASS, DT, B, 0, packing.offset, n_own)

"""The full equation of motion (``granmpi md --dynamics nonlinear``) against references
written here.

References: O(N^2) brute-force contact forces and dashpots of the gathered
positions and velocities; a pure-numpy DPD-VV of eq. 1 on whole arrays with
the same counter-based noise (``noise.normal_forces``); the dense stressed
Hessian K (brute-force contacts) for the B -> 0 limit; the Maxwell
distribution of the velocities under Stokes drag, which holds for any
potential. Assertions are on gathered values, the same on every rank.
"""

import contextlib
import os

import h5py
import numpy as np
import pytest
from mpi4py import MPI

from granmpi.cli import main
from granmpi.dynamics import Integrator, MDConfig, NonlinearIntegrator, checkpoint_path, run_md
from granmpi.errors import InputError
from granmpi.io import write_packing
from granmpi.kernels import (ActivePairs, contact_forces, kick, kick_drift, numba_enabled,
                             numpy_twins, recorded_forces)
from granmpi.log import get_logger
from granmpi.noise import normal_forces
from granmpi.operators import contact_hessian, damping_operator, destroying
from granmpi.packing import Packing, make_packing

from conftest import assert_same_run, copy_shared, gather_rows, stored_packing

COMM = MPI.COMM_WORLD
N, SEED = 64, 3
LOG = get_logger(COMM)
ETA = dict(eta_s=0.3, eta_n=0.4, eta_t=0.15)
MODELS = ("stokes", "normal", "mixed", "tangential")


@pytest.fixture(scope="module")
def packing():
    return make_packing(COMM, N, 0.74, seed=SEED)


@pytest.fixture(scope="module")
def R(packing):
    return gather_rows(COMM, packing.positions)


def _coefficients(model):
    return dict(eta_s=ETA["eta_s"] if model in ("stokes", "mixed") else 0.0,
                eta_n=ETA["eta_n"] if model != "stokes" else 0.0,
                eta_t=ETA["eta_t"] if model == "tangential" else 0.0)


def _brute(x, v, box, model, sigma=1.0, k=1.0):
    """(F^C, F^D, potential energy) by looping over all N^2 pairs in numpy."""
    c = _coefficients(model)
    d = x[:, None, :] - x[None, :, :]
    d -= box * np.rint(d / box)
    r = np.sqrt((d * d).sum(-1))
    np.fill_diagonal(r, np.inf)
    on = r < sigma
    n = np.where(on[..., None], d / r[..., None], 0.0)
    fc = (np.where(on, k * (sigma - r), 0.0)[..., None] * n).sum(axis=1)
    dv = v[:, None, :] - v[None, :, :]
    t = (n * dv).sum(-1)
    per = c["eta_n"] * t[..., None] * n + c["eta_t"] * (dv - t[..., None] * n) * on[..., None]
    fd = -c["eta_s"] * v - per.sum(axis=1)
    energy = 0.25 * k * (np.where(on, sigma - r, 0.0) ** 2).sum()
    return fc, fd, energy


def _rows(packing, full):
    lo = packing.offset
    return full[lo:lo + len(packing.positions)]


def _start(integ, packing, u, v, step=0):
    integ.restore(dict(u=_rows(packing, u).ravel(), v=_rows(packing, v).ravel(), step=step))


def _gathered(integ):
    return gather_rows(COMM, integ.u_a), gather_rows(COMM, integ.v_a)


def _random_state(n, scale_u, scale_v, seed=4):
    rng = np.random.default_rng(seed)
    u = scale_u * rng.standard_normal((n, 3))
    v = scale_v * rng.standard_normal((n, 3))
    return u, v - v.mean(axis=0)


def _contact_changes(R, u, box, sigma=1.0):
    """(reference contacts open, new contacts) of R + u against R."""
    def touching(x):
        d = x[:, None, :] - x[None, :, :]
        d -= box * np.rint(d / box)
        r = np.sqrt((d * d).sum(-1))
        return np.triu(r < sigma, 1)
    ref, now = touching(R), touching(R + u)
    return int((ref & ~now).sum()), int((now & ~ref).sum())


# ------------------------------------------------------------------ forces

@pytest.mark.parametrize("model", MODELS)
def test_forces_and_damping_against_brute_force(packing, R, model):
    u, v = _random_state(packing.n, 0.02, 0.1)
    opened, formed = _contact_changes(R, u, packing.box)
    assert opened > 10 and formed > 3  # contacts open and close in this state
    with NonlinearIntegrator(packing, model, 0.005, 0.0, 0, **ETA) as integ:
        _start(integ, packing, u, v)
        total = gather_rows(COMM, integ.f_pair + integ.f_drag)  # what the kicks add
        drag = gather_rows(COMM, integ.f_drag)
        integ._locals()
        fc = np.zeros_like(integ.f_pair)  # the contact forces alone: a pass without dashpots
        contact_forces(integ.u_l, integ.v_l, integ.pairs, integ.n_own, 1.0, 1.0, 0.0, 0.0,
                       False, fc, ActivePairs(len(integ.a)))
        fc = gather_rows(COMM, fc)
        change = integ.potential_change()
    ref_c, ref_d, ref_e = _brute(R + u, v, packing.box, model)
    ref_change = ref_e - _brute(R, v, packing.box, model)[2]
    assert np.abs(fc - ref_c).max() < 1e-13 * np.abs(ref_c).max()
    assert np.abs(total - (ref_c + ref_d)).max() < 1e-13 * np.abs(ref_c + ref_d).max()
    assert np.abs(total - ref_c).max() > 1e-3 * np.abs(ref_d).max()  # the dashpots are in
    c = _coefficients(model)
    assert np.array_equal(drag, -c["eta_s"] * gather_rows(COMM, integ.v_a)) if c["eta_s"] \
        else not drag.any()
    assert abs(change - ref_change) < 1e-11 * ref_e


@pytest.mark.parametrize("scale", [1e-9, 1e-6])
def test_small_energy_changes_against_the_stressed_quadratic_form(packing, R, scale):
    """At |u| << overlaps the energy change is u.K u / 2 + O(u^3), K the stressed Hessian.

    u.K u / 2 is 3e-16 at scale 1e-9, below the rounding of the total energy
    (k / 2) sum s^2 of these contacts (each term rounded to max|term| 2^-38 = 3e-15 by
    exact_sum): the change must be summed per pair, not as a difference of totals.
    The residual forces of R (1e-13) add their first-order term -F.u.
    """
    u, _ = _random_state(packing.n, scale, 0.0, seed=9)
    u -= u.mean(axis=0)
    with NonlinearIntegrator(packing, "normal", 0.005, 0.0, 0, **ETA) as integ:
        _start(integ, packing, u, np.zeros_like(u))
        change = integ.potential_change()
    with destroying(contact_hessian(packing, stressed=True)) as K:
        x, y = K.createVecs()
        x.setArray(_rows(packing, u).ravel())
        K.mult(x, y)
        quadratic = 0.5 * x.dot(y)
        x.destroy()
        y.destroy()
    residual = _brute(R, np.zeros_like(u), packing.box, "normal")[0]  # |F| about 1e-13
    expected = quadratic - (residual * u).sum()
    # floors: the cubic term, relative |w| / r (measured 0.16 scale); and exact_sum's grid
    # (2^-38 of the largest term) over the first-order per-pair terms, which cancel only in
    # the sum (force balance): measured 3e-6 at scale 1e-9, as 1 / scale
    assert abs(change / expected - 1) < 1e-14 / scale + 2 * scale, (change, expected)


def _loops(compiled):
    """The compiled loops (as in use), or the numpy twins."""
    return contextlib.nullcontext() if compiled else numpy_twins()


def test_contact_passes_compiled_and_twin_record_and_reuse_the_contacts(packing):
    """Whole passes, compiled and twin bit for bit; the pass over the recorded contacts at
    new velocities equals a full pass at them (every kernel against its twin:
    tests/test_kernels.py); the contacts recorded are those with r < sigma."""
    if not numba_enabled():
        pytest.skip("numba not in use")
    u, v = _random_state(packing.n, 0.03, 0.1, seed=9)
    with NonlinearIntegrator(packing, "tangential", 0.005, 0.0, 0, **ETA) as integ:
        _start(integ, packing, u, v)
        integ._locals()
        ul, vl = integ.u_l, integ.v_l
        a, b, c = integ.pairs
        d = c + (ul[a] - ul[b])
        touching = np.flatnonzero(np.sqrt((d * d).sum(axis=1)) < 1.0)
        vl2 = vl * 1.7 - 0.01
        for damped in (True, False):
            out = []
            for jit in (True, False):
                f = np.full((integ.n_own, 3), 7.0)
                active = ActivePairs(len(a))
                with _loops(jit):
                    count = contact_forces(ul, vl, integ.pairs, integ.n_own, 1.0, 1.3, 0.4,
                                           0.15, damped, f, active)
                    again = np.full_like(f, 7.0)  # new velocities, the recorded contacts
                    recorded_forces(vl2, integ.n_own, 0.4, 0.15, damped, again, active)
                    full = np.full_like(f, 7.0)  # the same from a full pass
                    contact_forces(ul, vl2, integ.pairs, integ.n_own, 1.0, 1.3, 0.4, 0.15,
                                   damped, full, ActivePairs(len(a)))
                assert count == active.count == len(touching) > 0
                assert np.array_equal(active.i[:count], a[touching])
                assert np.array_equal(active.j[:count], b[touching])
                assert np.array_equal(again, full)
                assert (np.abs(again - f).max() > 0) == damped  # v is read only if damped
                out.append((f, again, active.normal[:count].copy(), active.push[:count].copy()))
            assert all(np.array_equal(x, y) for x, y in zip(*out))
        with pytest.raises(ValueError, match="before a full pass"):
            recorded_forces(vl, integ.n_own, 0.4, 0.15, True, f, ActivePairs(len(a)))
        # each pair's reference separation is R_a - R_b up to whole periods of the box
        a, b, c = integ.pairs
        R = gather_rows(COMM, packing.positions)
        k = (c - (R[integ.gid_a] - R[integ.gid_b])) / packing.box
        assert np.abs(k - np.rint(k)).max() < 1e-12 and np.abs(c).max() < 1.3


def test_kicks_leave_out_zero_terms_and_flag_non_finite_velocities():
    if not numba_enabled():
        pytest.skip("numba not in use")
    rng = np.random.default_rng(3)
    fc, fd, fr, ub = (rng.normal(size=(50, 3)) for _ in range(4))
    out = []
    for jit in (True, False):
        u, v = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
        u[:], v[:] = 0.5, -0.25
        with _loops(jit):
            top = kick_drift(u, v, fc, fd, fr, 0.0025, 0.005, ub)
        out.append((u, v, top))
    assert np.array_equal(out[0][0], out[1][0]) and np.array_equal(out[0][1], out[1][1])
    assert out[0][2][2] and out[1][2][2]
    assert out[0][2][0] == pytest.approx(out[1][2][0], rel=1e-15)
    assert out[0][2][1] == pytest.approx(out[1][2][1], rel=1e-15)
    vs = []
    for jit in (True, False):  # DPD-VV's second half-kick
        v = np.full((50, 3), 0.3)
        with _loops(jit):
            kick(v, fc, fd, fr, 0.0025)
        vs.append(v)
    assert np.array_equal(vs[0], vs[1])
    assert np.array_equal(vs[0], 0.3 + 0.0025 * ((fc + fd) + fr))
    # terms known to be zero are left out: the same numbers as adding the zeros
    zero = np.zeros_like(fc)
    for zero_fd, zero_fr in ((True, False), (False, True), (True, True)):
        d, r = (zero if zero_fd else fd), (zero if zero_fr else fr)
        ref = []
        for flags in ((False, False), (zero_fd, zero_fr)):
            for jit in (True, False):
                u, v, w = np.full((50, 3), 0.5), np.full((50, 3), -0.25), np.full((50, 3), 0.3)
                with _loops(jit):
                    top = kick_drift(u, v, fc, d, r, 0.0025, 0.005, ub, *flags)
                    kick(w, fc, d, r, 0.0025, *flags)
                ref.append((u, v, w, top))
        for u, v, w, top in ref[1:]:
            assert np.array_equal(u, ref[0][0]) and np.array_equal(v, ref[0][1])
            assert np.array_equal(w, ref[0][2]) and top == pytest.approx(ref[0][3], rel=1e-15)
    v = np.full((4, 3), np.nan)
    assert not kick_drift(np.zeros((4, 3)), v, *(np.zeros((4, 3)),) * 3, 0.1, 0.1,
                          np.zeros((4, 3)))[2]


# ------------------------------------------------------------------ a numpy integrator

def _numpy_dpdvv(R, u, v, box, model, dt, B, seed, n_steps, remove_mean, mass=1.0):
    """DPD-VV of eq. 1 on whole arrays, brute-force forces, the linear run's noise keys."""
    n = len(R)
    amp, h = np.sqrt(2 * B / dt), dt / (2 * mass)

    def f_r(j):
        z = normal_forces(seed, j, np.arange(n))
        return amp * (z - z.mean(axis=0) if remove_mean else z)

    fc, fd, _ = _brute(R + u, v, box, model)
    fr = f_r(0)
    for s in range(n_steps):
        v = v + h * (fc + fd + fr)
        u = u + dt * v
        fr = f_r(s + 1)
        fc, fd, _ = _brute(R + u, v, box, model)
        v = v + h * (fc + fd + fr)
        fd = _brute(R + u, v, box, model)[1]
    return u, v


@pytest.mark.parametrize("model,spare", [(m, True) for m in MODELS] + [("normal", False)])
def test_step_for_step_against_an_independent_numpy_integrator(packing, R, model, spare,
                                                                monkeypatch):
    """``spare`` False: no room for ghosts after the own rows, so every build with
    ghosts (on several ranks) takes the separate local arrays."""
    dt, B, seed, steps = 0.01, 2e-3, 17, 150
    u0, v0 = _random_state(packing.n, 0.01, 0.05, seed=2)
    if not spare:
        monkeypatch.setattr(NonlinearIntegrator, "_capacity", staticmethod(lambda n, g: n))
    with NonlinearIntegrator(packing, model, dt, B, seed, **ETA) as integ:
        shared = integ._own_rows_shared
        _start(integ, packing, u0, v0)
        trail = []
        integ.run(steps, callback=lambda s, u, v: trail.append(s) if s % 50 == 0 else None)
        u, v = _gathered(integ)
        remove = integ.remove_mean_force
        rebuilds = integ.rebuilds
    assert remove == (model != "stokes" and model != "mixed")
    ref_u, ref_v = _numpy_dpdvv(R, u0, v0, packing.box, model, dt, B, seed, steps, remove)
    assert np.abs(u - ref_u).max() < 1e-10 * np.abs(ref_u).max()
    assert np.abs(v - ref_v).max() < 1e-10 * np.abs(ref_v).max()
    opened, formed = _contact_changes(R, ref_u, packing.box)
    assert opened > 0 and formed > 0, (opened, formed)
    assert rebuilds >= 2 and trail == [50, 100, 150]
    assert shared == (spare or COMM.Get_size() == 1)


# ------------------------------------------------------------------ conservation

def test_energy_conserved_to_second_order_without_noise_and_damping(packing, R):
    # contacts open and form (a hot start), and E fluctuates as dt^2
    u0, v0 = _random_state(packing.n, 0.0, 0.05, seed=6)
    drift = []
    for dt, steps in ((0.02, 5000), (0.01, 10_000)):
        with NonlinearIntegrator(packing, "stokes", dt, 0.0, 0, eta_s=0.0) as integ:
            _start(integ, packing, u0, v0)
            energies = []

            def record(s, u, v):
                if s % 50 == 0:
                    uu, vv = _gathered(integ)
                    energies.append(0.5 * (vv * vv).sum() + _brute(R + uu, vv, packing.box,
                                                                   "stokes")[2])
            integ.run(steps, callback=record)
            uu, vv = _gathered(integ)
        e = np.array(energies)
        k0 = 0.5 * (v0 * v0).sum()
        e0 = k0 + _brute(R, v0, packing.box, "stokes")[2]  # the inherent structure's energy
        drift.append(np.abs(e - e0).max() / k0)
        opened, formed = _contact_changes(R, uu, packing.box)
        assert opened > 5 and formed > 5
    ratio = drift[0] / drift[1]
    assert 3.0 < ratio < 5.5, (drift, ratio)
    assert drift[1] < 1e-3


def test_momentum_conserved_with_mean_removal(packing):
    with NonlinearIntegrator(packing, "normal", 0.005, 1e-3, 5, **ETA) as integ:
        integ.run(1000)
        _, v = _gathered(integ)
        assert integ.remove_mean_force
    assert np.abs(v.sum(axis=0)).max() < 1e-13 * np.abs(v).sum()
    assert np.abs(v).max() > 1e-3  # the noise moved the particles


# ------------------------------------------------------------------ the B -> 0 limit

def _relative_difference(packing, B, stressed, steps=400, dt=0.01, seed=23):
    """|u_nl - u_lin| / |u_lin| after ``steps`` steps with the same noise.

    The packing's residual forces (below its ftol) drive a B-independent drift
    that the linear model leaves out; it is the B = 0 nonlinear run, and is
    subtracted (it adds linearly to the response to the noise).
    """
    u_nl = []
    for b in (B, 0.0):
        with NonlinearIntegrator(packing, "normal", dt, b, seed, **ETA) as nl:
            nl.run(steps)
            u_nl.append(gather_rows(COMM, nl.u_a).ravel())
    u_nl = u_nl[0] - u_nl[1]
    with destroying(contact_hessian(packing, stressed=stressed)) as H:
        with destroying(contact_hessian(packing)) as H0, \
                damping_operator("normal", H if stressed else H0, packing, **ETA) as damping:
            with Integrator(H, damping, 1.0, dt, B, seed, packing.offset,
                            len(packing.positions)) as lin:
                lin.run(steps)
                u_lin = gather_rows(COMM, lin.u.getArray())
    return np.linalg.norm(u_nl - u_lin) / np.linalg.norm(u_lin)


def test_nonlinear_approaches_the_stressed_linear_run_as_sqrt_B(packing):
    Bs = np.array([1e-16, 1e-14, 1e-12, 1e-10, 1e-8])
    rel = np.array([_relative_difference(packing, B, True) for B in Bs])
    slope = np.polyfit(np.log(Bs), np.log(rel), 1)[0]
    assert abs(slope - 0.5) < 0.05, (rel, slope)
    assert np.all(np.abs(np.diff(np.log(rel)) / np.diff(np.log(Bs)) - 0.5) < 0.1), rel
    # the unstressed linearisation does not become exact: its difference stays finite
    unstressed = [_relative_difference(packing, B, False) for B in Bs[[0, -1]]]
    assert min(unstressed) > 1e3 * rel[0] and abs(unstressed[1] / unstressed[0] - 1) < 0.1


# ------------------------------------------------------------------ rank invariance

@pytest.mark.invariance
@pytest.mark.parametrize("model", ("normal", "tangential", "mixed"))
def test_same_trajectory_on_any_rank_count(packing, R, model):
    contacts = gather_rows(COMM, packing.contacts)
    same = Packing(MPI.COMM_SELF, packing.box, R, 0, packing.n, contacts, packing.n_contacts,
                   dict(packing.attrs))
    runs = []
    for p in (packing, same):
        with NonlinearIntegrator(p, model, 0.01, 2e-3, 31, **ETA) as integ:
            integ.run(300)
            u = gather_rows(p.comm, integ.u_a) if p is packing else integ.u_a.copy()
            runs.append((u, integ.rebuilds))
    (u, nb), (u1, nb1) = runs
    assert np.abs(u - u1).max() <= 1e-11 * np.abs(u1).max()
    assert nb == nb1 and nb >= 2
    opened, _ = _contact_changes(R, u1, packing.box)
    assert opened > 0


def _other_minimum(R, box):
    """A second inherent structure: R with two touching particles exchanged (the spheres
    are equal, so it is a minimum of the same energy), and the numpy displacements of
    every particle from R (less their mean)."""
    d = R[1:] - R[0]
    d -= box * np.rint(d / box)
    j = 1 + int(np.argmin((d * d).sum(axis=1)))
    R2 = R.copy()
    R2[[0, j]] = R[[j, 0]]
    d = R2 - R
    d -= box * np.rint(d / box)
    d -= d.mean(axis=0)
    return R2, np.sqrt((d * d).sum(axis=1))


@pytest.mark.invariance
def test_hops_count_the_particles_of_a_known_hop_on_any_rank_count(packing, R):
    """A state in the basin of a second minimum R2: one quench counts the particles that
    R2 moves by more than the hop distance (the two exchanged), a second one none, a
    state back in R's basin the same two again."""
    from types import SimpleNamespace

    from granmpi.dynamics.nonlinear import Hops, POISSON_UPPER

    R2, moved = _other_minimum(R, packing.box)
    expected = int((moved > 0.05).sum())
    assert expected == 2
    noise = 1e-4 * np.random.default_rng(5).standard_normal(R.shape)
    back = noise
    contacts = gather_rows(COMM, packing.contacts)
    same = Packing(MPI.COMM_SELF, packing.box, R, 0, packing.n, contacts, packing.n_contacts,
                   dict(packing.attrs))
    outs = []
    for p in (packing, same):
        with NonlinearIntegrator(p, "normal", 0.01, 0.0, 1, **ETA) as integ:
            hops = Hops(SimpleNamespace(integ=integ, comm=p.comm, packing=p), 10, 0.05, 0.01)
            for u in (R2 - R + noise, R2 - R, back):
                d = u - p.box * np.rint(u / p.box)
                _start(integ, p, d, np.zeros_like(d))
                hops.sample(None)
            data, attrs, _ = hops.result()
        outs.append((list(data["hop_counts"]), data["hop_max_displacement"], attrs))
    (counts, tops, attrs), (counts1, tops1, attrs1) = outs
    assert counts == counts1 == [expected, 0, expected]
    np.testing.assert_allclose(tops[[0, 2]], moved.max(), rtol=1e-5)
    assert tops[1] < 1e-6 and np.allclose(tops, tops1, rtol=1e-6, atol=1e-9)
    assert attrs["hops"] == 2 * expected and attrs["hop_transitions"] == 2
    assert attrs["hop_quenches"] == 3 and attrs["hop_time"] == pytest.approx(0.3)
    assert attrs["hop_rate"] == pytest.approx(2 * expected / (packing.n * 0.3))
    assert attrs["hop_rate_err"] == pytest.approx(np.sqrt(2 * expected) / (packing.n * 0.3))
    assert np.isnan(attrs["hop_rate_upper"]) and attrs["displaced_from_R"] == 0
    assert attrs["hop_max_displacement_max"] == pytest.approx(moved.max(), rel=1e-5)
    ladder = [2 * int((moved > d).sum()) for d in data["hop_ladder"]]  # two moves of R2 - R
    assert list(data["hops_by_distance"]) == ladder and ladder[0] >= 2
    assert POISSON_UPPER == pytest.approx(-np.log(0.05))


# ------------------------------------------------------------------ granmpi md --dynamics nonlinear

@pytest.fixture(scope="module")
def base(module_tmp):
    return stored_packing(module_tmp, "base.h5", N, SEED)


def test_stokes_maxwell_velocities_in_the_full_model(base, module_tmp):
    # Stokes drag and white noise: Boltzmann at T = B / eta_s whatever the potential,
    # so K_l = B / (2 eta_s) on every mode and 3/2 T per particle, also far from linear
    path = copy_shared(base[0], module_tmp, "maxwell.h5")
    # overdamped (m / eta_s = 0.5): velocities decorrelate within 100 steps
    cfg = MDConfig(model="stokes", eta_s=2.0, B=4e-3, steps=20_000, equil=1000,
                   sample_every=10, sv_every=100, psi_every=100, q_max=4.0,
                   dynamics="nonlinear")
    out = run_md(COMM, path, cfg, LOG)
    data, a = out["data"], out["attrs"]
    assert a["dynamics"] == "nonlinear" and a["contacts_open_fraction_mean"] > 0.05
    expected = cfg.B / (2 * cfg.eta_s)
    k, err = data["kinetic_energy"], data["kinetic_energy_err"]
    assert 0.5 < np.mean(((k - expected) / err) ** 2) < 1.8
    assert abs(a["kinetic_energy_per_particle"] / (3 * expected) - 1) < \
        4 * a["kinetic_energy_per_particle_err"] / (3 * expected)
    assert 0.3 < np.mean(((data["sv"] - 3 * cfg.B / cfg.eta_s) / data["sv_err"]) ** 2) < 2.5
    with h5py.File(path, "r") as f:
        g = f["results/stokes/nonlinear"]
        for key in ("sv", "sv_q", "kinetic_energy", "psi", "psi_current"):
            assert key in g, key
        for key in ("psi_mean", "psi_current_mean", "rms_displacement",
                    "new_contacts_per_contact", "contacts_opened_fraction", "rearranged",
                    "quench_max_displacement", "potential_energy_per_particle"):
            assert key in g.attrs, key
        assert "results/stokes/md" not in f
    assert not os.path.exists(checkpoint_path(path, "stokes", "nonlinear"))


def test_small_B_observables_match_the_linear_run(base, module_tmp):
    path = copy_shared(base[0], module_tmp, "small.h5")
    common = dict(model="normal", B=1e-12, steps=3000, equil=0, sample_every=10,
                  observe=("modes", "energy"))
    lin = run_md(COMM, path, MDConfig(**common, hessian_model="stressed"), LOG)["attrs"]
    nl = run_md(COMM, path, MDConfig(**common, dynamics="nonlinear"), LOG)
    a = nl["attrs"]
    # the same noise drives both runs, so they differ by the anharmonic terms, to first
    # order in u: measured on this packing, relative 0.21 (kinetic) and 0.03 (potential)
    # times rms u / sigma from B = 1e-12 to 1e-8 (3e-6 to 3e-4), over a floor of about
    # 1e-19 / B from the residual forces; 5 rms u / sigma bounds the first with margin
    for key in ("kinetic_energy_per_particle", "potential_energy_per_particle"):
        assert abs(a[key] / lin[key] - 1) < 5 * a["rms_displacement"], (key, a[key], lin[key])
    assert a["contacts_opened_fraction"] == 0 and a["new_contacts_per_contact"] == 0
    assert not a["rearranged"] and a["quench_max_displacement"] < 1e-8
    assert 0 < a["rms_displacement"] < 1e-4


def test_no_hops_at_small_B_give_an_upper_bound(base, module_tmp):
    path = copy_shared(base[0], module_tmp, "nohops.h5")
    cfg = MDConfig(model="normal", B=1e-12, steps=600, equil=0, sample_every=10,
                   observe=("energy",), dynamics="nonlinear", quench_every=200)
    a = run_md(COMM, path, cfg, LOG)["attrs"]
    assert a["hops"] == 0 and a["hop_transitions"] == 0 and a["hop_quenches"] == 3
    T = 3 * 200 * cfg.dt
    assert a["hop_time"] == pytest.approx(T) and a["hop_rate"] == 0
    assert a["hop_rate_upper"] == pytest.approx(-np.log(0.05) / (N * T))
    with pytest.raises(InputError, match="nonlinear"):
        MDConfig(model="normal", quench_every=10).check()


def test_interrupted_and_resumed_equals_uninterrupted(base, module_tmp):
    # B = 1e-2: the packing rearranges within the run, so the hop count restored matters
    cfg = MDConfig(model="normal", B=1e-2, steps=1500, equil=200, sample_every=10,
                   sv_every=100, psi_every=100, q_max=3.0, dynamics="nonlinear",
                   quench_every=100)
    whole = copy_shared(base[0], module_tmp, "whole.h5")
    parts = copy_shared(base[0], module_tmp, "parts.h5")
    a = run_md(COMM, whole, cfg, LOG)
    assert run_md(COMM, parts, cfg, LOG, stop_at=900) is None
    assert os.path.exists(checkpoint_path(parts, "normal", "nonlinear"))
    b = run_md(COMM, parts, cfg, LOG, resume=True)
    assert_same_run(a, b, ("kinetic_energy_per_particle", "contacts_opened_fraction",
                           "psi_current_mean", "rms_displacement", "quench_max_displacement",
                           "max_new_contacts", "hops", "hop_transitions", "displaced_from_R"))
    assert a["attrs"]["hop_quenches"] == 15 and a["attrs"]["hops"] > 0
    with h5py.File(whole, "r") as f, h5py.File(parts, "r") as g:
        for key in ("psi", "psi_current"):
            assert np.array_equal(f["results/normal/nonlinear"][key][()],
                                  g["results/normal/nonlinear"][key][()])


# ------------------------------------------------------------------ bad input

def test_bad_input(base, module_tmp, packing):
    path = copy_shared(base[0], module_tmp, "bad.h5")
    with pytest.raises(InputError, match="stability limit"):
        run_md(COMM, path, MDConfig(model="normal", dt=2.0, steps=100, equil=0,
                                    observe=("energy",), dynamics="nonlinear"), LOG)
    with pytest.raises(InputError, match="became unstable"):
        run_md(COMM, path, MDConfig(model="normal", B=50.0, dt=0.1, steps=2000, equil=0,
                                    observe=("energy",), dynamics="nonlinear"), LOG)
    with h5py.File(path, "r") as f:
        assert "results" not in f  # nothing half-written
    bare = os.path.join(module_tmp, "bare.h5")
    write_packing(COMM, bare, packing)
    with pytest.raises(InputError, match="no stored eigenvectors"):
        run_md(COMM, bare, MDConfig(model="stokes", steps=1000, dynamics="nonlinear"), LOG)
    # a checkpoint of the linear integrator is refused by the nonlinear run
    lin = MDConfig(model="normal", steps=400, equil=0, sample_every=10, observe=("energy",))
    assert run_md(COMM, path, lin, LOG, stop_at=200) is None
    ckpt = checkpoint_path(path, "normal")
    nl = MDConfig(model="normal", steps=400, equil=0, sample_every=10, observe=("energy",),
                  dynamics="nonlinear")
    with pytest.raises(InputError, match="dynamics"):
        run_md(COMM, path, nl, LOG, resume=True, checkpoint=ckpt)


@pytest.mark.serial_only
def test_command_line(base, module_tmp):
    path = copy_shared(base[0], module_tmp, "cli.h5")
    assert main(["md", path, "--model", "stokes", "--dynamics", "nonlinear", "--steps", "300",
                 "--equil", "0", "--observe", "energy,psi", "--psi-every", "50"]) == 0
    assert main(["md", path, "--model", "stokes", "--dynamics", "nonlinear", "--steps", "300",
                 "--dt", "5"]) == 2
    with h5py.File(path, "r") as f:
        assert f["results/stokes/nonlinear"].attrs["dynamics"] == "nonlinear"


def test_job_runs_linear_and_nonlinear(module_tmp):
    from granmpi.job import parse_job, run_job

    job = parse_job({"job": {"output": "job-nl.h5", "seed": 2}, "packing": {"n": 64},
                     "modes": {"nev": 0},
                     "observe": {"quantities": ["modes", "energy"]},
                     "md": {"models": ["stokes"], "steps": 300, "equil": 0,
                            "dynamics": ["linear", "nonlinear"], "hessian_model": "stressed"},
                     "exact": {"models": []}})
    path = run_job(COMM, job, LOG, folder=module_tmp)
    with h5py.File(path, "r") as f:
        lin, nl = f["results/stokes/md"].attrs, f["results/stokes/nonlinear"].attrs
        assert lin["dynamics"] == "linear" and lin["hessian_model"] == "stressed"
        assert nl["dynamics"] == "nonlinear" and lin["seed"] == nl["seed"]
    with pytest.raises(InputError, match="dynamics"):
        parse_job({"md": {"models": ["stokes"], "dynamics": ["nonlinear", "curved"]}})

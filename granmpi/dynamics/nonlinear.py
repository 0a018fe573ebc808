"""The full equation of motion (paper eq. 1), integrated with DPD-VV.

    m r_i'' = F^C_i + F^D_i + F^R_i

- F^C: harmonic contact forces at the current positions, ``k (sigma - r_ij)
  n_ij`` for every pair with ``r_ij < sigma``; contacts open (no force, no
  damping once ``r_ij >= sigma``) and new ones form;
- F^D: Stokes drag ``-eta_s v_i`` ('stokes', 'mixed') and the normal dashpots
  ``-eta_n sum_j n_ij n_ij^T (v_i - v_j)`` over the current contacts with the
  current normals ('normal', 'mixed', 'tangential'), plus the tangential
  dashpots ``-eta_t sum_j (I - n_ij n_ij^T) (v_i - v_j)`` ('tangential');
- F^R: the random numbers of the linear run with the same seed
  (``noise.normal_forces(seed, step, gid)`` times ``sqrt(2 B / dt)``, the
  same draw indices as :class:`granmpi.dynamics.Integrator`), with the same
  mean removal where the translations are undamped, so a linear and a
  nonlinear run differ only in the model.

DPD-VV exactly as the linear integrator, h = dt / (2 m):
1. v += h (F^C + F^D + F^R); 2. u += dt v; 3. F^C(u), new F^R, F^D(u, v);
4. v += h (F^C + F^D + F^R); 5. F^D(u, v) again (used by the next step).
The contacts' F^C and dashpots are one sum over the contacts (``f_pair``: a
full pass at step 3, a pass over the recorded contacts with their normals at
step 5, :mod:`granmpi.kernels.nonlinear`), the Stokes drag ``-eta_s v``
another (``f_drag``); the kicks add f_pair + f_drag + F^R in that order.
The state is the displacement u = r - R from the inherent structure R (the
packing) and v, both PETSc Vecs in the layout of the Hessian (particle i at
rows 3i..3i+2 on the rank that owns it in the packing), so every observer of
``granmpi md`` reads them unchanged.

Distribution. Ownership stays that of the packing (particles move by small
fractions of sigma about R, so the domains stay compact). Ghosts within
sigma + skin come through a :class:`~granmpi.decomposition.Halo`, the pairs
within that cutoff from :func:`granmpi.kernels.pair_list` (sorted by global
indices), both rebuilt when some particle has moved more than half the skin
since the last build (a global maximum, so the same decision on every rank).
A pair's separation is ``c_ab + (u_a - u_b)`` with ``c_ab = R_a - R_b +
shift`` fixed at the build (shift the periodic image): it depends on the
pair and u only, not on when the list was built, so a run continues bitwise
after a restore; forces are summed per particle in pair order (the order of
the partners' global indices), so they are bitwise the same on any number of
ranks. The trajectory differs between rank counts only by the rounding of
the mean removal (see :mod:`granmpi.dynamics.integrator`).

The passes over the pairs and the kicks are the kernels of
:mod:`granmpi.kernels.nonlinear` (compiled loops with bitwise numpy twins).
The run itself is :class:`NonlinearRun`, md's run
(:class:`granmpi.dynamics.md.MDRun`) with this integrator and its observers.

Stability. dt is checked against the DPD-VV limit of the linearisation
(computed by the md set-up from lambda_max of H and the damping); contacts
that form add stiffness, so that limit is not a guarantee: a particle moving
more than ``MAX_STEP_MOVE`` sigma in one step, or a non-finite state, ends
the run with an InputError on every rank (and no results are written).
"""

import math

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from ..decomposition import Halo, wrap
from ..errors import InputError, check_integer, check_number
from ..kernels import ActivePairs, contact_forces, kick, kick_drift, pair_list, recorded_forces
from ..noise import normal_forces
from ..observables import (CurrentPsi, NonlinearContacts, NonlinearEnergy, Observable,
                           Observers, current_psi)
from ..operators import Destroyable
from ..parallel import allreduce_sum_int, exact_sum, global_max, row_means
from ..params import ETA, MODELS
from .md import MDRun

__all__ = ["NonlinearIntegrator", "NonlinearObservers", "NonlinearRun", "NonlinearContacts",
           "NonlinearEnergy", "CurrentPsi", "Quench", "Hops", "current_psi", "quench",
           "POISSON_UPPER", "SKIN", "MAX_STEP_MOVE", "REARRANGED", "HOP_FTOL", "HOP_LADDER"]

SKIN = 0.2            # sigma: pair-list skin; rebuilt after a move of half of it
MAX_STEP_MOVE = 0.05  # sigma: a larger move in one step means the run is unstable
REARRANGED = 1e-4     # sigma: a quench farther than this from R is a rearrangement
QUENCH_FTOL = 1e-12   # k sigma: FIRE tolerance of the final quench
HOP_FTOL = 1e-10      # k sigma: FIRE tolerance of the periodic quenches (positions to ~1e-7)
POISSON_UPPER = 2.995732273553991  # -ln(0.05): the 95 % upper bound on a mean when none is seen
# sigma: the distances at which hops are also counted, whatever --hop-distance is
HOP_LADDER = (1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3)


# ---------------------------------------------------------------- the integrator

class NonlinearIntegrator(Destroyable):
    """DPD-VV for eq. 1 around the packing's inherent structure, from u = v = 0 (collective).

    ``model`` one of stokes, normal, mixed, tangential; the coefficients it
    does not use are ignored. ``remove_mean_force``: None removes the mean
    random force where the translations are undamped (every model but Stokes
    drag), as the linear integrator. ``limit``: the DPD-VV limit of the
    linearisation, a dt above it is refused. The interface is that of
    :class:`granmpi.dynamics.Integrator` (u, v, step, step_count, state,
    restore, random_force, products_per_step, remove_mean_force), so
    ``granmpi md``'s loop, checkpoints and observers drive it unchanged.
    """

    OWNED = ("u", "v")

    def __init__(self, packing, model, dt, B, seed, eta_s=ETA, eta_n=ETA, eta_t=0.0,
                 remove_mean_force=None, limit=math.inf, skin=SKIN):
        p = packing
        self.comm = comm = p.comm
        self.packing = p
        self.mass = check_number("mass", p.attrs["mass"])
        self.k, self.sigma = float(p.attrs["spring_constant"]), float(p.attrs["diameter"])
        self.dt = check_number("dt", dt)
        self.B = check_number("B", B, positive=False)
        self.seed = check_integer("seed", seed, 0, 2**64)
        self.limit = check_number("limit", limit, allow_inf=True)
        if self.dt > self.limit:
            raise InputError(f"dt = {self.dt:.6g} is above the stability limit {self.limit:.6g} "
                             f"of DPD-VV for the linearisation of this packing with the {model} "
                             f"damping: use dt <= {self.limit!r}")
        if model not in MODELS:
            raise InputError(f"unknown damping model {model!r}")
        self.model = model
        self.eta_s = float(eta_s) if model in ("stokes", "mixed") else 0.0
        self.eta_n = float(eta_n) if model != "stokes" else 0.0
        self.eta_t = float(eta_t) if model == "tangential" else 0.0
        self.damped = model != "stokes"  # pair dashpots
        if remove_mean_force is None:
            remove_mean_force = self.eta_s == 0.0
        self.remove_mean_force = bool(remove_mean_force)
        self.skin = float(skin)
        if not 0 < self.skin < 0.5 * float(np.min(p.box)) - self.sigma:
            raise InputError(f"the pair-list cutoff sigma + skin = {self.sigma + self.skin:g} must "
                             f"stay below half the box ({0.5 * float(np.min(p.box)):g})")
        self.n_own = n_own = len(p.positions)
        self.n_total = p.n
        self.R = np.ascontiguousarray(p.positions, dtype=np.float64)
        self.gid = np.arange(p.offset, p.offset + n_own, dtype=np.int64)
        self._h = self.dt / (2.0 * self.mass)
        self._amplitude = math.sqrt(2.0 * self.B / self.dt)
        self.products_per_step = 2 if self.damped else 1  # passes over the pairs
        # the force terms that are zero in this model (not read by the kicks): drag, noise
        self._zero = (self.eta_s == 0.0, self.B == 0.0)
        # u and v are the first rows of (capacity, 3) buffers whose next rows take the
        # ghosts, so the passes read own and ghost rows without copying the own ones; a
        # rebuild with more ghosts than the capacity falls back to separate local arrays
        halo = Halo(comm, wrap(self.R, p.box), p.box, self.sigma + self.skin)
        capacity = self._capacity(n_own, halo.n_ghost)
        self._ubuf, self._vbuf = np.zeros((capacity, 3)), np.zeros((capacity, 3))
        self.u_a, self.v_a = self._ubuf[:n_own], self._vbuf[:n_own]
        self._uf, self._vf = self.u_a.reshape(-1), self.v_a.reshape(-1)  # views
        size = (3 * n_own, 3 * self.n_total)
        self.u = PETSc.Vec().createWithArray(self._uf, size=size, comm=comm)
        self.v = PETSc.Vec().createWithArray(self._vf, size=size, comm=comm)
        # f_pair: the contacts' forces and dashpots; f_drag: -eta_s v; fr: F^R
        self.f_pair, self.f_drag, self.fr = (np.zeros((n_own, 3)) for _ in range(3))
        self.rebuilds = 0
        self.step_count = 0
        self._ref_keys = self._reference_keys()
        self._build(halo)
        self.energy_R = self._listed_R  # u = 0: the list holds every contact of R
        self._draw(0)
        self._forces(new_u=True)

    # -- pairs and ghosts

    @staticmethod
    def _capacity(n_own, n_ghost):
        """Rows of the local buffers: the own ones, the first build's ghosts and half as
        many again (a later build with more ghosts uses separate local arrays)."""
        return n_own + (n_ghost + max(64, n_ghost // 2) if n_ghost else 0)

    def _reference_keys(self):
        c = np.asarray(self.packing.contacts, dtype=np.int64).reshape(-1, 2)
        keys = c[:, 0] * self.n_total + c[:, 1]
        return np.sort(keys)

    def _build(self, halo=None):
        """Ghosts and the pair list within sigma + skin of the current positions
        (``halo``: the Halo of these positions, if made already)."""
        box, n_own = self.packing.box, self.n_own
        x = self.R + self.u_a  # R need not be wrapped: shifts from these, not wrapped ones
        cutoff = self.sigma + self.skin
        self.halo = halo if halo is not None else Halo(self.comm, wrap(x, box), box, cutoff)
        gid_l = np.concatenate([self.gid, self.halo.exchange(self.gid)])
        xl = np.concatenate([x, self.halo.exchange(x)])
        Rl = np.concatenate([self.R, self.halo.exchange(self.R)])
        a, b = pair_list(wrap(xl, box), gid_l, n_own, box, cutoff)
        image = np.rint((xl[a] - xl[b]) / box)
        if len(a) and np.abs(image).max() > 127:
            raise InputError("a pair lies more than 127 periodic images apart: wrap the packing")
        shift = -box * image
        self.a, self.b = a.astype(np.int32), b.astype(np.int32)
        self.c = np.ascontiguousarray((Rl[a] - Rl[b]) + shift)  # (P, 3): the pair geometry
        self.pairs = (self.a, self.b, self.c)
        self.active = ActivePairs(len(a))
        self.gid_a, self.gid_b = gid_l[a], gid_l[b]
        self.u_built = self.u_a.copy()
        n_local = len(xl)
        if self.comm.Get_size() == 1 and n_local == n_own:  # no ghosts: the state itself
            self.u_l, self.v_l = self.u_a, self.v_a
        elif n_local <= len(self._ubuf):  # own rows the state, ghosts after them
            self.u_l, self.v_l = self._ubuf[:n_local], self._vbuf[:n_local]
        else:
            self.u_l, self.v_l = np.zeros((n_local, 3)), np.zeros((n_local, 3))
        self._own_rows_shared = np.shares_memory(self.u_l, self.u_a)
        # pairs counted on this rank (first partner owned), and the reference contacts among them
        self.counted = a < n_own
        keys = self.gid_a * self.n_total + self.gid_b
        self.is_reference = np.zeros(len(a), dtype=bool)
        pos = np.searchsorted(self._ref_keys, keys)
        hit = (pos < len(self._ref_keys)) & self.counted
        hit[hit] = self._ref_keys[pos[hit]] == keys[hit]
        self.is_reference = hit
        # for each reference contact (in sorted key order) its pair, or -1 if not listed
        order = np.flatnonzero(hit)
        self.ref_pair = np.full(len(self._ref_keys), -1, dtype=np.int64)
        self.ref_pair[np.searchsorted(self._ref_keys, keys[order])] = order
        # each counted pair's overlap at R, for the energy change (potential_change)
        self.r0 = np.sqrt((self.c * self.c).sum(axis=1))
        self.s0 = np.where(self.counted & (self.r0 < self.sigma), self.sigma - self.r0, 0.0)
        self._listed_R = 0.5 * self.k * float(exact_sum(self.comm, self.s0 * self.s0)[0])
        self.rebuilds += 1

    def _locals(self, with_u=True, with_v=True):
        """Own and ghost rows of u and/or v (the ghosts received in place)."""
        n_own = self.n_own
        if self.u_l is self.u_a:
            return  # no ghosts (one rank: pairs take the minimum image)
        if not self._own_rows_shared:
            if with_u:
                self.u_l[:n_own] = self.u_a
            if with_v:
                self.v_l[:n_own] = self.v_a
        if with_u and with_v:  # one message for both
            self.halo.exchange_many([self.u_a, self.v_a], [self.u_l[n_own:], self.v_l[n_own:]])
        elif with_u:
            self.halo.exchange(self.u_a, out=self.u_l[n_own:])
        elif with_v:
            self.halo.exchange(self.v_a, out=self.v_l[n_own:])

    def _forces(self, new_u):
        """F^C and F^D at the current u, v (collective); ``new_u`` False: u has not changed
        since the last call (DPD-VV's step 5), so the recorded contacts and normals serve
        and, without pair dashpots, F^C is unchanged."""
        if new_u:
            self._locals(with_u=True, with_v=self.damped)
            contact_forces(self.u_l, self.v_l, self.pairs, self.n_own, self.sigma, self.k,
                           self.eta_n, self.eta_t, self.damped, self.f_pair, self.active)
        elif self.damped:
            self._locals(with_u=False, with_v=True)
            recorded_forces(self.v_l, self.n_own, self.eta_n, self.eta_t, True, self.f_pair,
                            self.active)
        if self.eta_s:
            np.multiply(self.v_a, -self.eta_s, out=self.f_drag)

    def _draw(self, step):
        if self.B == 0.0:
            return  # no noise: F^R stays zero (no draw)
        z = normal_forces(self.seed, step, self.gid)
        if self.remove_mean_force:
            mean = row_means(self.comm, z, self.n_total)
            for a in range(3):
                z[:, a] -= mean[a]
        np.multiply(z, self._amplitude, out=self.fr)

    # -- the step

    def _kick(self):
        kick(self.v_a, self.f_pair, self.f_drag, self.fr, self._h, *self._zero)

    def step(self):
        """One DPD-VV step of eq. 1 (collective)."""
        if self.step_count + 1 >= 2**63:
            raise InputError("the step counter would pass 2**63")
        top = kick_drift(self.u_a, self.v_a, self.f_pair, self.f_drag, self.fr, self._h,  # 1, 2
                         self.dt, self.u_built, *self._zero)
        self.step_count += 1
        self._check_and_rebuild(top)
        self._draw(self.step_count)                    # 3
        self._forces(new_u=True)
        self._kick()                                   # 4
        self._forces(new_u=False)                      # 5
        self.u.stateIncrease()
        self.v.stateIncrease()

    def _check_and_rebuild(self, local):
        m2, v2, finite = local
        top = global_max(self.comm, [m2, v2, 0.0 if finite else math.inf])
        step_move = math.sqrt(top[1]) * self.dt
        if not (math.isfinite(top[0]) and math.isfinite(top[2])
                and step_move <= MAX_STEP_MOVE * self.sigma):
            raise InputError(
                f"the nonlinear run became unstable at step {self.step_count}: a particle moved "
                f"{step_move:.3g} sigma in one step (more than {MAX_STEP_MOVE:g}); use a smaller "
                f"dt (now {self.dt:g}; DPD-VV limit of the linearisation {self.limit:.4g}) or a "
                f"smaller B (now {self.B:g})")
        if top[0] > (0.5 * self.skin) ** 2:
            self._build()

    def run(self, n_steps, callback=None):
        for _ in range(check_integer("n_steps", n_steps, 0, 2**63)):
            self.step()
            if callback is not None:
                callback(self.step_count, self.u, self.v)

    # -- what observers need

    def pair_geometry(self):
        """(distances r (P,), separations d (P, 3)) of the listed pairs at the current u."""
        self._locals(with_u=True, with_v=False)
        d = self.c + (self.u_l[self.a] - self.u_l[self.b])
        return np.sqrt((d * d).sum(axis=1)), d

    def potential_change(self, r=None):
        """Harmonic energy at R + u less that at R (collective, rank-independent).

        Summed per pair as (k / 2) (s - s0)(s + s0), s and s0 the overlaps
        now and at R, not as the difference of two totals: ``exact_sum``
        rounds each term to max|term| 2^-38, so totals of about 300 contacts
        at overlaps of 3e-2 carried a floor of 1e-15 per particle, 4e-4 of
        the energy at B = 1e-12, growing as 1 / B below it (tests/test_nonlinear.py).
        For a pair closed at both, s - s0 = r0 - r = -(2 c.w + w.w) / (r + r0)
        with w = u_a - u_b, free of the cancellation in r0 - r (whose rounding,
        1e-16 a pair, was 2 % of u.K u / 2 at |u| = 1e-9).
        Contacts of R that have left the pair list (a rearrangement) add
        -(k / 2) s0^2 through the listed pairs' energy at R less ``energy_R``
        (exactly 0 while none has: the same terms give the same rounded sum).
        """
        if r is None:  # given, r is pair_geometry()'s at this u, which made u_l current
            r, _ = self.pair_geometry()
        w = self.u_l[self.a] - self.u_l[self.b]
        closed = self.counted & (r < self.sigma)
        s = np.where(closed, self.sigma - r, 0.0)
        ds = s - self.s0
        both = closed & (self.s0 > 0)
        cw, ww = (self.c[both] * w[both]).sum(axis=1), (w[both] * w[both]).sum(axis=1)
        ds[both] = -(2.0 * cw + ww) / (r[both] + self.r0[both])
        change = 0.5 * self.k * float(exact_sum(self.comm, ds * (s + self.s0))[0])
        return change + (self._listed_R - self.energy_R)

    def ghost_velocities(self):
        self._locals(with_u=False, with_v=True)
        return self.v_l

    # -- checkpoints

    def random_force(self):
        return self.fr.ravel().copy()

    def state(self):
        return dict(u=self._uf.copy(), v=self._vf.copy(), f_r=self.random_force(),
                    step=self.step_count)

    def restore(self, state):
        """Continue from a state (u, v, step and optional f_r; collective)."""
        size = 3 * self.n_own
        arrays, ok = {}, True
        for key in ("u", "v", "f_r"):
            value = state.get(key)
            if value is None:
                ok &= key == "f_r"
                continue
            value = np.asarray(value, dtype=np.float64).ravel()
            ok &= len(value) == size and bool(np.all(np.isfinite(value)))
            arrays[key] = value
        if not self.comm.allreduce(int(ok), op=MPI.MIN):
            raise InputError(f"a state needs finite u and v of 3 n_own = {size} entries on "
                             "every rank")
        step = check_integer("step", state.get("step"), 0, 2**63)
        if self.remove_mean_force:
            rows = arrays["v"].reshape(-1, 3)
            total = np.array(self.comm.allreduce(rows.sum(axis=0)))
            scale = self.comm.allreduce(float(np.abs(rows).sum()))
            if np.abs(total).max() > 1e-9 * max(scale, 1e-300):
                raise InputError("the total momentum of the state is not zero, but the mean "
                                 "random force is removed")
        self._uf[:] = arrays["u"]
        self._vf[:] = arrays["v"]
        self.step_count = step
        self._build()
        if "f_r" in arrays:
            self.fr[:] = arrays["f_r"].reshape(-1, 3)
        else:
            self._draw(step)
        self._forces(new_u=True)
        self.u.stateIncrease()
        self.v.stateIncrease()


# ---------------------------------------------------------------- observers

class Quench(Observable):
    """No samples: at the end, FIRE-quench the state and compare the minimum with R
    (:func:`quench`)."""

    name = "quench"
    every = 0

    def __init__(self, setup):
        self.integ = setup.integ

    def result(self):
        return {}, quench(self.integ), {}


class Hops(Observable):
    """Hops between inherent structures, counted by periodic FIRE quenches (``quench_every``).

    Every ``every`` steps a copy of the state is FIRE-minimised (``HOP_FTOL``;
    the trajectory is untouched) and its minimum compared with the previous
    one (at first R, the packing): displacements by the minimum image, less
    their mean. A particle that moved more than ``distance`` (sigma) has
    *hopped*; an interval in which the minimum moved more than ``REARRANGED``
    anywhere is a *transition*. Results: ``hops`` (particle hops summed over
    intervals), ``hop_transitions``, ``hop_quenches``, the observed time
    ``hop_time`` = quenches x every x dt, ``hop_rate`` = hops / (N hop_time)
    per particle and unit time with its Poisson error ``hop_rate_err``
    (hops of one cascade are not independent: the scan's error over packings
    and seeds is the one to quote), ``hop_rate_upper`` (the 95 % bound,
    3 / (N hop_time) when none was seen, else nan), ``transition_rate`` per
    unit time; ``displaced_from_R``: particles farther than ``distance``
    from R at the last quench; ``hop_max_displacement_max``, the largest
    move of a quenched particle between two quenches; datasets
    ``hop_counts``, ``hop_max_displacement`` (sigma) per quench, and
    ``hops_by_distance``: the hops summed over intervals at each distance of
    ``hop_ladder`` (``HOP_LADDER``, 1e-3 to 0.3 sigma), so that the rate's
    dependence on the threshold is in every result. The last minimum is
    checkpointed (rows ``hop_last``), so a resumed run counts the same hops.
    """

    name = "hops"
    ROWS = {"hop_last": "particles"}

    def __init__(self, setup, every, distance, dt):
        self.integ, self.comm = setup.integ, setup.comm
        self.every = int(every)
        self.distance, self.dt = float(distance), float(dt)
        self.n = setup.packing.n
        self.last = self.integ.R.copy()
        self.counts, self.tops = [], []
        self.ladder = np.zeros(len(HOP_LADDER), dtype=np.int64)

    def _from(self, x, ref):
        box = self.integ.packing.box
        d = x - ref
        d -= box * np.rint(d / box)
        d -= np.array(self.comm.allreduce(d.sum(axis=0))) / self.n
        return np.sqrt((d * d).sum(axis=1))

    def sample(self, now):
        from ..minimize import fire

        it = self.integ
        x = fire(self.comm, it.gid, it.R + it.u_a, it.packing.box, HOP_FTOL, sigma=it.sigma,
                 k=it.k, mass=it.mass).x
        moved = self._from(x, self.last)
        self.counts.append(allreduce_sum_int(self.comm, int((moved > self.distance).sum())))
        self.ladder += [allreduce_sum_int(self.comm, int((moved > d).sum())) for d in HOP_LADDER]
        self.tops.append(float(global_max(self.comm, [float(moved.max(initial=0.0))])[0]))
        self.last = np.ascontiguousarray(x)

    def state(self):
        return dict(hop_counts=np.array(self.counts, dtype=np.int64),
                    hop_max_displacement=np.array(self.tops, dtype=np.float64),
                    hops_by_distance=self.ladder.copy()), dict(hop_last=self.last)

    def restore(self, data, rows):
        self.counts = [int(c) for c in np.asarray(data["hop_counts"])]
        self.ladder = np.asarray(data["hops_by_distance"], dtype=np.int64).copy()
        self.tops = [float(t) for t in np.asarray(data["hop_max_displacement"])]
        self.last = np.asarray(rows["hop_last"], dtype=np.float64).reshape(-1, 3).copy()

    def result(self):
        counts, tops = np.array(self.counts, dtype=np.int64), np.array(self.tops)
        time = len(counts) * self.every * self.dt
        hops, moves = int(counts.sum()), int((tops > REARRANGED).sum())
        exposure = self.n * time
        away = self._from(self.last, self.integ.R)
        attrs = dict(hop_quench_every=self.every, hop_distance=self.distance,
                     hop_quenches=len(counts), hop_time=time, hops=hops,
                     hop_transitions=moves,
                     displaced_from_R=allreduce_sum_int(self.comm,
                                                        int((away > self.distance).sum())))
        nan = float("nan")
        attrs["hop_rate"] = hops / exposure if exposure else nan
        attrs["hop_rate_err"] = math.sqrt(hops) / exposure if exposure else nan
        attrs["hop_rate_upper"] = POISSON_UPPER / exposure if exposure and not hops else nan
        attrs["transition_rate"] = moves / time if time else nan
        attrs["transition_rate_err"] = math.sqrt(moves) / time if time else nan
        attrs["hop_max_displacement_max"] = float(tops.max(initial=0.0))
        return dict(hop_counts=counts, hop_max_displacement=tops,
                    hops_by_distance=self.ladder.copy(),
                    hop_ladder=np.array(HOP_LADDER)), attrs, {}


class NonlinearObservers(Observers):
    """md's observers on the nonlinear state, and what only the nonlinear run has (collective).

    K_l on the stored modes, S_v(q) with the reference positions R, Psi_i over
    the reference contacts are md's (:class:`~granmpi.observables.Observers`);
    'energy' is :class:`NonlinearEnergy` (the potential energy at the current
    positions less that of R) instead of md's; :class:`NonlinearContacts`
    always, :class:`CurrentPsi` with 'psi', and the final :class:`Quench`.
    """

    def __init__(self, comm, packing, vectors, observe, q_max, shells, per_bin, every, integ,
                 extra=()):
        self.integ = integ
        mine = [NonlinearContacts] + ([NonlinearEnergy] if "energy" in observe else []) \
            + ([CurrentPsi] if "psi" in observe else [])
        super().__init__(comm, packing, vectors, tuple(o for o in observe if o != "energy"),
                         q_max, shells, per_bin, every, extra=mine + [Quench] + list(extra),
                         integ=integ)

    def current_psi(self):
        """Psi_i over the contacts at the current positions (n_own,)."""
        return current_psi(self.integ)

    @staticmethod
    def warn_if_open(logger, attrs, threshold, B):
        """Open contacts are part of the model here: nothing to warn about."""


def quench(integ, ftol=QUENCH_FTOL):
    """FIRE-minimise the current configuration; compare the minimum with R (collective).

    Returns dict(quench_max_displacement, quench_rms_displacement,
    rearranged): displacements (minimum image, less their mean) of the
    quenched positions from R, and whether the largest exceeds ``REARRANGED``.
    """
    from ..minimize import fire

    p = integ.packing
    x = integ.R + integ.u_a
    result = fire(integ.comm, integ.gid, x, p.box, ftol, sigma=integ.sigma, k=integ.k,
                  mass=integ.mass)
    d = result.x - integ.R
    d -= p.box * np.rint(d / p.box)
    d -= np.array(integ.comm.allreduce(d.sum(axis=0))) / p.n
    d2 = (d * d).sum(axis=1)
    top = float(global_max(integ.comm, [float(d2.max(initial=0.0))])[0])
    rms = math.sqrt(float(exact_sum(integ.comm, d2)[0]) / p.n)
    return dict(quench_max_displacement=math.sqrt(top), quench_rms_displacement=rms,
                rearranged=bool(math.sqrt(top) > REARRANGED),
                quench_iterations=int(result.iterations))


# ---------------------------------------------------------------- the run

class NonlinearRun(MDRun):
    """``granmpi md --dynamics nonlinear``: md's set-up, loop, checkpoints and results
    (``/results/<model>/nonlinear``) with :class:`NonlinearIntegrator` and
    :class:`NonlinearObservers` (collective)."""

    KIND = "nonlinear"

    def _integrator(self, limit):
        c = self.config
        return NonlinearIntegrator(self.packing, c.model, c.dt, c.B, c.seed, eta_s=c.eta_s,
                                   eta_n=c.eta_n, eta_t=c.eta_t,
                                   remove_mean_force=c.remove_mean_force, limit=limit)

    def _observers(self):
        c = self.config
        extra = list(self.extra_observables)
        if c.quench_every:
            extra.insert(0, lambda setup: Hops(setup, c.quench_every, c.hop_distance, c.dt))
        return NonlinearObservers(self.comm, self.packing, self.vectors, c.observe, c.q_max,
                                  c.sv_shells, c.sv_per_bin,
                                  (c.sample_every, c.sv_every, c.psi_every), self.integ,
                                  extra=extra)

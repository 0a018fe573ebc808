"""The steady state of the stressed linearisation under contact damping, without time steps.

``m u'' + Gamma u' + K u = F^R`` with ``<F^R(t) F^R(s)> = 2 B delta(t - s)``,
K the stressed Hessian (prestress kept: the small-B limit of eq. 1) and Gamma
the normal, tangential or mixed damping. None of these Gamma commutes with K,
so the stationary covariance does not split into K's modes: it solves a
Lyapunov equation of order 6N. Densely (``granmpi.exact.dense_lyapunov``,
in K's modes by :mod:`granmpi.lyapunov`) that is O(N^3) and stops near
N = 2000; this module reaches any N.

**Reduced Lyapunov.** V (3N x n, orthonormal) holds the lowest n eigenvectors
of K (eigenvalues kappa), the soft band where the prestress cancels most of H
and where the modes' damping couples them most. The modal amplitudes
``(a_u, a_v) = (V^T u, V^T v)`` are given the exact stationary covariance S
(2n x 2n) of ``m a'' + g a' + kappa a = V^T F^R`` with the full damping block
``g = V^T Gamma V`` (:func:`granmpi.lyapunov.modal_lyapunov`). The complement of V
carries the velocity covariance that the commuting models have,

    (B/m) Q (Q^T Gamma Q)^-1 Q^T = (B/m) (Gamma^+ - G Sg^-1 G^T),
    G = Gamma^+ V,  Sg = V^T G,

(the block-inverse identity, so Q is never formed): a sample is
``y - G Sg^-1 V^T y`` with ``y = sqrt(B/m) Gamma^+ C^T z`` for the factor
``Gamma = C^T C`` (:func:`granmpi.operators.damping_factor`), one CG solve. The
complement's displacements are ``sqrt(m) K_Q^(-1/2)`` of an independent such
draw, computed only when an observable reads u (``energy``, ``contacts``):
a Chebyshev series of x^(-1/2) on [kappa_n, ||K||_inf], which holds the
complement's spectrum (products with K only, the iterate projected off V and
the translations every ``granmpi.sampling.DEFLATE_EVERY`` products, where the series
grows).

What it leaves out: the damping couplings ``V^T Gamma Q`` between the two
parts and the non-commutation of K and Gamma inside the complement. Both
shrink as n grows. The commuting covariance is right where the complement's
modes are damped strongly against their spacing (high frequencies) and
wrong, by 13 % of its share at N = 1000 and 55 to 80 % at N = 16000, where
they are soft and weakly damped (measured in ``docs/stressed.md``). So the
stage's error estimate (:mod:`granmpi.exact`) is the larger of twice the
largest relative change of the checked expected values from n / 2 to n modes
and the largest share of them that the complement carries. Psi, a local
quantity, lives mostly in the complement; the optional relaxation
(``relax_time``) carries each draw towards the true steady state by the full
dynamics, which fixes the fast part first.

Random numbers: the reduced block's from (seed, 8 * sample + 4, mode index),
the complement's from (seed, 8 * sample + stream, global contact or particle
index), so samples do not depend on the rank count.
"""

import math

import numpy as np

from .dynamics import Integrator
from .errors import InputError
from .lyapunov import modal_lyapunov
from .modes import not_at_minimum
from .noise import normal_forces
from .operators import Destroyable, cg_solver, damping_factor
from .params import default
from .sampling import (SERIES_TOL, InverseSqrtSeries, checked_solve, chebyshev_inverse_sqrt,
                       mean_free, rank_dots)

__all__ = ["ReducedSampler", "reduced_lyapunov", "PREFIX", "chebyshev_inverse_sqrt"]

PREFIX = "granmpi_reduced_"
# a requested vector with less than this fraction of its norm outside V has no
# complement term (it would be the difference of two nearly equal numbers)
IN_V = 1e-6
SIGN_SEED = 0x5EED  # the key of the vector that fixes the modes' signs
RELAX_DT = 0.1      # DPD-VV step of the optional relaxation (omega_max dt about 0.27)
RELAX_KEY = 0x9E3779B97F4A7C15  # added to the seed for the relaxation's noise


def reduced_lyapunov(kappa, g, mass, B):
    """Stationary covariance S (2n x 2n) of (a, a') with ``m a'' + g a' + diag(kappa) a = f``,
    ``<f f^T> = 2 B I delta``: the solution of ``A S + S A^T + D = 0``
    (:func:`granmpi.lyapunov.modal_lyapunov`, on every rank)."""
    return modal_lyapunov(kappa, g, mass, B)[0]


def _cholesky(S):
    return np.linalg.cholesky(S + 1e-14 * np.abs(S).max() * np.eye(len(S)))


class _Reduced:
    """The reduced solution on the first ``n`` columns: S, its factor, Sg^-1 (every rank)."""

    def __init__(self, kappa, g, sg, mass, B):
        self.n = len(kappa)
        self.S = reduced_lyapunov(kappa, g, mass, B)
        self.L = _cholesky(self.S)
        self.sg_inv = np.linalg.inv(sg)


class ReducedSampler(Destroyable):
    """Independent steady-state (u, v) of the stressed K with non-commuting damping (collective).

    ``K`` the stressed Hessian, ``damping`` a Damping built on it (normal,
    tangential or mixed) with dashpots ``eta_n`` (and ``eta_t``), ``kappa``
    (n,) and ``vectors`` (n x 3 n_own, this rank's columns, as
    :class:`granmpi.modes.Modes` holds them) the lowest eigenpairs of K,
    orthonormal and orthogonal to the translations. ``need_u``: also fill u on
    the complement (a Chebyshev series per sample); otherwise u holds only the
    reduced block ``V a_u``. ``relax_time``: evolve each draw by that time of
    the full dynamics (DPD-VV at ``relax_dt``). ``sample(index)`` fills
    ``self.u`` and ``self.v``; :meth:`quadratic` gives the expected quadratic
    forms of v on n and n / 2 modes. Memory: two 3N x n blocks (V and G).
    """

    OWNED = ("_inv_sqrt", "_integ", "_ksp", "_gamma_copy", "C", "u", "v", "_x", "_y", "_z")

    def __init__(self, packing, K, damping, kappa, vectors, B, seed, eta_n, eta_t=0.0,
                 rtol=default("rtol"), need_u=True, relax_time=0.0, relax_dt=RELAX_DT,
                 relax_gap=0.0):
        if not K.getAttr("granmpi_stressed"):
            raise InputError("the reduced Lyapunov sampler is for the stressed Hessian K")
        if damping.model == "stokes":
            raise InputError("Stokes drag commutes with K: use granmpi.sampling.ExactSampler")
        kappa = np.asarray(kappa, dtype=np.float64)
        if len(kappa) < 2:
            raise InputError(f"the reduced Lyapunov sampler needs at least 2 modes of K, got "
                             f"{len(kappa)}")
        self.check_modes(packing, kappa)
        self.comm, self.packing, self.K, self.damping = packing.comm, packing, K, damping
        self.B, self.seed, self.rtol, self.need_u = float(B), int(seed), rtol, bool(need_u)
        self.mass = packing.attrs["mass"]
        self.V = np.ascontiguousarray(np.asarray(vectors, dtype=np.float64).T)
        self._fix_signs()
        self.kappa = kappa
        self.u, self.v = K.createVecs()
        self._x, self._y = K.createVecs()
        self._inv_sqrt = None
        self.C = damping_factor(packing, eta_n, eta_t if damping.model == "tangential" else 0.0)
        self._z = self.C.createVecLeft()
        self.rows_per_contact = self.C.getSize()[0] // max(packing.n_contacts, 1)
        self._gamma_copy = self._ksp = None
        self.iterations = []
        self._gamma = self._gamma_matrix()
        self._ksp = cg_solver(self._gamma, PREFIX + "damping_", rtol)
        self._gid = np.arange(packing.offset, packing.offset + len(packing.positions),
                              dtype=np.int64)
        lo, hi = self.C.getOwnershipRange()
        self._cid = np.arange(lo // self.rows_per_contact, hi // self.rows_per_contact,
                              dtype=np.int64)
        n = len(kappa)
        # G = Gamma^+ V (n solves), g = V^T Gamma V, Sg = V^T G
        self.G = np.empty_like(self.V)
        g = np.empty((n, n))
        for col in range(n):  # a column of Gamma V at a time: no third 3N x n block
            self._x.setArray(self.V[:, col])
            self._gamma.mult(self._x, self._y)
            g[:, col] = self._dots(self.V, self._y.getArray(readonly=True))
            self._solve(self._x, self._y)
            self.G[:, col] = self._y.getArray(readonly=True)
        sg = self._dots(self.V, self.G)
        self.g = 0.5 * (g + g.T)
        sg = 0.5 * (sg + sg.T)
        self.full = _Reduced(kappa, self.g, sg, self.mass, self.B)
        h = n // 2
        self.half = _Reduced(kappa[:h], self.g[:h, :h], sg[:h, :h], self.mass, self.B)
        self._integ = None
        self.relax_steps = self.gap_steps = 0
        self.chain_at = None  # the sample whose end state the chain's trajectory holds
        if relax_gap < 0 or (relax_gap > 0 and relax_time <= 0):
            raise InputError(f"the chain's gap between samples must be >= 0 and needs a "
                             f"relaxation time > 0, got gap {relax_gap!r}, relaxation "
                             f"{relax_time!r}")
        if relax_time > 0:
            self.need_u = True  # the dynamics moves u and v together
            self.relax_steps = max(1, int(math.ceil(relax_time / relax_dt)))
            if relax_gap > 0:
                self.gap_steps = max(1, int(math.ceil(relax_gap / relax_dt)))
            # the dynamics' noise has a key of its own: no number of a draw recurs in it
            self._integ = Integrator(K, damping, self.mass, relax_dt, self.B,
                                     (self.seed + RELAX_KEY) % 2**64, packing.offset,
                                     len(packing.positions))

    # -- set-up

    @staticmethod
    def check_modes(packing, kappa):
        """The lowest eigenvalues of K: positive (the translations left out) and ascending."""
        if kappa[0] <= 0:
            raise not_at_minimum(f"the stressed K has an eigenvalue {kappa[0]:.3e} <= 0 beyond "
                                 "the translations", packing.attrs.get("max_force"))
        if np.any(np.diff(kappa) < -1e-12 * abs(kappa[-1])):
            raise InputError("the modes of K must be in ascending order")

    def _fix_signs(self):
        """Each column's sign set by a fixed random vector keyed by particle: the reduced
        block's samples then do not depend on the eigensolver's sign choice (or rank count)."""
        gid = np.arange(self.packing.offset, self.packing.offset + len(self.packing.positions))
        ref = normal_forces(SIGN_SEED, 0, gid).ravel()
        self.V *= np.where(self._dots(self.V, ref) < 0, -1.0, 1.0)

    def _gamma_matrix(self):
        d = self.damping
        if d.matrix is None:
            raise InputError(f"the {d.model} damping on K needs its assembled dashpot matrix "
                             "(granmpi.operators.damping_operator with the stressed K)")
        if not d.scale:
            return d.matrix
        self._gamma_copy = d.matrix.duplicate(copy=True)  # ours to destroy
        self._gamma_copy.shift(d.scale)
        return self._gamma_copy

    def _dots(self, a, x):
        """a^T x over every rank's rows (a: columns, x: a vector or columns)."""
        return rank_dots(self.comm, a, x)

    def _solve(self, rhs, out):
        checked_solve(self._ksp, rhs, out, "Gamma", self.rtol, self.iterations)

    # -- sampling

    def _complement_draw(self, index, stream, out):
        """out = a velocity on the complement of V with covariance (B/m) Q (Q^T Gamma Q)^-1 Q^T."""
        z = normal_forces(self.seed, 8 * index + stream, self._cid)[:, :self.rows_per_contact]
        self._z.setArray(np.ascontiguousarray(z).ravel())
        self.C.multTranspose(self._z, self._x)
        if self.damping.scale:  # mixed: Gamma = eta_s I + dashpots, C = [sqrt(eta_s) I; ...]
            zp = normal_forces(self.seed, 8 * index + stream + 1, self._gid).ravel()
            self._x.setArray(self._x.getArray(readonly=True) + math.sqrt(self.damping.scale) * zp)
        self._solve(self._x, out)
        y = out.getArray(readonly=True) * math.sqrt(self.B / self.mass)
        y = y - self.G @ (self.full.sg_inv @ self._dots(self.V, y))
        out.setArray(y)

    def _reduced_draw(self, index):
        """(a_u, a_v): sample ``index``'s draw of the reduced block's amplitudes."""
        n = len(self.kappa)
        z = normal_forces(self.seed, 8 * index + 4, np.arange(-(-2 * n // 3))).ravel()[:2 * n]
        a = self.full.L @ z
        return a[:n], a[n:]

    def sample(self, index):
        """Fill u and v with steady-state sample ``index`` (collective).

        In a chain (``relax_gap`` > 0) sample ``index`` continues the trajectory that ended
        at sample ``index - 1`` when the sampler holds it (:attr:`chain_at`): the reduced
        block's amplitudes are drawn afresh and the whole state evolved by the gap;
        otherwise (the first sample, or independent draws) as below.
        """
        if self.gap_steps and self.chain_at is not None and self.chain_at == index - 1:
            self._continue(index)
            return
        a_u, a_v = self._reduced_draw(index)
        self._complement_draw(index, 0, self.v)
        self.v.setArray(self.v.getArray(readonly=True) + self.V @ a_v)
        u_v = self.V @ a_u
        if self.need_u:
            self._complement_draw(index, 2, self._y)
            y = self._y.getArray(readonly=True).copy()
            self.u.setArray(math.sqrt(self.mass) * self._series(y) + u_v)
        else:
            self.u.setArray(u_v)
        if self._integ is not None:
            self._relax(index)
            if self.gap_steps:
                self.chain_at = index

    def _continue(self, index):
        """The chain's next sample: the trajectory's state with the reduced block's
        amplitudes replaced by a fresh draw, evolved by ``gap_steps`` steps."""
        integ = self._integ
        a_u, a_v = self._reduced_draw(index)
        u = integ.u.getArray(readonly=True).copy()
        v = integ.v.getArray(readonly=True).copy()
        u += self.V @ (a_u - self._dots(self.V, u))
        v += self.V @ (a_v - self._dots(self.V, v))
        integ.restore(dict(u=u, v=v, step=integ.step_count))
        integ.run(self.gap_steps)
        self.u.setArray(integ.u.getArray(readonly=True))
        self.v.setArray(integ.v.getArray(readonly=True))
        self.chain_at = index

    def chain_state(self):
        """The chain's trajectory (this rank's u, v, F^R and its step, the sample it ended
        at), for a checkpoint; None when the sampler is not a chain or holds none."""
        if not self.gap_steps or self.chain_at is None:
            return None
        integ = self._integ
        return dict(u=integ.u.getArray(readonly=True).copy(),
                    v=integ.v.getArray(readonly=True).copy(), f_r=integ.random_force(),
                    step=integ.step_count, sample=self.chain_at)

    def restore_chain(self, state):
        """Continue the chain from :meth:`chain_state`'s ``state`` (collective)."""
        self._integ.restore(dict(u=state["u"], v=state["v"], f_r=state["f_r"],
                                 step=int(state["step"])))
        self.chain_at = int(state["sample"])

    def _relax(self, index):
        """Evolve the draw by relax_steps DPD-VV steps of the full stressed dynamics.

        The noise of sample ``index`` has the random-step indices index (s + 1) ..
        index (s + 1) + s (s = relax_steps), so every sample has its own. Whatever the
        draw's error, the dynamics carries it towards the stationary state: each part
        by exp(-2 r t) at its relaxation rate r, so the fast, local part of the
        complement, which the commuting covariance describes worst, relaxes first.
        """
        integ = self._integ
        v = self.v.getArray(readonly=True).copy()
        if integ.remove_mean_force:  # the undamped translations: exactly none
            mean_free(self.comm, v, self.packing.n)
        integ.restore(dict(u=self.u.getArray(readonly=True), v=v,
                           step=index * (self.relax_steps + 1)))
        integ.run(self.relax_steps)
        self.u.setArray(integ.u.getArray(readonly=True))
        self.v.setArray(integ.v.getArray(readonly=True))

    def _series(self, y):
        """K^(-1/2) y on the complement of V and the translations (products with K)."""
        if self._inv_sqrt is None:
            self._inv_sqrt = InverseSqrtSeries(self.comm, self.K, self.V, float(self.kappa[-1]),
                                               self.packing.n, SERIES_TOL)
        out = self._inv_sqrt(y)
        self.iterations.append(self._inv_sqrt.products)
        return out

    # -- expected values

    def quadratic(self, columns, complement=False):
        """Expected ``w^T v v^T w`` for each column w of ``columns`` (this rank's rows).

        Returns (values at n, values at n / 2) on every rank, and with
        ``complement`` also the part of the values at n that the complement of V
        carries (the commuting covariance's share); one CG solve for each
        column that is not inside the span of V.
        """
        w = np.array(columns, dtype=np.float64, copy=True)
        if w.ndim == 1:
            w = w[:, None]
        if self.damping.scale == 0.0:  # translations are undamped: v carries none
            mean_free(self.comm, w, self.packing.n)
        t = self._dots(self.V, w)
        norms = np.sqrt(self._dots_diag(w))
        outside = np.sqrt(np.maximum(norms**2 - (t * t).sum(axis=0), 0.0))
        gw = self._dots(self.G, w)
        scale = self.B / self.mass
        h = self.half.n
        full, half, rest = np.empty(w.shape[1]), np.empty(w.shape[1]), np.empty(w.shape[1])
        sv_full, sv_half = self.full.S[self.full.n:, self.full.n:], self.half.S[h:, h:]
        for c in range(w.shape[1]):
            tc, gc = t[:, c], gw[:, c]
            if outside[c] <= IN_V * norms[c]:
                wgw = gc @ self.full.sg_inv @ gc  # w in span V: w^T Gamma^+ w = this
            else:
                self._x.setArray(w[:, c])
                self._solve(self._x, self._y)
                wgw = self.comm.allreduce(float(w[:, c] @ self._y.getArray(readonly=True)))
            rest[c] = scale * (wgw - gc @ self.full.sg_inv @ gc)
            full[c] = tc @ sv_full @ tc + rest[c]
            half[c] = (tc[:h] @ sv_half @ tc[:h]
                       + scale * (wgw - gc[:h] @ self.half.sg_inv @ gc[:h]))
        return (full, half, rest) if complement else (full, half)

    def _dots_diag(self, w):
        return np.array(self.comm.allreduce((w * w).sum(axis=0)))


def relative_change(full, half):
    """Largest |full - half| / |full| (0 for none)."""
    full, half = np.asarray(full, dtype=np.float64), np.asarray(half, dtype=np.float64)
    if not full.size:
        return 0.0
    return float(np.max(np.abs(full - half) / np.abs(full)))

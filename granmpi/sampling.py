"""Exact steady-state samples of the linear dynamics, without time steps.

``m u'' + Gamma u' + H u = F^R`` with ``<F^R(t) F^R(s)> = 2 B delta(t - s)`` is
linear with Gaussian noise, so its steady state is a Gaussian of zero mean.
When Gamma commutes with H (the 'stokes', 'normal' and 'mixed' models) the
stationary covariances are (``docs/sampling.md`` derives them)

    Sigma_uu = B Gamma^-1 H^+,   Sigma_vv = (B/m) Gamma^-1,   Sigma_uv = 0,

on the complement of the three translations where the model leaves them
undamped (normal); in the Stokes and mixed models the velocity covariance
includes the (damped) translations, while u has no restoring force along them
and is sampled on the complement (the centre of mass diffuses without bound).

Sampling uses the compatibility matrix A (M x 3N, ``H = k A^T A``): if z is a
standard normal vector of M entries, ``A^T z`` has covariance ``H / k``; with
``P z`` the mean-free projection of 3N standard normals, every covariance
above is reached with one or two CG solves and no square root of an operator:

- Stokes: ``v = sqrt(B/(m eta_s)) z``; ``u = sqrt(k B / eta_s) H^+ A^T z'``;
- normal (c = eta_n / k): ``v = sqrt(B k^2 / (m eta_n)) H^+ A^T z``;
  ``u = sqrt(B k / eta_n) H^+ P z'``;
- mixed (Gamma = eta_s I + eta_n A^T A = C^T C, C = [sqrt(eta_s) I; sqrt(eta_n) A]):
  ``v = sqrt(B/m) Gamma^-1 (sqrt(eta_s) z + sqrt(eta_n) A^T z'')`` and
  ``u = sqrt(B) H^+ Gamma^-1 y`` with ``y = sqrt(eta_s k) A^T z' + sqrt(c) H z'''``
  (covariance H Gamma); three solves.

The stressed Hessian K (prestress term included, ``assemble_hessian(packing,
stressed=True)``) commutes only with Stokes drag, and it has no factor like
``k A^T A`` (its per-contact blocks are indefinite): the Stokes u is then
``sqrt(B / eta_s) K^(-1/2) P z'`` on the complement of the translations, the
inverse square root applied, when the lowest modes of K are given
(``modes``), exactly on their span and by a Chebyshev series on
``[kappa_n, ||K||_inf]`` on the rest (:class:`InverseSqrtSeries`: products
with K only, no stored basis), and otherwise by Lanczos with full
reorthogonalisation (:func:`inverse_sqrt`; memory one vector per iteration,
for moderate N). The other models are refused with the stressed K.

u is computed only when an observable reads it (``need_u``); otherwise it is
zero and costs nothing.

The solves are PETSc CG: with H (singular, consistent right-hand sides, the
translation null space attached, GAMG), with Gamma (SPD) for 'mixed'. Random
numbers are keyed by (seed, 8 * sample + stream, global particle or contact
index) through :func:`granmpi.noise.normal_forces`, so samples do not depend
on the rank count.
"""

import math

import numpy as np
from petsc4py import PETSc

from .errors import ConvergenceError, InputError
from .noise import normal_forces
from .operators import Destroyable, cg_solver, compatibility_matrix
from .params import default

__all__ = ["ExactSampler", "COMMUTING_MODELS", "PREFIX", "inverse_sqrt", "mean_free",
           "InverseSqrtSeries", "chebyshev_inverse_sqrt", "rank_dots", "checked_solve"]

COMMUTING_MODELS = ("stokes", "normal", "mixed")
PREFIX = "granmpi_sampler_"
DEFLATE_EVERY = 8   # Chebyshev products between projections off V and the translations
SERIES_TOL = 1e-8   # largest relative error of the series for x^(-1/2) on its interval


def checked_solve(ksp, rhs, out, what, rtol, iterations):
    """out = the CG solution from zero (collective); a solve that fails raises a
    ConvergenceError naming ``what`` and the options prefix to tune; the iteration
    count is appended to ``iterations``."""
    out.set(0.0)
    ksp.solve(rhs, out)
    reason = ksp.getConvergedReason()
    if reason <= 0:
        raise ConvergenceError(
            f"the CG solve with {what} did not converge (reason {reason}, "
            f"{ksp.getIterationNumber()} iterations, rtol {rtol:g}); tune it with "
            f"-{ksp.getOptionsPrefix()}pc_type or a looser tolerance")
    iterations.append(ksp.getIterationNumber())


class ExactSampler(Destroyable):
    """Independent steady-state (u, v) of a commuting damping model (collective).

    ``H`` the unstressed Hessian of ``packing``, ``damping`` a Damping of a
    commuting model built on it. ``sample(index)`` fills ``self.u`` and
    ``self.v`` (PETSc Vecs in the H layout) with sample number ``index``.
    """

    OWNED = ("_series", "_hksp", "_gksp", "_gamma", "A", "u", "v", "_x", "_y", "_z")

    def __init__(self, packing, H, damping, B, seed, rtol=default("rtol"), need_u=True,
                 modes=None):
        if damping.model not in COMMUTING_MODELS:
            raise InputError(f"exact sampling needs Gamma to commute with H (models "
                             f"{', '.join(COMMUTING_MODELS)}); the {damping.model} model "
                             "does not: use granmpi md")
        if not (math.isfinite(B) and B >= 0):
            raise InputError(f"B must be non-negative and finite, got {B!r}")
        if not 0 < rtol < 1:
            raise InputError(f"the CG tolerance must lie in (0, 1), got {rtol!r}")
        self.stressed = bool(H.getAttr("granmpi_stressed"))
        if self.stressed and damping.model != "stokes":
            raise InputError(f"exact sampling with the stressed Hessian needs Gamma to commute "
                             f"with it: only the stokes model does, the {damping.model} model's "
                             "normal dashpots (eta_n/k) H do not; use granmpi md "
                             "--hessian-model stressed")
        self.packing, self.H, self.damping = packing, H, damping
        self.model, self.B, self.seed, self.rtol = damping.model, float(B), int(seed), rtol
        self.need_u = bool(need_u)
        self._series = None
        self.mass = packing.attrs["mass"]
        self.k = packing.attrs["spring_constant"]
        self.eta_s, self.c = damping.scale, damping.hessian_factor
        self.eta_n = self.c * self.k
        self.A = compatibility_matrix(packing)
        self.m_own = self.A.getOwnershipRange()
        self.u, self.v = H.createVecs()
        self.u.set(0.0)  # and so it stays when u is not asked for (need_u False)
        self._x, self._y = H.createVecs()
        self._z = self.A.createVecLeft()  # contacts
        self.iterations = []
        self._hksp = None if self.stressed else cg_solver(H, PREFIX + "hessian_", rtol)
        self._gamma = self._gksp = None
        if self.model == "mixed":
            self._gamma = H.duplicate(copy=True)
            self._gamma.scale(self.c)
            self._gamma.shift(self.eta_s)
            self._gksp = cg_solver(self._gamma, PREFIX + "damping_", rtol)
        n_own = len(packing.positions)
        self._gid = np.arange(packing.offset, packing.offset + n_own, dtype=np.int64)
        lo, hi = self.m_own
        self._cid = np.arange(lo, hi, dtype=np.int64)
        if modes is not None and self.stressed and self.need_u:
            kappa, vectors = modes
            self._kappa = np.asarray(kappa, dtype=np.float64)
            if len(self._kappa) < 1 or self._kappa[0] <= 0:
                raise InputError("the modes of K given to the Stokes sampler must have positive "
                                 "eigenvalues (the translations left out)")
            self._series = InverseSqrtSeries(
                packing.comm, H, np.ascontiguousarray(np.asarray(vectors, dtype=np.float64).T),
                float(self._kappa.max()), packing.n)

    # -- random vectors

    def _particles(self, index, stream, vec, project=False):
        z = normal_forces(self.seed, 8 * index + stream, self._gid)
        if project:  # remove the mean per component (translations)
            z -= self._mean(z)
        vec.setArray(z.ravel())

    def _mean(self, z):
        comm = self.packing.comm
        return np.array(comm.allreduce(z.sum(axis=0))) / self.packing.n

    def _contacts(self, index, stream):
        z = normal_forces(self.seed, 8 * index + stream, self._cid)[:, 0]
        self._z.setArray(np.ascontiguousarray(z))
        return self._z

    def _at_z(self, index, stream, out):
        """out = A^T z for M standard normals z (covariance H / k)."""
        self.A.multTranspose(self._contacts(index, stream), out)

    # -- solves

    def _solve(self, ksp, rhs, out, what):
        checked_solve(ksp, rhs, out, what, self.rtol, self.iterations)

    # -- one sample

    def sample(self, index):
        """Fill u and v with steady-state sample ``index`` (collective)."""
        B, m, k = self.B, self.mass, self.k
        x, y, u, v = self._x, self._y, self.u, self.v
        if self.model == "stokes" and self.stressed:
            self._particles(index, 0, v)
            v.scale(math.sqrt(B / (m * self.eta_s)))
            if self.need_u:
                self._particles(index, 1, x, project=True)
                self._stressed_u(x, u)
                u.scale(math.sqrt(B / self.eta_s))
        elif self.model == "stokes":
            self._particles(index, 0, v)
            v.scale(math.sqrt(B / (m * self.eta_s)))
            if self.need_u:
                self._at_z(index, 1, x)
                self._solve(self._hksp, x, u, "H")
                u.scale(math.sqrt(k * B / self.eta_s))
        elif self.model == "normal":
            self._at_z(index, 0, x)
            self._solve(self._hksp, x, v, "H")
            v.scale(math.sqrt(B * k * k / (m * self.eta_n)))
            if self.need_u:
                self._particles(index, 1, x, project=True)
                self._solve(self._hksp, x, u, "H")
                u.scale(math.sqrt(B * k / self.eta_n))
        else:  # mixed
            self._particles(index, 0, x)
            self._at_z(index, 1, y)
            x.scale(math.sqrt(self.eta_s))
            x.axpy(math.sqrt(self.eta_n), y)
            self._solve(self._gksp, x, v, "Gamma")
            v.scale(math.sqrt(B / m))
            if not self.need_u:
                return
            self._at_z(index, 2, x)
            x.scale(math.sqrt(self.eta_s * k))
            self._particles(index, 3, y)
            y.scale(math.sqrt(self.c))
            self.H.multAdd(y, x, x)  # x += sqrt(c) H z: covariance of x is H Gamma
            self._solve(self._gksp, x, y, "Gamma")
            self._solve(self._hksp, y, u, "H")
            u.scale(math.sqrt(B))



    def _stressed_u(self, x, u):
        """u = K^(-1/2) x on the complement of the translations (x mean-free)."""
        if self._series is None:
            self.iterations.append(inverse_sqrt(self.H, x, u, self.rtol))
            return
        series = self._series
        z = x.getArray(readonly=True).copy()
        exact = series.V @ (rank_dots(series.comm, series.V, z) / np.sqrt(self._kappa))
        u.setArray(series(z) + exact)
        self.iterations.append(series.products)


def rank_dots(comm, a, x):
    """a^T x summed over every rank's rows (a: this rank's columns, x: a vector or columns;
    collective)."""
    local = a.T @ x
    out = np.empty_like(local)
    comm.Allreduce(local, out)
    return out


def mean_free(comm, a, n_total):
    """a (3 n_own,) or its columns (3 n_own, c) less the mean per component over all
    ranks (in place): the part along the uniform translations removed."""
    rows = a.reshape(-1, 3, *a.shape[1:])
    rows -= np.array(comm.allreduce(rows.sum(axis=0))) / n_total


def inverse_sqrt(K, rhs, out, rtol=1e-10, max_it=None, constraints=None):
    """out = K^(-1/2) rhs on the complement of the translations, by Lanczos (collective).

    ``K`` symmetric, positive definite on that complement; ``rhs`` is made
    mean-free first. ``constraints`` (this rank's rows, 3 n_own x c,
    orthonormal, orthogonal to the translations): eigenvectors of K whose
    span is left out too (rhs projected off it, every Lanczos vector kept
    orthogonal to it), so out is K^(-1/2) on what remains. Full
    reorthogonalisation (twice, classical Gram-Schmidt) against the Lanczos
    vectors and the translations; stops when two
    approximations five iterations apart differ by less than ``rtol`` of the
    result. Returns the number of iterations; ConvergenceError after
    ``max_it`` (default 3N).
    """
    comm = K.getComm().tompi4py()
    n_total = K.getSize()[0] // 3
    max_it = max_it or K.getSize()[0]
    def dot(x, y):
        return comm.allreduce(float(x @ y))

    def deflate(x):
        mean_free(comm, x, n_total)
        if constraints is not None:
            x -= constraints @ rank_dots(comm, constraints, x)

    b = rhs.getArray(readonly=True).copy()
    deflate(b)
    beta0 = math.sqrt(dot(b, b))
    if beta0 == 0.0:
        out.set(0.0)
        return 0
    x_in, y_out = K.createVecs()
    basis = [b / beta0]
    alphas, betas = [], []
    previous, result = None, None
    try:
        for it in range(1, max_it + 1):
            x_in.setArray(basis[-1])
            K.mult(x_in, y_out)
            w = y_out.getArray(readonly=True).copy()
            alphas.append(dot(w, basis[-1]))
            q = np.array(basis)
            for _ in range(2):
                local = q @ w
                coef = np.empty_like(local)
                comm.Allreduce(local, coef)
                w -= coef @ q
                deflate(w)
            beta = math.sqrt(dot(w, w))
            done = beta <= 1e-14 * abs(alphas[0]) or it == max_it
            if it % 5 == 0 or done:
                t = np.diag(alphas) + np.diag(betas, 1) + np.diag(betas, -1)
                lam, vec = np.linalg.eigh(t)
                if lam.min() <= 0:
                    raise ConvergenceError("inverse_sqrt: K is not positive definite on the "
                                           "complement of the translations")
                coef = beta0 * vec @ (vec[0] / np.sqrt(lam))
                result = coef @ q
                if previous is not None:
                    change = math.sqrt(dot(result - previous, result - previous))
                    if change <= rtol * math.sqrt(dot(result, result)):
                        break
                previous = result
                if done and beta <= 1e-14 * abs(alphas[0]):
                    break
                if done:
                    raise ConvergenceError(f"inverse_sqrt: Lanczos did not converge to {rtol:g} "
                                           f"in {max_it} iterations")
            betas.append(beta)
            basis.append(w / beta)
    finally:
        x_in.destroy()
        y_out.destroy()
    out.setArray(result)
    return it


class InverseSqrtSeries(Destroyable):
    """K^(-1/2) on the complement of span V and the translations, by a Chebyshev series.

    ``V`` (3 n_own x n, this rank's rows) holds orthonormal eigenvectors of the
    symmetric K, orthogonal to the translations, ``lower`` their largest
    eigenvalue: the rest of K's spectrum lies in ``[lower, ||K||_inf]``
    (Gershgorin bounds it above), where the series of x^(-1/2) is good to
    ``tol`` (relative). Products with K only; the iterate is projected off V
    and the translations every ``DEFLATE_EVERY`` products, where the series
    grows. ``self(y)`` returns K_Q^(-1/2) of y's part outside V (a new array;
    y is deflated in place); ``products`` is the series' length. Collective.
    """

    OWNED = ("_x", "_y")

    def __init__(self, comm, K, V, lower, n_total, tol=SERIES_TOL):
        self.comm, self.K, self.V, self.n_total = comm, K, V, n_total
        self.lower, self.tol = float(lower), tol
        self._coef = self._ends = None
        self._x, self._y = K.createVecRight(), K.createVecLeft()
        self.products = 0

    def deflate(self, x):
        """x less its translations and its part in span V (in place)."""
        mean_free(self.comm, x, self.n_total)
        x -= self.V @ rank_dots(self.comm, self.V, x)
        return x

    def _coefficients(self):
        if self._coef is None:
            upper = self.K.norm(PETSc.NormType.INFINITY)  # bounds the spectrum (Gershgorin)
            self._coef = chebyshev_inverse_sqrt(self.lower, upper, self.tol)
            self._ends = (self.lower, upper)
            self.products = len(self._coef) - 1
        return self._coef, self._ends

    def __call__(self, y):
        coef, (lower, upper) = self._coefficients()
        mid, half = 0.5 * (upper + lower), 0.5 * (upper - lower)
        x_in, y_out = self._x, self._y

        def scaled(t):  # (K - mid) t / half
            x_in.setArray(t)
            self.K.mult(x_in, y_out)
            return (y_out.getArray(readonly=True) - mid * t) / half

        prev = self.deflate(y)
        cur = scaled(prev)
        out = coef[0] * prev + coef[1] * cur
        for k in range(2, len(coef)):
            prev, cur = cur, 2.0 * scaled(cur) - prev
            if k % DEFLATE_EVERY == 0:
                self.deflate(cur)
                self.deflate(prev)
            out += coef[k] * cur
        return self.deflate(out)


def chebyshev_inverse_sqrt(lower, upper, tol):
    """Chebyshev coefficients of x^(-1/2) on [lower, upper], the lowest degree whose largest
    relative error on a fine grid of the interval is below ``tol``."""
    if not 0 < lower < upper:
        raise InputError(f"the interval of K^(-1/2) must satisfy 0 < {lower:g} < {upper:g}")
    cheb = np.polynomial.chebyshev
    def f(t):
        return (0.5 * (upper + lower) + 0.5 * (upper - lower) * t) ** -0.5
    grid = np.cos(np.linspace(0.0, np.pi, 4001))
    degree = 8
    while True:
        coef = cheb.chebinterpolate(f, degree)
        if np.max(np.abs(cheb.chebval(grid, coef) / f(grid) - 1)) < tol:
            return coef
        if degree > 100_000:
            raise ConvergenceError(f"x^(-1/2) on [{lower:g}, {upper:g}] needs a Chebyshev "
                                   "series of more than 100000 terms")
        degree = int(degree * 1.25) + 1

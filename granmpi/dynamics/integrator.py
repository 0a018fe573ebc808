"""The linearised noisy dynamics ``m u'' + Gamma u' + H u = F^R``, integrated with DPD-VV.

u and v are PETSc Vecs laid out like the Hessian H (rows 3*[offset, offset +
n_own) on each rank), Gamma is a :class:`~granmpi.operators.Damping`, the
masses are equal (m). Collective throughout: every rank calls every method in
the same order.

DPD-VV (Besold et al., PRE 62, R7611, 2000), exactly as in the paper notes;
step n -> n + 1 with h = dt / (2 m):

1. v += h (F^C + F^D + F^R)
2. u += dt v
3. F^C = -H u; draw the new F^R (random step index n + 1); F^D = -Gamma v
4. v += h (F^C + F^D + F^R)
5. F^D = -Gamma v (used in the first half-kick of the next step)

The random force drawn with step index j is used in the second half-kick of
step j - 1 -> j and the first half-kick of step j -> j + 1; the one with index 0
is drawn at construction (or restore). On each component it is
``sqrt(2 B / dt)`` times ``noise.normal_forces(seed, j, gid)`` (rank-independent).

Random-force mean. Where Gamma leaves the three translations undamped
(Damping.scale == 0: 'normal' and 'tangential'), the centre of mass would
random-walk without bound. By default (``remove_mean_force=None``) the
per-component mean over all particles of the normal numbers is subtracted at
every draw in those models (equal masses, so the net force vanishes) and the
total momentum is required to be zero at start (``restore`` refuses
otherwise): the centre of mass then stays at rest, to rounding. The mean is a
floating-point sum per rank (numpy's pairwise summation) and an Allreduce: the
same on every rank and on every run with the same rank count (so a resumed
run continues bitwise), different between rank counts only by rounding,
about 1e-16 of the random force. (An exactly rounded fixed-point sum would
make it rank-independent too, at a cost, a fraction of a product with H per
step, more than the rounding it removes is worth.) ``remove_mean_force=True``
does the same in 'stokes' and 'mixed'; ``remove_mean_force=False`` keeps the
raw noise: in an undamped model the total momentum then performs a random walk
(the centre-of-mass kinetic energy grows linearly in time, the position as
t^(3/2)), which is the model taken literally; it is there to show that the
removal matters.

Least work per step. The Vec of the random force holds -F^R, and the only
force kept is ``d = H u + Gamma v - F^R`` (in 'stokes' and 'mixed' without its
``eta_s v`` part, which goes into the kick), formed by one MatMultAdd with -F^R
as the added vector; a half-kick is then one ``v = (1 - h eta_s) v - h d``
(``axpby``; ``axpy`` where eta_s = 0). Products with H (or the tangential
dashpot matrix) per step:

- 'stokes' (Gamma = eta_s I): d = H u - F^R at step 3, reused at step 5
  (where eta_s v_{n+1} enters the next first half-kick directly): **1**;
- 'normal' (Gamma = (eta_n/k) H): d = H (u + (eta_n/k) v) - F^R at step 3
  (with the half-step v) and again at step 5 (with the new v): **2** (3
  unfused);
- 'mixed': as 'normal', with eta_s v in the kicks: **2**;
- 'tangential' (Gamma a separate matrix G): q = H u - F^R at step 3, G v at
  steps 3 and 5: **3** (1 with H, 2 with G). Step 5 cannot be merged into the
  next step: its G v_n feeds the first half-kick, which the next G v must
  follow.

MatMultAdd rather than MatMult: it saves the vector pass that would add -F^R
(and with this PETSc it is the faster of the two: ``docs/benchmarks/md.md``).
``Integrator.products_per_step`` holds the number. Step 5 and ``restore``
compute the forces by the same operations, so a restored run continues
bitwise.

Stability. For one mode of stiffness lambda and damping gamma (a mode of both
H and Gamma), with ``P = lambda dt^2 / (2 m)`` and ``Q = gamma dt / (2 m)``,
one DPD-VV step maps (u, v) by the 2 x 2 amplification matrix

    M = [[1 - P,                dt (1 - Q)          ],
         [-(P/dt) (2 - Q - P),  (1 - Q)^2 - P (1 - Q)]]

with det M = (1 - Q)^2 and tr M = 1 + (1 - Q)^2 - P (2 - Q). Its spectral
radius is at most 1 (Jury conditions |det| <= 1, |tr| <= 1 + det) if and only if

    Q <= 2   and   P (2 - Q) <= 2 (1 + (1 - Q)^2)          (*)

(undamped, Q = 0: dt <= 2 / omega, the velocity-Verlet limit). Damping in
the explicit half-kicks moves the limit: at P = 2 the left side exceeds the
right by 2 Q (1 - Q), so a weakly damped mode (Q < 1 there) turns unstable
below 2 / omega, while a strongly damped one stays stable beyond it until
Q = 2. :func:`mode_stable` tests (*), :func:`mode_stability_limit` gives the
first dt where it fails. For an operator, :func:`stability_limit`
takes lambda_max of H (Krylov-Schur, SLEPc, plus the residual norm, an upper
bound) and assumes every lambda in [0, lambda_max] may occur, with
gamma = eta_s + (eta_n/k) lambda ('stokes', 'normal', 'mixed': Gamma commutes
with H, so the modes are shared). In the normal model condition (*) is not
monotone in lambda (an unstable band can open below lambda_max), so
:func:`limit_from_spectrum` finds the first dt where the maximum of (*) over
the whole interval crosses zero: at the end lambda_max, or where the band
opens (a double root in lambda), from the roots of polynomials in dt. For
'tangential' Gamma does not commute with H and no per-mode result exists; the
limit used is the worst single mode over lambda in [0, lambda_max(H)] and
gamma in [eta_s, eta_s + gamma_max(G)]: an estimate (the tests check it
against the spectral radius of the full 6N x 6N map), not a proof.
The :class:`Integrator` refuses a dt above the limit.
"""

import math

import numpy as np
from mpi4py import MPI
from numpy.polynomial import Polynomial

from ..errors import ConvergenceError, InputError, check_integer, check_number
from ..log import Progress
from ..noise import normal_forces
from ..operators import Destroyable
from ..parallel import row_means

__all__ = ["Integrator", "stability_limit", "limit_from_spectrum", "mode_stable",
           "mode_stability_limit", "largest_eigenvalue"]

def _all(comm, ok):
    """True on every rank if ``ok`` is true on every rank (collective)."""
    return bool(comm.allreduce(int(bool(ok)), op=MPI.MIN))


# ---------------------------------------------------------------- stability

def mode_stable(lam, gamma, mass, dt):
    """Whether DPD-VV is stable (spectral radius <= 1) for one mode: condition (*)."""
    p = lam * dt * dt / (2.0 * mass)
    q = gamma * dt / (2.0 * mass)
    return bool(q <= 2.0 and p * (2.0 - q) <= 2.0 * (1.0 + (1.0 - q) ** 2))


def _real_positive_roots(poly):
    """Positive real roots of a Polynomial, polished by Newton steps."""
    coef = poly.trim().coef
    nonzero = np.flatnonzero(coef)
    if len(nonzero) < 2:  # a constant times a power of tau: no positive root
        return []
    poly = Polynomial(coef[nonzero[0]:])  # divided by tau^k: the roots at 0 are not wanted
    out = []
    deriv = poly.deriv()
    for root in poly.roots():
        if abs(root.imag) > 1e-6 * max(1.0, abs(root)) or root.real <= 1e-12:
            continue
        x = root.real
        for _ in range(3):
            d = deriv(x)
            if d == 0:
                break
            x -= poly(x) / d
        if x > 1e-12:
            out.append(x)
    return out


def _first_failure(a, b, c, tau_c1):
    """First tau > 0 where max over xi in [0, 1] of a xi^2 + b xi + c exceeds 0, or tau_c1.

    a, b, c are Polynomials in tau, negative-valued at tau -> 0+.
    """
    candidates = [tau_c1]
    for edge in (a + b + c, c):  # xi = 1, xi = 0
        candidates += _real_positive_roots(edge)
    for tau in _real_positive_roots(b * b - 4.0 * a * c):  # a double root inside
        at, bt = a(tau), b(tau)
        if at < 0 and 0.0 <= -bt / (2.0 * at) <= 1.0:
            candidates.append(tau)
    return min(candidates)


def limit_from_spectrum(mass, lam_max, scale=0.0, hessian_factor=0.0, gamma_max=None):
    """Largest stable DPD-VV dt for every mode lambda in [0, lam_max].

    Commuting damping (``gamma_max`` None): gamma = scale + hessian_factor * lambda.
    Otherwise (a separate damping matrix with largest eigenvalue ``gamma_max``):
    every pair lambda in [0, lam_max], gamma in [scale, scale + gamma_max].
    Returns ``inf`` when nothing limits dt.
    """
    mass = check_number("mass", mass)
    lam_max = check_number("lam_max", lam_max, positive=False)
    scale = check_number("scale", scale, positive=False)
    hessian_factor = check_number("hessian_factor", hessian_factor, positive=False)
    if gamma_max is not None:
        gamma_max = check_number("gamma_max", gamma_max, positive=False)
        if hessian_factor:
            raise ValueError("give hessian_factor or gamma_max, not both")
    top = scale + (hessian_factor * lam_max if gamma_max is None else gamma_max)
    if lam_max == 0.0:
        return 4.0 * mass / top if top > 0 else math.inf
    omega = math.sqrt(lam_max / mass)
    z0 = scale / (2.0 * mass * omega)  # damping ratios, tau = omega dt
    tau = Polynomial([0.0, 1.0])
    e = 1.0 - z0 * tau  # 1 - Q at the lowest gamma
    if gamma_max is None:  # xi = lambda / lam_max, P = xi tau^2 / 2, Q = (z0 + z1 xi) tau
        z1 = hessian_factor * lam_max / (2.0 * mass * omega)
        a = -z1 * tau**2 * (tau / 2.0 + 2.0 * z1)
        b = tau**2 * (1.0 + e) / 2.0 + 4.0 * z1 * e * tau
        c = -2.0 - 2.0 * e * e
        zt = z0 + z1
    else:  # lambda = lam_max is the worst; xi = (gamma - scale) / gamma_max
        zg = gamma_max / (2.0 * mass * omega)
        a = -2.0 * zg * zg * tau**2
        b = -zg * tau**3 / 2.0 + 4.0 * zg * e * tau
        c = tau**2 * (1.0 + e) / 2.0 - 2.0 - 2.0 * e * e
        zt = z0 + zg
    c = c if isinstance(c, Polynomial) else Polynomial([c])
    tau_c1 = 2.0 / zt if zt > 0 else math.inf  # Q <= 2 at the top gamma
    return _first_failure(a, b, c, tau_c1) / omega


def mode_stability_limit(lam, gamma, mass):
    """The first dt at which one mode (stiffness lam, damping gamma) is unstable."""
    return limit_from_spectrum(mass, lam, scale=gamma)


def largest_eigenvalue(mat, prefix="granmpi_stability_"):
    """An upper bound of the largest eigenvalue of a symmetric Mat (collective).

    Krylov-Schur (SLEPc, LARGEST_REAL, tolerance 1e-10, options under
    ``prefix``); returns the Ritz value plus the residual norm of its unit
    eigenvector, so the bound holds even if the solver stopped early.
    """
    from slepc4py import SLEPc

    comm = mat.getComm()
    eps = SLEPc.EPS().create(comm)
    x, y = mat.createVecs()
    try:
        eps.setOperators(mat)
        eps.setProblemType(SLEPc.EPS.ProblemType.HEP)
        eps.setOptionsPrefix(prefix)
        eps.setType(SLEPc.EPS.Type.KRYLOVSCHUR)
        eps.setWhichEigenpairs(SLEPc.EPS.Which.LARGEST_REAL)
        eps.setDimensions(1)
        eps.setTolerances(1e-10, 10_000)
        eps.setFromOptions()
        eps.solve()
        if eps.getConverged() < 1:
            raise ConvergenceError(
                f"the largest eigenvalue did not converge in {eps.getIterationNumber()} "
                f"iterations; raise -{prefix}eps_max_it")
        theta = eps.getEigenpair(0, x).real
        x.normalize()
        mat.mult(x, y)
        y.axpy(-theta, x)
        return theta + y.norm()
    finally:
        y.destroy()
        x.destroy()
        eps.destroy()


def stability_limit(H, damping, mass):
    """Largest stable DPD-VV dt for ``m u'' + Gamma u' + H u`` (collective; see module doc)."""
    lam = max(largest_eigenvalue(H, "granmpi_stability_hessian_"), 0.0)
    if damping.matrix is None:
        return limit_from_spectrum(mass, lam, damping.scale, damping.hessian_factor)
    gamma = max(largest_eigenvalue(damping.matrix, "granmpi_stability_damping_"), 0.0)
    return limit_from_spectrum(mass, lam, damping.scale, gamma_max=gamma)


# ---------------------------------------------------------------- integrator

class Integrator(Destroyable):
    """DPD-VV for ``m u'' + Gamma u' + H u = F^R`` from u = v = 0 at step 0 (collective).

    ``H``: the Hessian (its rows 3*[gid_offset, gid_offset + n_own) on this
    rank); ``damping``: a Damping built with the same H; ``mass``, ``dt``, ``B``
    (noise strength, ``<F^R(t) F^R(s)> = 2 B delta(t - s)``), ``seed`` (0 <=
    seed < 2**64); ``remove_mean_force``: see the module doc (None: remove
    where the translations are undamped). ``limit``: the stability limit if
    already known for these H, damping and mass (else computed here).

    ``u``, ``v`` are for reading (observables, output): change them only
    through :meth:`restore`, which also recomputes the forces. H and damping
    stay the caller's; :meth:`destroy` (or ``with``) frees the Vecs made here.
    """

    # the Vecs made here: -F^R, -(F^C + F^D + F^R), a work vector, H u - F^R (matrix path)
    OWNED = ("u", "v", "_neg_random", "_neg_force", "_work", "_neg_elastic_random")

    def __init__(self, H, damping, mass, dt, B, seed, gid_offset, n_own,
                 remove_mean_force=None, *, limit=None):
        self.comm = H.getComm().tompi4py()
        self.mass = check_number("mass", mass)
        self.dt = check_number("dt", dt)
        self.B = check_number("B", B, positive=False)
        self.seed = check_integer("seed", seed, 0, 2**64)
        self.gid_offset = check_integer("gid_offset", gid_offset, 0, 2**63)
        self.n_own = check_integer("n_own", n_own, 0, 2**63)
        lo, hi = H.getOwnershipRange()
        if not _all(self.comm, lo == 3 * self.gid_offset and hi - lo == 3 * self.n_own):
            raise InputError(
                "gid_offset and n_own must describe the rows of H on every rank "
                "(rows 3*gid_offset .. 3*(gid_offset + n_own)); they do not on some rank")
        if damping.hessian_factor and H.getAttr("granmpi_stressed"):
            raise InputError(f"the {damping.model} damping model needs the unstressed Hessian")
        self.n_total = H.getSize()[0] // 3
        if remove_mean_force is None:
            remove_mean_force = damping.scale == 0.0
        self.remove_mean_force = bool(remove_mean_force)
        self.limit = (stability_limit(H, damping, self.mass) if limit is None
                      else check_number("limit", limit, allow_inf=True))
        if self.dt > self.limit:
            raise InputError(
                f"dt = {self.dt:.6g} is above the stability limit {self.limit:.6g} of DPD-VV "
                f"for this Hessian, the {damping.model} damping and mass {self.mass:g}: "
                f"use dt <= {self.limit!r}")
        self.H, self.damping = H, damping
        self._h = self.dt / (2.0 * self.mass)
        self._amplitude = math.sqrt(2.0 * self.B / self.dt)
        self._gid = np.arange(self.gid_offset, self.gid_offset + self.n_own, dtype=np.int64)
        if damping.matrix is not None:
            self._path, self.products_per_step = "matrix", 3
        elif damping.hessian_factor:
            self._path, self.products_per_step = "fused", 2
        else:
            self._path, self.products_per_step = "scalar", 1
        # the kick v = keep v - h d: eta_s v is not in d, except on the matrix path
        self._keep = 1.0 if self._path == "matrix" else 1.0 - self._h * damping.scale
        self.u, self.v = H.createVecs()
        self._neg_random, self._neg_force, self._work = (self.u.duplicate() for _ in range(3))
        self._neg_elastic_random = self.u.duplicate() if self._path == "matrix" else None
        self.u.set(0.0)
        self.v.set(0.0)
        self.step_count = 0
        self._draw(0)
        self._forces(new_u=True)

    # -- the steps

    def _draw(self, step):
        """-F^R of random step index ``step`` into self._neg_random."""
        z = normal_forces(self.seed, step, self._gid)
        if self.remove_mean_force:
            mean = row_means(self.comm, z, self.n_total)
            for a in range(3):  # per column: broadcasting a (3,) row over (n, 3) is slower
                z[:, a] -= mean[a]
        with self._neg_random as out:  # written in place; the context marks the Vec changed
            np.multiply(z.reshape(-1), -self._amplitude, out=out)

    def _forces(self, new_u):
        """d = H u + Gamma v - F^R, less eta_s v off the matrix path (``new_u``: u changed)."""
        u, v, d, w = self.u, self.v, self._neg_force, self._work
        if self._path == "fused":
            w.waxpy(self.damping.hessian_factor, v, u)  # w = u + (eta_n/k) v
            self.H.multAdd(w, self._neg_random, d)
        elif self._path == "scalar":
            if new_u:
                self.H.multAdd(u, self._neg_random, d)
        else:
            if new_u:
                self.H.multAdd(u, self._neg_random, self._neg_elastic_random)
            self.damping.mult(self.H, v, w)
            d.waxpy(1.0, w, self._neg_elastic_random)

    def _kick(self):
        if self._keep == 1.0:
            self.v.axpy(-self._h, self._neg_force)  # v += h (F^R - H u - Gamma v)
        else:
            self.v.axpby(-self._h, self._keep, self._neg_force)

    def step(self):
        """One DPD-VV step (collective)."""
        if self.step_count + 1 >= 2**63:
            raise InputError("the step counter would pass 2**63")
        self._kick()                        # 1
        self.u.axpy(self.dt, self.v)        # 2
        self.step_count += 1
        self._draw(self.step_count)         # 3
        self._forces(new_u=True)
        self._kick()                        # 4
        self._forces(new_u=False)           # 5

    def run(self, n_steps, callback=None, logger=None):
        """``n_steps`` steps; ``callback(step, u, v)`` after each (collective).

        With a ``logger``, progress lines with rate and time left.
        """
        n_steps = check_integer("n_steps", n_steps, 0, 2**63)
        progress = Progress(logger, "DPD-VV steps", total=n_steps) if logger else None
        for i in range(n_steps):
            self.step()
            if callback is not None:
                callback(self.step_count, self.u, self.v)
            if progress is not None:
                progress.update(i + 1)

    # -- checkpoints

    def _damping_force(self):
        """F^D = -Gamma v as a new array (this rank's rows)."""
        self.damping.mult(self.H, self.v, self._work)
        return -self._work.getArray()

    def state(self):
        """This rank's rows: dict(u, v, f_d, f_r, step), numpy copies (collective).

        ``f_d`` is ``-Gamma v`` (in the fused models the integrator never holds
        it alone; computing it costs one product here).
        """
        return dict(u=self.u.getArray().copy(), v=self.v.getArray().copy(),
                    f_d=self._damping_force(), f_r=self.random_force(),
                    step=self.step_count)

    def random_force(self):
        """A copy of this rank's current random force F^R (for checkpoints)."""
        return -self._neg_random.getArray()  # a new array

    def restore(self, state):
        """Continue from ``state`` (a mapping like :meth:`state` returns; collective).

        Needs ``u``, ``v`` and ``step``; ``f_r`` is drawn for ``step`` when
        absent, ``f_d`` is checked against ``-Gamma v`` when present. The
        forces are recomputed as step 5 computes them, so a run continues
        bitwise. Raises InputError on every rank for wrong sizes, a total
        momentum (or net random force) that is not zero while the mean
        random force is removed, or an ``f_d`` of another damping.
        """
        size = 3 * self.n_own
        arrays = {}
        ok = True
        for key in ("u", "v", "f_r", "f_d"):
            value = state.get(key)
            if value is None:
                ok &= key in ("f_r", "f_d")
                continue
            value = np.asarray(value, dtype=np.float64).ravel()
            ok &= len(value) == size and bool(np.all(np.isfinite(value)))
            arrays[key] = value
        keys = (tuple(sorted(arrays)), state.get("step"))
        if not _all(self.comm, ok) or len(set(map(repr, self.comm.allgather(keys)))) != 1:
            raise InputError(f"a state needs finite u and v (and optional f_r, f_d) of 3 n_own "
                             f"= {size} entries on this rank, with the same step and keys on "
                             "every rank; not so")
        step = check_integer("step", state.get("step"), 0, 2**63)
        if self.remove_mean_force:
            for key, what in (("v", "total momentum"), ("f_r", "net random force")):
                if key in arrays and not self._sums_vanish(arrays[key]):
                    raise InputError(
                        f"the {what} of the state is not zero, but the mean random force is "
                        f"removed (remove_mean_force=True): subtract the mean of {key} per "
                        "component first, or use remove_mean_force=False")
        self.u.setArray(arrays["u"])
        self.v.setArray(arrays["v"])
        self.step_count = step
        if "f_r" in arrays:
            self._neg_random.setArray(-arrays["f_r"])
        else:
            self._draw(step)
        self._forces(new_u=True)
        if "f_d" in arrays:
            f_d = self._damping_force()
            scale = self.comm.allreduce(float(np.abs(f_d).max(initial=0.0)), op=MPI.MAX)
            diff = self.comm.allreduce(float(np.abs(f_d - arrays["f_d"]).max(initial=0.0)),
                                       op=MPI.MAX)
            if diff > 1e-9 * scale:
                raise InputError(
                    f"f_d of the state differs from -Gamma v by {diff:.3g} (largest "
                    f"|F^D| {scale:.3g}): the state was made with another damping or Hessian")

    def _sums_vanish(self, values):
        """Whether every component's global sum is zero, to rounding (collective)."""
        rows = values.reshape(-1, 3)
        local = np.concatenate([rows.sum(axis=0), np.abs(rows).sum(axis=0)])
        total = np.empty_like(local)
        self.comm.Allreduce(local, total, op=MPI.SUM)
        return bool(np.all(np.abs(total[:3]) <= 1e-9 * total[3:]))

    # -- lifetime


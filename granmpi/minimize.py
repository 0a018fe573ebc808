"""FIRE energy minimisation of a distributed harmonic-sphere packing.

FIRE 2.0 (Guenole et al., Comput. Mater. Sci. 175, 109584, 2020) with the
semi-implicit Euler step and the half-step correction on uphill moves. Each
rank moves its own particles; ghosts are refreshed every step through a
:class:`~granmpi.decomposition.Halo` and the pair list is rebuilt when some
particle has moved more than half the skin. Every global quantity comes from
:func:`~granmpi.parallel.exact_sum` or an exact maximum, so the trajectory, and
the minimum it reaches, are the same on any number of ranks.
"""

from dataclasses import dataclass

import numpy as np

from . import kernels
from .contacts import PairList
from .decomposition import Halo, wrap
from .errors import ConvergenceError
from .log import Estimate, Progress
from .parallel import exact_sum, global_max
from .params import default
import time

__all__ = ["FireParameters", "FireResult", "fire", "LocalForces", "expected_iterations"]

# FIRE iterations from random positions to the default ftol (1e-13) grow about as N^(1/3): measured
# 4000 to 6461 at N = 8000, 8273 at 64000 (docs/benchmarks/packing.md), 19934 at 512000
# (packing-512000.md); 250 N^(1/3) gives 5000, 10000 and 20000
ITERATIONS_PER_CUBE_ROOT = 250.0
TIMED = (100, 300)  # the iterations whose mean cost the estimate uses (past the early rebuilds)
# the later iterations rebuild the pair list less often: the whole minimisation's mean cost
# per iteration was 0.57, 0.57 and 0.54 of that of iterations TIMED at N = 2000, 8000, 16000
LATER_FRACTION = 0.55
# steps after a failed check of converged forces at the stored positions before the next
# (each check is a rebuild, which costs several steps)
RECHECK_AFTER = 10


def expected_iterations(n):
    """The FIRE iteration count a packing of ``n`` spheres from random positions expects."""
    return int(round(ITERATIONS_PER_CUBE_ROOT * float(n) ** (1.0 / 3.0)))


@dataclass(frozen=True)
class FireParameters:
    """FIRE settings, in units of sigma, m and k."""

    dt_start: float = 0.05
    dt_max: float = 0.5
    dt_min: float = 0.002
    n_delay: int = 5
    f_inc: float = 1.1
    f_dec: float = 0.5
    alpha_start: float = 0.1
    f_alpha: float = 0.99
    skin: float = 0.3


@dataclass
class FireResult:
    x: np.ndarray
    iterations: int
    max_force: float
    rebuilds: int
    seconds: float


class LocalForces:
    """Forces on a rank's particles, with ghosts and a Verlet list kept current.

    Positions are held as the build positions ``x_built`` (wrapped, fixed until
    the next rebuild) plus a displacement ``u``: :meth:`__call__` takes ``u`` and the
    pair list is anchored at the build (:meth:`~granmpi.contacts.PairList.anchor`).
    In a box of side 71 sigma (N = 512000 at phi = 0.74) doubles are 1.4e-14 sigma
    apart, and rounding every position to them alone leaves forces of up to about
    6e-14 k sigma, the size of the default force tolerance; ``u`` (below the skin)
    is resolved to about 1e-17 sigma, so FIRE's last steps are not lost to it.

    The skin adapts between ``skin`` and ``max_skin``: while particles move
    fast (early in a minimisation from random positions) rebuilds would come
    every few steps, so the skin grows; when rebuilds become rare it shrinks
    again, so fewer idle pairs are carried. Extra pairs add exact zeros to the
    forces, and the decision uses only global maxima, so forces stay bitwise
    independent of the rank count.
    """

    GROW_BELOW, SHRINK_ABOVE, FACTOR = 12, 60, 1.25

    def __init__(self, comm, gid, x, box, sigma, k, skin, max_skin=None):
        self.comm, self.gid, self.box = comm, gid, box
        self.sigma, self.k, self.min_skin = sigma, k, skin
        room = 0.5 * float(np.min(box)) - sigma - 1e-9  # minimum image needs cutoff < L/2
        self.max_skin = max(skin, min(max_skin if max_skin else 2.0 * skin, room))
        self.skin = skin
        self.rebuilds, self.steps_since = 0, 0
        self.rebuild(x)

    def rebuild(self, x):
        """Wrap positions, find ghosts, build the pair list; returns wrapped x.

        ``x`` is rounded to doubles here: the new ``x_built``, from which ``u`` is 0.
        """
        if self.rebuilds:
            if self.steps_since < self.GROW_BELOW:
                self.skin = min(self.skin * self.FACTOR, self.max_skin)
            elif self.steps_since > self.SHRINK_ABOVE:
                self.skin = max(self.skin / self.FACTOR, self.min_skin)
        x = wrap(x, self.box)
        cutoff = self.sigma + self.skin
        self.halo = Halo(self.comm, x, self.box, cutoff)
        ghost_gid = self.halo.exchange(self.gid)
        xl = np.concatenate([x, self.halo.exchange(x)])
        self.pairs = PairList(xl, np.concatenate([self.gid, ghost_gid]), len(x), self.box, cutoff)
        self.pairs.anchor(xl)
        self.u_local = np.zeros_like(xl)
        self.x_built = x
        self.rebuilds += 1
        self.steps_since = 0
        return x

    def local_displacements(self, u):
        """Own plus ghost displacements from the build, for the current pair list."""
        self.u_local[: len(u)] = u
        self.halo.exchange(u, out=self.u_local[len(u):])
        return self.u_local

    def positions(self, u):
        """The positions ``x_built + u`` (unwrapped)."""
        return self.x_built + u

    def rebuild_at(self, u):
        """Rebuild at ``x_built + u`` (rounded to doubles, wrapped) and set ``u`` to 0."""
        self.rebuild(self.positions(u))
        u[:] = 0.0

    @property
    def unmoved(self):
        """No step since the build: ``u`` is 0, the positions are doubles as stored."""
        return self.steps_since == 0

    def needs_rebuild(self, local_max2):
        """Whether some particle moved more than half the skin since the build.

        ``local_max2`` is this rank's largest squared displacement.
        """
        self.steps_since += 1
        return global_max(self.comm, [local_max2])[0] > (0.5 * self.skin) ** 2

    def __call__(self, u):
        """Forces on the own particles at ``x_built + u``."""
        return self.pairs.forces(self.local_displacements(u), self.sigma, self.k)


def fire(comm, gid, x, box, ftol, sigma=1.0, k=1.0, mass=1.0, max_iter=default("max_iter"),
         params=FireParameters(), logger=None, expected=None):
    """Minimise the energy until the largest force on any particle is below ``ftol``.

    ``gid`` and ``x`` are this rank's global indices and positions. Returns a
    :class:`FireResult` with the wrapped positions at the minimum. Raises
    :class:`ConvergenceError` if ``max_iter`` steps do not reach ``ftol``.
    With a ``logger`` and an ``expected`` iteration count (the same on every
    rank), the mean cost of iterations ``TIMED`` times the iterations left
    (each at ``LATER_FRACTION`` of it) is logged as an estimate of the
    minimisation's wall time (timing only: the trajectory is the same with or
    without it).
    """
    forces = LocalForces(comm, gid, x, box, sigma, k, params.skin)
    u = np.zeros_like(forces.x_built)
    v = np.zeros_like(u)
    f = forces(u)
    next_check = 0  # the first iteration at which converged forces at u != 0 are checked
    dt, alpha, n_pos = params.dt_start * np.sqrt(mass / k), params.alpha_start, 0
    dt_max, dt_min = params.dt_max * np.sqrt(mass / k), params.dt_min * np.sqrt(mass / k)
    start = time.perf_counter()
    progress = Progress(logger, "FIRE iteration") if logger else None
    estimate = None
    if logger and expected:
        measured = default("ftol")  # the ftol of the measured iteration counts
        other = f"; this ftol is {ftol:g}" if ftol != measured else ""
        estimate = Estimate(comm, logger, "FIRE", "iterations",
                            f"an estimate: {ITERATIONS_PER_CUBE_ROOT:g} N^(1/3), measured at "
                            f"ftol {measured:g}{other}; a later one costs about {LATER_FRACTION:g} "
                            "of these")
    terms_buffer = np.empty((len(u), 3))

    def reduced(f):
        """F.v, |v|^2, |F|^2 and the largest |F| (exact, rank-independent)."""
        terms, local_max = kernels.fire_terms_max(f, v, terms_buffer)
        sums, gmax = exact_sum(comm, terms, return_max=True, local_max=local_max)
        return (*sums, np.sqrt(gmax[2]))

    fmax = np.inf
    for it in range(max_iter + 1):
        p, vnorm2, fnorm2, fmax = reduced(f)
        if fmax < ftol and not forces.unmoved and (it >= next_check or it == max_iter):
            # converged at x_built + u: check the positions as they will be stored
            # (rounded to doubles and wrapped), and go on from there if they are not;
            # the next check waits RECHECK_AFTER steps (a rebuild costs several)
            next_check = it + RECHECK_AFTER
            forces.rebuild_at(u)
            f = forces(u)
            p, vnorm2, fnorm2, fmax = reduced(f)
        if fmax < ftol and forces.unmoved:
            break
        if estimate and it == TIMED[0]:
            estimate.start()
        elif estimate and it == TIMED[1]:
            estimate.first_done((max(expected, it) - it) * LATER_FRACTION, max(expected, it),
                                timed=TIMED[1] - TIMED[0])
        if it == max_iter:
            raise ConvergenceError(
                f"FIRE did not reach --ftol {ftol:g} in {max_iter} iterations "
                f"(largest force {fmax:.3e} k sigma); raise --max-iter")
        if progress:
            progress.update(it, f"max force {fmax:.3e}")
        if p > 0:
            n_pos += 1
            if n_pos > params.n_delay:
                dt = min(dt * params.f_inc, dt_max)
                alpha *= params.f_alpha
        else:
            n_pos = 0
            dt = max(dt * params.f_dec, dt_min)
            alpha = params.alpha_start
            u -= 0.5 * dt * v
            v[:] = 0.0
            vnorm2, p = 0.0, 0.0
        # |v + dt F/m|^2 from the reduced sums, so no further reduction is needed
        c = dt / mass
        vnew2 = max(vnorm2 + 2.0 * c * p + c * c * fnorm2, 0.0)
        beta = alpha * np.sqrt(vnew2 / fnorm2) if fnorm2 > 0 else 0.0
        moved2 = kernels.fire_move(u, v, f, c, fnorm2 > 0, 1.0 - alpha, beta, dt)
        if forces.needs_rebuild(moved2):
            forces.rebuild_at(u)
        f = forces(u)
    seconds = time.perf_counter() - start
    return FireResult(forces.x_built.copy(), it, float(fmax), forces.rebuilds, seconds)


"""On-the-fly observables of the linearised dynamics, and their error bars.

Physics (units sigma, m, k; time sqrt(m/k)). u and v are the displacements and
velocities of ``m u'' + Gamma u' + H u = F^R`` (:mod:`granmpi.dynamics`), laid
out like H: particle i's x, y, z at rows 3i, 3i+1, 3i+2, rank r owning
particles [offset, offset + n_own). The paper's observables:

- :class:`ModeProjection`: ``K_l = (m/2) (e_l . v)^2`` for K orthonormal
  eigenvectors e_l of H; its average is the mode's kinetic energy (the paper's
  K_l; equipartition under Stokes drag: ``B / (2 eta_s)``).
- :class:`VelocityStructure`: ``|v_q|^2``, ``v_q = N^(-1/2) sum_i v_i
  exp(-i q.R_i)`` with R_i the reference positions and the three components
  summed, averaged over the wave vectors of each group of a
  :class:`WaveVectors`; its average is S_v(q). Velocities drawn independently
  with variance s^2 per component give 3 s^2 at every q (Stokes: s^2 = B /
  (m eta_s)).
- :class:`Alignment`: ``Psi_i = (1/N_i) sum_{j in contact with i} vhat_i .
  vhat_j`` (the paper's eq. op_v), vhat = v / |v| and 0 for v = 0 (a zero
  velocity contributes 0; Psi_i = 0 for a particle without contacts): 1 for
  a uniform motion, about 0 for random directions.
- :class:`ContactStrain`: the check that the linearisation holds. ``(A u)_c =
  n_c . (u_i - u_j)`` is the first-order stretch of contact c, which opens
  (and H stops describing it) once it exceeds the overlap ``h_c = sigma -
  r_c``; plus the potential energy per particle ``u.H u / (2N) = k |A u|^2 / (2N)``.

:class:`BlockAverage` gives the mean, error bar and integrated autocorrelation
time of any such series in bounded memory, and checkpoints exactly.

What a run samples is a list of :class:`Observable` objects (name, cadence,
``sample``, ``state``/``restore`` for checkpoints, ``result``) that
:class:`Observers` loops over: :class:`ContactCheck` always, then
:class:`KineticModes` ('modes'), :class:`Energy` ('energy'),
:class:`StructureFactor` ('sv') and :class:`PsiField` ('psi') as asked
(:data:`BUILTIN`), then any extra ones; a new observable is one class (see
:class:`Observable`), passed to ``run_md`` or ``run_exact`` as
``extra_observables``. The nonlinear run's own observables are classes of
:mod:`granmpi.nonlinear` on the same protocol.

Collective: every rank calls every constructor and ``sample`` in the same
order; BlockAverage and WaveVectors communicate nothing. ``sample`` returns
the same values on every rank, from one reduction each: ContactStrain's
energy is an :func:`~granmpi.parallel.exact_sum` over contacts (a few passes
over 3N numbers); ModeProjection and VelocityStructure Allreduce their
per-rank sums instead, because an exact sum needs one fixed-point rounding per
term, i.e. forming all K x 3 n_own products e_li v_i (8 GB and some ten times
the matrix-vector product for K = 1000, 3 n_own = 1e6). Those two therefore
differ between rank counts at the rounding level (about 1e-16 sqrt(N)
relative), and are the same on every rank because the MPI library hands
every rank one result (Open MPI and MPICH do; the standard does not require it).
"""

import math

import numpy as np
from mpi4py import MPI

from . import params
from .errors import InputError, check_integer, check_number
from .operators import Destroyable, compatibility_matrix, contact_geometry, contact_laplacian
from .parallel import allreduce_sum_int, exact_sum, global_max

__all__ = ["BlockAverage", "ModeProjection", "WaveVectors", "VelocityStructure",
           "Alignment", "ContactStrain", "Observable", "Setup", "Tick", "ContactCheck",
           "KineticModes", "Energy", "StructureFactor", "PsiField", "Observers", "BUILTIN",
           "OBSERVABLES", "MAX_WAVE_VECTORS", "MAX_ENUMERATED"]

MAX_WAVE_VECTORS = 10**6  # WaveVectors refuses to keep more
MAX_ENUMERATED = 10**8    # ... or to enumerate a half-space grid larger than this
_SHELL_TOL = 1e-10        # relative: |q|^2 this close are one exact shell
_Q_TOL = 1e-12            # relative: |q| <= q_max (1 + _Q_TOL) counts as <= q_max
_BLOCK = 256              # particles per block of VelocityStructure's tables (in cache)
_CHUNK = 512              # wave vectors per product, at most
LEVELS = 48               # BlockAverage levels: series of up to 2**48 samples
MIN_BLOCKS = 16           # ... each usable with at least this many blocks
SELF_CONSISTENT = 8.0     # ... and chosen only with blocks this many times their tau


def _rows(v):
    """This rank's entries of a PETSc Vec or an array, as a flat float64 array."""
    if hasattr(v, "getArray"):
        v = v.getArray(readonly=True)
    return np.asarray(v, dtype=np.float64).ravel()


# ------------------------------------------------------------------ statistics

class BlockAverage:
    """Mean, error bar and integrated autocorrelation time of a series of equal-shape samples.

    Hierarchical blocking (Flyvbjerg and Petersen, J. Chem. Phys. 91, 461,
    1989) in O(log n) memory. Level i sees the means of consecutive blocks of
    2**i samples; each level keeps its count n_i, the sum, the sum of squares
    and the lag-one sum of products of its block means (as deviations from
    the first sample, against cancellation), and a pending block waiting for
    its partner (the first and last means too, for an exact lag-one sum). Levels with at least ``MIN_BLOCKS`` blocks are usable; their
    error estimates are ``e_i^2 = var_i / (n_i - 1)``.

    Which level? Once blocks are longer than the correlation time their means
    are independent, so ``n_i rho_i^2`` (rho_i the lag-one autocorrelation of
    level i) is chi^2_1-distributed. The first level j at which
    ``M_j = sum_{i >= j} n_i rho_i^2`` stays below the 99 % quantile of chi^2
    with as many degrees of freedom is taken (Jonsson, Phys. Rev. E 98,
    043304, 2018), provided its blocks are at least 8 times longer than the tau
    they imply (and every level above passes the test). The plain e_j is still
    biased low: for any integrable correlation ``e^2(b) = E - beta / b +
    o(1/b)`` (beta from the first moment of the correlation function), so
    err^2 is E from a fit of that form over level j and the levels above,
    weighted by n_i, kept between e_j^2 and 2 e_j^2 (a larger correction is
    not trusted and marks the result unreliable). Against AR(1) series of
    6000 samples the error bars are right to a few % up to tau = 10 samples;
    for a damped oscillator's v^2 (oscillating correlations) 20 % low in err^2
    at 250 correlation times, where the first level alone is 50 % low.

    ``tau = n err^2 / (2 var)`` in samples (1/2 for uncorrelated samples).
    ``reliable``: a level passed the test and the series holds at least 100
    independent samples (n >= 200 tau); otherwise err is likely too small. err
    and tau are nan until two levels are usable.
    """

    def __init__(self, shape, levels=LEVELS):
        self.shape = tuple(int(s) for s in np.atleast_1d(np.asarray(shape, dtype=np.int64)))
        self.levels = check_integer("levels", levels, 2)
        full = (self.levels,) + self.shape
        self._n = 0
        self._shift = np.zeros(self.shape)
        self._count = np.zeros(self.levels, dtype=np.int64)
        self._sum, self._sumsq, self._lag, self._first, self._last, self._pending = (
            np.zeros(full) for _ in range(6))
        self._has_pending = np.zeros(self.levels, dtype=bool)

    @property
    def count(self):
        """Number of samples added."""
        return self._n

    def add(self, x):
        """Add one sample (no communication)."""
        x = np.asarray(x, dtype=np.float64)
        if x.shape != self.shape:
            raise ValueError(f"a sample of shape {x.shape} added to a BlockAverage of shape "
                             f"{self.shape}")
        if self._n == 0:
            self._shift = x.copy()
        self._n += 1
        value = x - self._shift
        for i in range(self.levels):
            if self._count[i]:
                self._lag[i] += self._last[i] * value
            else:
                self._first[i] = value
            self._count[i] += 1
            self._sum[i] += value
            self._sumsq[i] += value * value
            self._last[i] = value
            if not self._has_pending[i]:
                self._pending[i] = value
                self._has_pending[i] = True
                return
            value = 0.5 * (self._pending[i] + value)
            self._has_pending[i] = False

    def levels_table(self):
        """(block lengths, block counts, e_i, rho_i) of the usable levels (for blocking plots)."""
        usable = np.flatnonzero(self._count >= MIN_BLOCKS)
        counts = self._count[usable].astype(np.float64).reshape((-1,) + (1,) * len(self.shape))
        total = self._sum[usable]
        m = total / counts
        var = np.maximum(self._sumsq[usable] / counts - m * m, 0.0)
        # sum_t (x_t - m)(x_{t-1} - m) / (n - 1), exactly
        ends = self._first[usable] + self._last[usable]
        cov1 = (self._lag[usable] - m * (2.0 * total - ends)) / (counts - 1) + m * m
        with np.errstate(divide="ignore", invalid="ignore"):
            rho = np.where(var > 0, cov1 / var, 0.0)
        return 2 ** usable, self._count[usable], np.sqrt(var / (counts - 1)), rho

    def result(self):
        """dict(mean, err, tau, reliable), arrays of ``shape`` (see the class doc)."""
        n = self._n
        nan = np.full(self.shape, np.nan)
        mean = self._shift + self._sum[0] / n if n else nan
        lengths, counts, e, rho = self.levels_table()
        if len(lengths) < 2:
            return dict(mean=mean, err=nan, tau=nan.copy(), reliable=np.zeros(self.shape, bool))
        col = (-1,) + (1,) * len(self.shape)
        c = counts.astype(np.float64).reshape(col)
        tail = np.cumsum((c * rho * rho)[::-1], axis=0)[::-1]  # M_j for every usable j
        limit = _chi2_99(len(lengths) - np.arange(len(lengths))).reshape(col)
        passed = tail < limit
        any_pass = passed.any(axis=0)
        var = np.maximum(self._sumsq[0] / n - (self._sum[0] / n) ** 2, 0.0) * n / (n - 1)
        # and blocks at least SELF_CONSISTENT times their own tau estimate
        with np.errstate(divide="ignore", invalid="ignore"):
            tau_i = np.where(var > 0, n * e * e / (2.0 * var), 0.5)
        long_enough = lengths.reshape(col) >= SELF_CONSISTENT * tau_i
        passed &= np.maximum.accumulate(long_enough, axis=0)
        any_pass = passed.any(axis=0)
        chosen = np.where(any_pass, np.argmax(passed, axis=0), len(lengths) - 1)
        e2 = np.take_along_axis(e * e, chosen[None, ...], axis=0)[0]
        # for any integrable correlation e^2(b) = E - beta / b + o(1/b): fit E and beta over
        # the chosen level and those above (weights n_i: var(e_i^2) = 2 e_i^4 / n_i)
        levels = np.arange(len(lengths)).reshape(col)
        w = np.where(levels >= chosen[None, ...], c, 0.0)
        x = np.broadcast_to((1.0 / lengths).reshape(col), w.shape)
        y = e * e
        sw, sx, sy = w.sum(0), (w * x).sum(0), (w * y).sum(0)
        sxx, sxy = (w * x * x).sum(0), (w * x * y).sum(0)
        det = sw * sxx - sx * sx
        with np.errstate(divide="ignore", invalid="ignore"):
            fit = np.where(det > 0, (sxx * sy - sx * sxy) / det, e2)
            big = np.clip(fit, e2, 2.0 * e2)  # a correction beyond 2 is not trusted
            ok = fit <= 2.0 * e2
            err = np.sqrt(big)
            tau = np.where(var > 0, n * big / (2.0 * var), 0.5)
        any_pass &= ok
        return dict(mean=mean, err=err, tau=tau, reliable=any_pass & (n >= 200.0 * tau))

    _ARRAYS = ("shift", "sum", "sumsq", "lag", "first", "last", "pending")

    def state(self):
        """Everything, as numpy arrays and scalars (for HDF5 datasets)."""
        out = dict(shape=np.array(self.shape, dtype=np.int64), count=np.int64(self._n),
                   level_counts=self._count.copy(),
                   has_pending=self._has_pending.astype(np.uint8))
        out.update({key: getattr(self, "_" + key).copy() for key in self._ARRAYS})
        return out

    @classmethod
    def from_state(cls, state):
        """The BlockAverage that :meth:`state` described, continuing bitwise."""
        shape = tuple(int(s) for s in np.asarray(state["shape"]).ravel())
        counts = np.asarray(state["level_counts"], dtype=np.int64).ravel()
        self = cls(shape, max(len(counts), 2))
        arrays = {key: np.asarray(state[key], dtype=np.float64) for key in cls._ARRAYS}
        pending = np.asarray(state["has_pending"]).ravel().astype(bool)
        n = int(np.asarray(state["count"]))
        full = (len(counts),) + shape
        ok = (len(counts) == self.levels and len(pending) == self.levels
              and arrays["shift"].shape == shape and n == counts[0]
              and all(arrays[k].shape == full for k in cls._ARRAYS[1:])
              and np.all(counts[1:] == (counts[:-1] // 2)))
        if not ok:
            raise InputError("not a BlockAverage state: inconsistent shapes or counts")
        self._n, self._count, self._has_pending = n, counts.copy(), pending
        for key in cls._ARRAYS:
            setattr(self, "_" + key, arrays[key].copy())
        return self


def _chi2_99(dof):
    """The 99 % quantile of chi^2 with ``dof`` degrees of freedom."""
    from scipy.stats import chi2

    return chi2.ppf(0.99, np.asarray(dof, dtype=np.float64))


# ------------------------------------------------------------------ modes

class ModeProjection:
    """Kinetic energies ``(m/2) (e_l . v)^2`` of K modes (collective).

    ``vectors`` (K, 3 n_own): this rank's rows of K orthonormal eigenvectors
    (kept, as float64). One (K x 3 n_own) matrix-vector product and one
    Allreduce of K numbers per sample (see the module doc).
    """

    def __init__(self, comm, vectors, mass):
        self.comm = comm
        self.vectors = np.ascontiguousarray(vectors, dtype=np.float64)
        self.mass = check_number("mass", mass)
        shapes = comm.allgather(self.vectors.shape)
        if any(len(s) != 2 for s in shapes) or len({s[0] for s in shapes}) != 1:
            raise InputError(f"vectors must be (K, 3 n_own) with the same K on every rank, got {shapes}")

    def sample(self, v):
        """(K,) kinetic energies, the same on every rank; v this rank's 3 n_own entries."""
        local = self.vectors @ _rows(v)
        total = np.empty_like(local)
        self.comm.Allreduce(local, total, op=MPI.SUM)
        return 0.5 * self.mass * total * total


# ------------------------------------------------------------------ S_v(q)

def _squared(n, step):
    """|q|^2 of integer vectors n (m, 3), always summed in the same order."""
    q = n * step
    return q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2]


def _half_space(nmax, step, q2_max):
    """Yield (n, |q|^2) per slab n_x = 0 .. nmax_x, in lexicographic order of n.

    Only one of each pair +-n: n_x > 0, or n_x = 0 < n_y, or n_x = n_y = 0 < n_z.
    """
    yy, zz = (a.ravel() for a in np.meshgrid(np.arange(-nmax[1], nmax[1] + 1),
                                             np.arange(-nmax[2], nmax[2] + 1), indexing="ij"))
    upper = (yy > 0) | ((yy == 0) & (zz > 0))
    for nx in range(nmax[0] + 1):
        n = np.stack([np.full_like(yy, nx), yy, zz], axis=1)
        if nx == 0:
            n = n[upper]
        q2 = _squared(n, step)
        inside = q2 <= q2_max
        yield n[inside], q2[inside]


def _exact_shells(step, shells, q2_max):
    """(n, |q|^2, shell index) of every vector of the first ``shells`` distinct |q|^2 <= q2_max.

    They lie within |q| = shells 2 pi / max(box): along the longest side alone
    there are ``shells`` distinct values up to there.
    """
    r2 = min(q2_max, (shells * step.min()) ** 2 * (1 + 10 * _SHELL_TOL))
    n, q2 = (np.concatenate(a) for a in zip(*_half_space(
        np.floor(math.sqrt(r2) / step).astype(np.int64), step, r2)))
    order = np.argsort(q2, kind="stable")
    new = q2[order][1:] > q2[order][:-1] * (1 + _SHELL_TOL)
    shell = np.empty(len(q2), dtype=np.int64)
    shell[order] = np.concatenate([[0], np.cumsum(new)])[:len(q2)]
    keep = shell < shells
    return n[keep], q2[keep], shell[keep]


def _sampled_bins(nmax, step, q2_max, q2_last, per_bin, n_exact):
    """(n, |q|^2, bin, total per bin) of the vectors chosen above the exact shells.

    Two passes over the half space: count every bin, draw which of each bin's
    vectors to keep (see WaveVectors), then collect them.
    """
    q_last, dq = math.sqrt(q2_last), step.max()
    n_bins = int((math.sqrt(q2_max) - q_last) // dq) + 1

    def binned():
        for n, q2 in _half_space(nmax, step, q2_max):
            out = q2 > q2_last * (1 + _SHELL_TOL)
            yield n[out], q2[out], ((np.sqrt(q2[out]) - q_last) // dq).astype(np.int64)

    total = np.zeros(n_bins, dtype=np.int64)
    for _, _, b in binned():
        total += np.bincount(b, minlength=n_bins)
    kept = n_exact + int(np.minimum(total, per_bin).sum())
    if kept > MAX_WAVE_VECTORS:
        raise InputError(f"{kept} wave vectors would be kept, more than {MAX_WAVE_VECTORS}: "
                         "lower q_max, shells or per_bin")
    rng = np.random.default_rng(0)
    width = int(total.max(initial=0)) + 1  # the code of the i-th vector of bin b: b * width + i
    chosen = np.concatenate([np.zeros(0, np.int64)] + [
        b * width + (np.arange(t) if t <= per_bin else np.sort(rng.choice(t, per_bin, replace=False)))
        for b, t in enumerate(total)])
    seen = np.zeros(n_bins, dtype=np.int64)
    parts = []
    for n, q2, b in binned():
        by_bin = np.argsort(b, kind="stable")
        sorted_b = b[by_bin]
        code = np.empty_like(b)
        code[by_bin] = (np.arange(len(b)) - np.searchsorted(sorted_b, sorted_b)
                        + seen[sorted_b] + sorted_b * width)
        seen += np.bincount(b, minlength=n_bins)
        at = np.minimum(np.searchsorted(chosen, code), len(chosen) - 1)
        take = chosen[at] == code
        parts.append((n[take], q2[take], b[take]))
    n, q2, b = (np.concatenate(a) for a in zip(*parts))
    return n, q2, b, total


class WaveVectors:
    """Integer wave vectors n, ``q = 2 pi n / L`` (per box side), ``0 < |q| <= q_max``, in groups.

    One of each pair +-n (S(q) = S(-q) for a real field). Groups: the first
    ``shells`` distinct values of |q|^2 (values within a relative 1e-10 are
    one), each with all its vectors (``exact``), then bins of width
    ``2 pi / min(box)`` in |q| from the last exact shell up to q_max, empty
    bins left out. A bin with more than ``per_bin`` vectors keeps
    ``numpy.random.default_rng(0).choice(total, per_bin, replace=False)`` of
    them, counted in lexicographic order of n, one draw per such bin in order
    of |q|: reproducible, and uniform within the bin. Vectors are sorted by
    group, then lexicographically.

    Attributes: ``n`` (M, 3) int64, ``group`` (M,), ``q`` (G,) the mean |q| of
    each group's vectors, ``counts`` (G,), ``exact`` (G,) bool, ``total`` (G,)
    the number of vectors in the full shell or bin, ``box``.
    """

    def __init__(self, box, q_max, shells=10, per_bin=64):
        self.box = np.asarray(box, dtype=np.float64)
        if self.box.shape != (3,) or not np.all(np.isfinite(self.box) & (self.box > 0)):
            raise InputError(f"box must be three positive finite sides, got {box!r}")
        step = 2.0 * np.pi / self.box
        q_max = check_number("q_max", q_max)
        shells = check_integer("shells", shells, 0)
        per_bin = check_integer("per_bin", per_bin, 1)
        if q_max * (1 + _Q_TOL) < step.min():
            raise InputError(f"q_max = {q_max!r} is below the smallest |q| = 2 pi / {self.box.max():.6g}"
                             f" = {step.min():.6g} of this box")
        q2_max = (q_max * (1 + _Q_TOL)) ** 2
        nmax = np.floor(q_max * (1 + _Q_TOL) / step).astype(np.int64)
        if (nmax[0] + 1) * (2 * nmax[1] + 1) * (2 * nmax[2] + 1) > MAX_ENUMERATED:
            raise InputError(f"q_max = {q_max:g} needs more than {MAX_ENUMERATED} grid points in this box")

        n, q2, shell = _exact_shells(step, shells, q2_max)
        n_shells = int(shell.max(initial=-1)) + 1
        nb, qb, b, total = _sampled_bins(nmax, step, q2_max, q2.max(initial=0.0), per_bin, len(n))
        n, q2 = np.concatenate([n, nb]), np.concatenate([q2, qb])
        _, group = np.unique(np.concatenate([shell, n_shells + b]), return_inverse=True)  # no empty bins
        order = np.lexsort((n[:, 2], n[:, 1], n[:, 0], group))
        self.n, self.group = n[order], group[order].astype(np.int64)
        self.counts = np.bincount(self.group).astype(np.int64)
        self.q = np.bincount(self.group, weights=np.sqrt(q2[order])) / self.counts
        self.exact = np.arange(len(self.counts)) < n_shells
        self.total = np.concatenate([self.counts[:n_shells], total[total > 0]])


class VelocityStructure:
    """Per group of ``waves``: the mean over its vectors of ``|sum_i v_i exp(-i q.R_i)|^2 / N`` (collective).

    ``positions`` (n_own, 3): this rank's reference positions R_i (fixed, so
    the phases are tabulated once). Per axis a table ``exp(-i 2 pi n_a x_a /
    L_a)`` of the values n_a the vectors use, stored per block of 256
    particles: ``16 n_own (n_x + n_y + n_z values)`` bytes, e.g. 180 MB for
    n_own = 64000 and q_max = 2 pi / sigma. Per sample, vectors sorted by n_x:
    for each block the x phases go into the velocities, the y and z phases are
    multiplied for the vectors of one n_x (at most 512 at once: 2 MB, in
    cache) and contracted with those by a complex GEMM; then one Allreduce of
    the M x 3 complex sums. About 6 ns per particle and wave vector on one
    core (1 s for N = 64000 and M = 2200, q_max = 2 pi / sigma).
    """

    def __init__(self, comm, positions, box, waves, n_total):
        self.comm, self.n_total = comm, check_integer("n_total", n_total, 1)
        x = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        if not np.array_equal(np.asarray(box, dtype=np.float64), waves.box):
            raise InputError(f"the box {box!r} is not the box of the wave vectors {waves.box!r}")
        self.n_own, self.waves = len(x), waves
        order = np.lexsort((waves.n[:, 2], waves.n[:, 1], waves.n[:, 0]))
        n = waves.n[order]
        values, index = zip(*(np.unique(n[:, a], return_inverse=True) for a in range(3)))
        self._ix, self._iy, self._iz = index
        step = 2.0 * np.pi / waves.box
        self._tables = [[np.exp(-1j * step[a] * np.outer(values[a], x[p:p + _BLOCK, a]))
                         for a in range(3)] for p in range(0, self.n_own, _BLOCK)]
        starts = np.flatnonzero(np.r_[True, np.diff(n[:, 0]) != 0])  # one n_x each
        self._chunks = [(c, min(c + _CHUNK, end), self._ix[start])
                        for start, end in zip(starts, np.r_[starts[1:], len(n)])
                        for c in range(start, end, _CHUNK)]
        self._weight = 1.0 / (waves.counts * float(self.n_total))
        self._group = waves.group[order]
        self._buf = np.empty((2, _CHUNK, _BLOCK), dtype=np.complex128)
        self._block = np.empty((len(n), 3), dtype=np.complex128)

    def sample(self, v):
        """(G,) values, the same on every rank; v this rank's (n_own, 3) or 3 n_own velocities."""
        v = _rows(v).reshape(self.n_own, 3)
        sums, block, buf = np.zeros((len(self._group), 3), dtype=np.complex128), self._block, self._buf
        for p, (tx, ty, tz) in zip(range(0, self.n_own, _BLOCK), self._tables):
            vb = v[p:p + _BLOCK]
            width = len(vb)
            w = tx[:, :, None] * vb  # (n_x values, width, 3)
            for s, e, g in self._chunks:
                yz, z = buf[0, :e - s, :width], buf[1, :e - s, :width]
                np.take(ty, self._iy[s:e], axis=0, out=yz)
                np.take(tz, self._iz[s:e], axis=0, out=z)
                np.multiply(yz, z, out=yz)
                np.matmul(yz, w[g], out=block[s:e])
            sums += block
        total = np.empty_like(sums)
        self.comm.Allreduce(sums, total, op=MPI.SUM)
        power = (total.real ** 2 + total.imag ** 2).sum(axis=1)
        return np.bincount(self._group, weights=power, minlength=len(self._weight)) * self._weight


# ------------------------------------------------------------------ contacts

class Alignment(Destroyable):
    """Psi_i of this rank's particles: one product with the contact Laplacian L (collective).

    With vhat_i = v_i / |v_i| (0 for v_i = 0), ``Psi_i = (N_i |vhat_i|^2 -
    vhat_i . (L vhat)_i) / N_i`` (:func:`~granmpi.operators.contact_laplacian`);
    ``contact_counts`` (N_i) is read from L's diagonal. Destroy it (or use ``with``).
    """

    OWNED = ("_y", "_x", "laplacian")

    def __init__(self, packing):
        self.laplacian = contact_laplacian(packing)
        self._x, self._y = self.laplacian.createVecs()
        self.laplacian.getDiagonal(self._y)
        self.contact_counts = np.rint(self._y.getArray(readonly=True)[0::3]).astype(np.int64)

    def sample(self, v):
        """(n_own,) Psi_i; v a Vec in the layout of H (or this rank's 3 n_own entries)."""
        vi = _rows(v).reshape(-1, 3)
        norm = np.sqrt((vi * vi).sum(axis=1))
        moving = norm > 0
        vhat = np.zeros_like(vi)
        vhat[moving] = vi[moving] / norm[moving, None]
        self._x.setArray(vhat.ravel())
        self.laplacian.mult(self._x, self._y)
        lv = self._y.getArray(readonly=True).reshape(-1, 3)
        count = self.contact_counts
        psi = np.zeros(len(vi))
        has = count > 0
        psi[has] = (count[has] * (vhat[has] * vhat[has]).sum(axis=1)
                    - (vhat[has] * lv[has]).sum(axis=1)) / count[has]
        return psi



class ContactStrain(Destroyable):
    """Stretch of every contact against its overlap, and the potential energy (collective).

    ``sample(u)``: with ``s = A u`` (this rank's contacts), dict(potential =
    ``(k/2) |s|^2 / N`` (exact_sum, rank-independent), max_ratio = ``max_c s_c
    / h_c`` (-inf without contacts), n_open = contacts with ``s_c > h_c``).
    It also marks the contacts that have opened (``ever_opened``) and keeps
    ``max_ratio_seen`` (-inf before the first sample). Destroy it (or use ``with``).
    """

    OWNED = ("_s", "matrix")

    def __init__(self, packing):
        if packing.n_contacts >= 2**24:  # exact_sum's limit of terms
            raise InputError(f"ContactStrain handles fewer than 2**24 contacts, not {packing.n_contacts}")
        self.comm, self.n, self.n_contacts = packing.comm, packing.n, packing.n_contacts
        self.k = packing.attrs["spring_constant"]
        _, _, _, r = contact_geometry(packing)
        self.overlap = packing.attrs["diameter"] - r
        self.matrix = compatibility_matrix(packing)
        self._s = self.matrix.createVecLeft()
        self.ever_opened = np.zeros(len(r), dtype=bool)
        self.max_ratio_seen = -math.inf

    def sample(self, u):
        """dict(potential, max_ratio, n_open), the same on every rank; u a Vec like H's."""
        self.matrix.mult(u, self._s)
        s = self._s.getArray(readonly=True)
        ratio = s / self.overlap
        max_ratio = float(global_max(self.comm, [ratio.max(initial=-math.inf)])[0])
        open_now = s > self.overlap
        self.ever_opened |= open_now
        self.max_ratio_seen = max(self.max_ratio_seen, max_ratio)
        return dict(potential=0.5 * self.k * float(exact_sum(self.comm, s * s)[0]) / self.n,
                    max_ratio=max_ratio, n_open=allreduce_sum_int(self.comm, open_now.sum()))

    def opened_fraction(self):
        """Fraction of all contacts opened in at least one sampled state (collective)."""
        return allreduce_sum_int(self.comm, self.ever_opened.sum()) / max(self.n_contacts, 1)

    def state(self):
        """This rank's ``ever_opened`` (uint8) and the running ``max_ratio_seen``."""
        return dict(ever_opened=self.ever_opened.astype(np.uint8),
                    max_ratio_seen=np.float64(self.max_ratio_seen))

    def restore(self, state):
        """Continue from :meth:`state` (collective: InputError everywhere on a mismatch)."""
        opened = np.asarray(state["ever_opened"]).ravel()
        ok = len(opened) == len(self.ever_opened) and bool(np.all((opened == 0) | (opened == 1)))
        if not self.comm.allreduce(int(ok), op=MPI.MIN):
            raise InputError("the ContactStrain state does not match this rank's contacts")
        self.ever_opened = opened.astype(bool)
        self.max_ratio_seen = float(np.asarray(state["max_ratio_seen"]))



# ------------------------------------------------------------------ the protocol

class Tick:
    """What one tick hands its observables: ``u``, ``v`` (PETSc Vecs), ``va`` (v's local
    entries, read-only), ``tick`` (>= 1); observables may leave results for later ones
    (the contact check leaves ``strain``, :meth:`ContactStrain.sample`'s dict)."""

    def __init__(self, u, v, tick):
        self.u, self.v, self.tick = u, v, tick
        self.va = v.getArray(readonly=True)
        self.strain = None


class Setup:
    """What an observable may need to build itself: the communicator, the packing, this
    rank's stored eigenvector columns (``vectors``, or None), the S_v grid (``q_max``,
    ``shells``, ``per_bin``), the cadences ``every`` = (contact check / modes / energy,
    S_v, Psi) in ticks, ``potential`` (the Mat of u.K u / 2, or None), ``integ`` (the
    integrator, for observables of the nonlinear state) and ``contacts`` (the run's
    :class:`ContactCheck`, built first)."""

    def __init__(self, comm, packing, vectors, q_max, shells, per_bin, every, potential=None,
                 integ=None):
        self.comm, self.packing, self.vectors = comm, packing, vectors
        self.q_max, self.shells, self.per_bin = q_max, shells, per_bin
        self.every = tuple(int(e) for e in every)
        self.potential, self.integ, self.contacts = potential, integ, None


class Observable:
    """One observable of a run: the protocol :class:`Observers` loops over.

    - ``name``: unique in a run;
    - ``every``: the cadence in ticks (md steps, exact samples); 0: never
      sampled, only :meth:`result` (e.g. a final quench);
    - :meth:`sample` (collective) accumulates one sample from a :class:`Tick`;
    - :meth:`state` / :meth:`restore`: ``(data, rows)``, data a dict of
      arrays every rank holds whole (the checkpoint's ``observers/<key>``),
      rows a dict of this rank's rows (the checkpoint's ``<key>``), each
      declared in ``ROWS`` as indexing 'particles' or 'contacts'; keys are
      the observable's own (its name or its blocks' names as a prefix: a
      key written twice is an error), so that the layout of the checkpoints
      is the same as before observables were classes; ``restore`` gets every
      observer's data and picks its own; a restored observable continues
      bitwise;
    - :meth:`result` (collective): ``(datasets, attributes, rows)`` of the
      results group, rows as (this rank's rows, total rows).

    ``blocks`` (name -> :class:`BlockAverage`, names unique in a run) are
    checkpointed by the base class, as ``<block name>/...``. Adding an observable is one class::

        class MaxSpeed(Observable):
            '''The largest |v_i| at each sample, averaged.'''
            name = "max_speed"

            def __init__(self, setup):
                self.comm, self.every = setup.comm, setup.every[0]
                self.blocks = {"max_speed": BlockAverage(())}  # checkpointed

            def sample(self, now):
                v2 = (now.va.reshape(-1, 3) ** 2).sum(axis=1).max(initial=0.0)
                top = self.comm.allreduce(float(v2), op=MPI.MAX)
                self.blocks["max_speed"].add(np.array(math.sqrt(top)))

            def result(self):
                r = self.blocks["max_speed"].result()
                return {}, dict(max_speed=float(r["mean"])), {}

    and passed to a run as ``extra_observables=[MaxSpeed]`` (any callable of a
    :class:`Setup`); the built-in ones are in :data:`BUILTIN`, keyed by
    their ``--observe`` names.
    """

    name = None
    every = 1
    ROWS = {}

    def due(self, tick):
        return bool(self.every) and tick % self.every == 0

    def sample(self, now):
        pass

    def state(self):
        blocks = getattr(self, "blocks", {})
        data = {f"{name}/{key}": value for name, block in blocks.items()
                for key, value in block.state().items()}
        return data, {}

    def restore(self, data, rows):
        for name in getattr(self, "blocks", {}):
            prefix = f"{name}/"
            self.blocks[name] = BlockAverage.from_state(
                {k[len(prefix):]: v for k, v in data.items() if k.startswith(prefix)})

    def result(self):
        return {}, {}, {}

    def destroy(self):
        pass


def _series(name, block):
    """The datasets of a vector-valued series: mean, err, tau, reliable."""
    r = block.result()
    return {name: r["mean"], f"{name}_err": r["err"], f"{name}_tau": r["tau"],
            f"{name}_reliable": r["reliable"]}


# ------------------------------------------------------------------ the built-in observables

class ContactCheck(Observable):
    """The linearisation check, at every sample whatever is asked (:class:`ContactStrain`):
    contacts opened at least once, the mean fraction open, the largest stretch."""

    name = "contacts"
    ROWS = {"ever_opened": "contacts"}

    def __init__(self, setup):
        self.every, self.packing = setup.every[0], setup.packing
        self.strain = ContactStrain(setup.packing)
        self.checks, self.opened = 0, 0  # contact checks, open contacts summed over them

    def sample(self, now):
        now.strain = self.strain.sample(now.u)
        self.checks += 1
        self.opened += now.strain["n_open"]

    def state(self):
        s = self.strain.state()
        data = dict(max_ratio_seen=s["max_ratio_seen"],
                    contact_counts=np.array([self.checks, self.opened], dtype=np.int64))
        return data, dict(ever_opened=s["ever_opened"])

    def restore(self, data, rows):
        self.strain.restore(dict(ever_opened=rows["ever_opened"],
                                 max_ratio_seen=data["max_ratio_seen"]))
        if "contact_counts" in data:
            self.checks, self.opened = (int(c) for c in np.asarray(data["contact_counts"]))
        else:  # written before observables were classes: (checks, Psi samples, open)
            counts = np.asarray(data["counts"])
            self.checks, self.opened = int(counts[0]), int(counts[2])

    def result(self):
        checks = max(self.checks * self.packing.n_contacts, 1)
        return {}, dict(contacts_opened_fraction=self.strain.opened_fraction(),
                        contacts_open_fraction_mean=self.opened / checks,
                        max_normal_displacement_over_overlap=self.strain.max_ratio_seen,
                        n_samples=self.checks), {}

    def destroy(self):
        self.strain.destroy()


class KineticModes(Observable):
    """K_l of the stored modes (:class:`ModeProjection`): datasets ``kinetic_energy*``."""

    name = "modes"

    def __init__(self, setup):
        self.every = setup.every[0]
        self.projection = ModeProjection(setup.comm, setup.vectors,
                                         setup.packing.attrs["mass"])
        self.blocks = {"kinetic_energy": BlockAverage((setup.vectors.shape[0],))}

    def sample(self, now):
        self.blocks["kinetic_energy"].add(self.projection.sample(now.va))

    def result(self):
        return _series("kinetic_energy", self.blocks["kinetic_energy"]), {}, {}


class Energy(Observable):
    """Kinetic and potential energy per particle (attributes ``*_energy_per_particle``).

    The potential energy is the check's ``k |A u|^2 / 2N`` (so :class:`ContactCheck`
    samples first), or ``u.K u / 2N`` with ``setup.potential`` K (one product)."""

    name = "energy"

    def __init__(self, setup):
        self.every, self.comm = setup.every[0], setup.comm
        self.n, self.mass = setup.packing.n, setup.packing.attrs["mass"]
        self.potential_op = setup.potential
        self._ku = setup.potential.createVecLeft() if setup.potential is not None else None
        self.blocks = {"energy": BlockAverage((2,))}

    def sample(self, now):
        va, u = now.va, now.u
        kinetic = 0.5 * self.mass * float(exact_sum(self.comm, va * va)[0]) / self.n
        potential = now.strain["potential"]
        if self.potential_op is not None:
            self.potential_op.mult(u, self._ku)
            terms = u.getArray(readonly=True) * self._ku.getArray(readonly=True)
            potential = 0.5 * float(exact_sum(self.comm, terms)[0]) / self.n
        self.blocks["energy"].add(np.array([kinetic, potential]))

    def result(self):
        return {}, _energy_attrs(self.blocks["energy"].result()), {}

    def destroy(self):
        if self._ku is not None:
            self._ku.destroy()
            self._ku = None


def _energy_attrs(r):
    attrs = {}
    for i, what in enumerate(("kinetic", "potential")):
        attrs[f"{what}_energy_per_particle"] = float(r["mean"][i])
        attrs[f"{what}_energy_per_particle_err"] = float(r["err"][i])
    return attrs


class StructureFactor(Observable):
    """S_v(q) on the groups of a :class:`WaveVectors` (:class:`VelocityStructure`)."""

    name = "sv"

    def __init__(self, setup):
        p = setup.packing
        self.every = setup.every[1]
        self.waves = WaveVectors(p.box, setup.q_max, setup.shells, setup.per_bin)
        self.structure = VelocityStructure(setup.comm, p.positions, p.box, self.waves, p.n)
        self.blocks = {"sv": BlockAverage((len(self.waves.q),))}

    def sample(self, now):
        self.blocks["sv"].add(self.structure.sample(now.va))

    def result(self):
        w, block = self.waves, self.blocks["sv"]
        data = _series("sv", block)
        data.update(sv_q=w.q, sv_counts=w.counts, sv_exact_shell=w.exact)
        return data, dict(n_sv_samples=block.count), {}


class PsiField(Observable):
    """Psi_i (:class:`Alignment`): its time average per particle, the histogram of the
    instantaneous values, and the mean over particles as a series."""

    name = "psi"
    ROWS = {"psi_sum": "particles"}

    def __init__(self, setup):
        p = setup.packing
        self.every, self.comm, self.n = setup.every[2], setup.comm, p.n
        self.align = Alignment(p)
        self.psi_sum = np.zeros(len(p.positions))
        # every particle's instantaneous Psi_i at every Psi sample, counted (all ranks)
        self.hist = np.zeros(len(PSI_HISTOGRAM_EDGES) - 1, dtype=np.int64)
        self.blocks = {"psi_mean": BlockAverage(())}

    @property
    def count(self):
        """Psi samples so far."""
        return self.blocks["psi_mean"].count

    def sample(self, now):
        psi = self.align.sample(now.v)
        self.psi_sum += psi
        local = np.histogram(np.clip(psi, -1.0, 1.0), PSI_HISTOGRAM_EDGES)[0]
        self.hist += self.comm.allreduce(local.astype(np.int64))
        self.blocks["psi_mean"].add(np.array(float(exact_sum(self.comm, psi)[0]) / self.n))

    def state(self):
        data, rows = super().state()
        data["psi_hist"] = self.hist.copy()
        rows["psi_sum"] = self.psi_sum
        return data, rows

    def restore(self, data, rows):
        super().restore(data, rows)
        self.hist = np.asarray(data["psi_hist"], dtype=np.int64).copy()
        self.psi_sum = np.asarray(rows["psi_sum"], dtype=np.float64).copy()

    def result(self):
        r = self.blocks["psi_mean"].result()
        data = dict(psi_hist=self.hist.copy(), psi_hist_edges=PSI_HISTOGRAM_EDGES)
        attrs = dict(psi_mean=float(r["mean"]), psi_mean_err=float(r["err"]),
                     n_psi_samples=self.count)
        return data, attrs, dict(psi=(self.psi_sum / max(self.count, 1), self.n))

    def destroy(self):
        self.align.destroy()


# ------------------------------------------------------------------ the set a run asks for

# the --observe names and their classes, in the order they are sampled
BUILTIN = {"modes": KineticModes, "energy": Energy, "sv": StructureFactor, "psi": PsiField}
OBSERVABLES = params.OBSERVABLES  # the spec's names; every one has its class here
assert tuple(BUILTIN) == OBSERVABLES, "granmpi.params.OBSERVABLES and observables.BUILTIN differ"
# the distribution of the instantaneous Psi_i, which lies in [-1, 1]: counts in equal bins
PSI_HISTOGRAM_EDGES = np.linspace(-1.0, 1.0, 41)


class Observers(Destroyable):
    """The observables a run asks for, looped over on their own cadences (collective).

    ``observe`` is a subset of :data:`OBSERVABLES`; ``vectors`` this rank's
    columns of the stored eigenvectors (needed for 'modes'); ``every`` the
    intervals (in ticks: steps for md, samples for exact sampling) of
    (modes/energy/contact check, S_v, Psi). The contact check
    (:class:`ContactCheck`) runs first whatever is asked; then the built-in
    observables in the order of :data:`BUILTIN`, then ``extra``: callables
    of a :class:`Setup` returning an :class:`Observable` (a class will do).
    The same code path serves ``granmpi md`` and ``granmpi sample``, so both
    write the same datasets (:meth:`summary`). ``potential``: None (the
    potential energy is the unstressed ``k |A u|^2 / 2``), or the Mat of the
    dynamics (the stressed K), whose ``u . K u / 2`` it then is (one product
    per sample).
    """

    def __init__(self, comm, packing, vectors, observe, q_max, shells, per_bin, every,
                 potential=None, extra=(), integ=None):
        self.comm, self.packing, self.n = comm, packing, packing.n
        self.setup = Setup(comm, packing, vectors, q_max, shells, per_bin, every, potential,
                           integ)
        self.every = self.setup.every
        want = set(observe)
        self.items = []
        try:
            self.setup.contacts = self._add(ContactCheck(self.setup))
            for name, cls in BUILTIN.items():
                if name in want:
                    self._add(cls(self.setup))
            for make in extra:
                self._add(make(self.setup))
        except BaseException:
            self.destroy()
            raise

    def _add(self, item):
        if not item.name or any(other.name == item.name for other in self.items):
            raise InputError(f"an observable needs a name of its own, not {item.name!r}")
        self.items.append(item)
        return item

    def get(self, name):
        """The observable called ``name``, or None."""
        return next((item for item in self.items if item.name == name), None)

    def part(self, name, attr):
        """Attribute ``attr`` of the observable ``name``, or None when it is not observed."""
        item = self.get(name)
        return getattr(item, attr) if item is not None else None

    # what the runs and benchmarks read: the primitives, or None when not observed
    strain = property(lambda self: self.setup.contacts.strain, doc="the ContactStrain")
    modes = property(lambda self: self.part("modes", "projection"), doc="ModeProjection")
    sv = property(lambda self: self.part("sv", "structure"), doc="VelocityStructure")
    waves = property(lambda self: self.part("sv", "waves"), doc="WaveVectors")
    align = property(lambda self: self.part("psi", "align"), doc="Alignment")

    def sample(self, u, v, tick):
        """Accumulate what is due at ``tick`` (>= 1); u, v PETSc Vecs (collective)."""
        now = Tick(u, v, tick)
        for item in self.items:
            if item.due(tick):
                item.sample(now)

    # -- checkpoints

    def _totals(self):
        return dict(particles=self.packing.n, contacts=self.packing.n_contacts)

    def state(self):
        """(replicated datasets ``observers/<key>``, rows ``<key>``: (local, total))."""
        data, rows, totals = {}, {}, self._totals()
        for item in self.items:
            d, r = item.state()
            for out, new in ((data, {f"observers/{k}": v for k, v in d.items()}),
                             (rows, {k: (v, totals[item.ROWS[k]]) for k, v in r.items()})):
                clash = set(out) & set(new)
                if clash:
                    raise InputError(f"observable {item.name!r} writes {sorted(clash)}, "
                                     "which another observable writes too")
                out.update(new)
        return data, rows

    def read_rows(self, group):
        """This rank's rows of :meth:`state` from an open HDF5 group (collective open)."""
        p = self.packing
        c0 = self.comm.exscan(len(p.contacts)) or 0
        where = dict(particles=slice(p.offset, p.offset + len(p.positions)),
                     contacts=slice(c0, c0 + len(p.contacts)))
        out = {}
        for item in self.items:
            for key, kind in item.ROWS.items():
                if key not in group:
                    raise InputError(f"the checkpoint has no {key} (observable {item.name!r}): "
                                     "it was written for other observables")
                out[key] = group[key][where[kind]]
        return out

    def restore(self, data, rows):
        """Continue exactly from :meth:`state` (``data`` and ``rows`` keys as written)."""
        prefix = "observers/"
        mine = {k[len(prefix):]: v for k, v in data.items() if k.startswith(prefix)}
        for item in self.items:
            try:
                item.restore(mine, {key: rows[key] for key in item.ROWS})
            except (KeyError, InputError) as err:
                raise InputError(f"the checkpoint has no usable state of observable "
                                 f"{item.name!r} ({err}): it was written for other "
                                 "observables") from None

    # -- results

    def summary(self):
        """(datasets, attributes, rows) of the results (collective), merged in order."""
        data, attrs, rows = {}, dict(n_psi_samples=0, n_sv_samples=0), {}
        for item in self.items:
            d, a, r = item.result()
            data.update(d)
            attrs.update(a)
            rows.update(r)
        return data, attrs, rows

    def destroy(self):
        for item in reversed(self.items):
            item.destroy()
        self.items = []

    @staticmethod
    def warn_if_open(logger, attrs, threshold, B):
        if attrs["contacts_open_fraction_mean"] > threshold:
            logger.warning(
                "warning: on average %.3g of the contacts are open at a sample (%.3g opened at "
                "least once; largest normal displacement %.3g times the overlap): above %g, "
                "the linear model is invalid for B = %g", attrs["contacts_open_fraction_mean"],
                attrs["contacts_opened_fraction"],
                attrs["max_normal_displacement_over_overlap"], threshold, B)

"""Error bars of correlated series: :class:`BlockAverage`.

Every observable accumulates its samples in a BlockAverage, which gives the
mean, an error bar and the integrated autocorrelation time of a series of
equal-shape samples in bounded memory, and checkpoints exactly (a restored
accumulator continues bitwise). Hierarchical blocking needs no guess of the
correlation time, which differs by orders of magnitude between the modes of
one run. No communication: every rank feeds it the same (reduced) samples.
How well the error bars hold against series of known statistics is in
docs/methods.md (Observables).
"""

import numpy as np

from ..errors import InputError, check_integer

__all__ = ["BlockAverage", "LEVELS", "MIN_BLOCKS", "SELF_CONSISTENT"]

LEVELS = 48               # BlockAverage levels: series of up to 2**48 samples
MIN_BLOCKS = 16           # ... each usable with at least this many blocks
SELF_CONSISTENT = 8.0     # ... and chosen only with blocks this many times their tau


class BlockAverage:
    """Mean, error bar and integrated autocorrelation time of a series of equal-shape samples.

    Hierarchical blocking (Flyvbjerg and Petersen, J. Chem. Phys. 91, 461,
    1989) in O(log n) memory. Level i sees the means of consecutive blocks of
    2**i samples; each level keeps its count n_i, the sum, the sum of squares
    and the lag-one sum of products of its block means (as deviations from
    the first sample, against cancellation), and a pending block waiting for
    its partner (the first and last means too, for an exact lag-one sum).
    Levels with at least ``MIN_BLOCKS`` blocks are usable; their error
    estimates are ``e_i^2 = var_i / (n_i - 1)``.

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
    not trusted and marks the result unreliable).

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

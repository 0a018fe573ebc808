"""The velocity structure factor S_v(q): how the velocities are correlated in space.

``S_v(q) = < |v_q|^2 >`` with ``v_q = N^(-1/2) sum_i v_i exp(-i q.R_i)``, R_i
the reference positions and the three components summed, averaged over the
wave vectors of each group (an exact shell of |q|, or a bin of them) of a
:class:`WaveVectors`. Velocities drawn independently with variance s^2 per
component give 3 s^2 at every q (Stokes: s^2 = B / (m eta_s)): an S_v that
depends on q is a sign of velocities correlated in space.

- :class:`WaveVectors`: the groups of integer wave vectors of a box, chosen
  reproducibly (no communication);
- :class:`StructureFactorCalculator`: the per-group means of one velocity
  (collective, one Allreduce);
- :class:`StructureFactorObservable`: the protocol observable 'sv'.

The per-rank sums are reduced with one Allreduce, not an exact sum, for the
reason given in :mod:`granmpi.observables.mode_kinetic_energy`; S_v differs
between rank counts at the rounding level. Costs: docs/methods.md (Observables).
"""

import math

import numpy as np
from mpi4py import MPI

from ..errors import InputError, check_integer, check_number
from .protocol import Observable, local_entries, series_datasets
from .statistics import BlockAverage

__all__ = ["WaveVectors", "StructureFactorCalculator", "StructureFactorObservable",
           "MAX_WAVE_VECTORS", "MAX_ENUMERATED"]

MAX_WAVE_VECTORS = 10**6  # WaveVectors refuses to keep more
MAX_ENUMERATED = 10**8    # ... or to enumerate a half-space grid larger than this
_SHELL_TOL = 1e-10        # relative: |q|^2 this close are one exact shell
_Q_TOL = 1e-12            # relative: |q| <= q_max (1 + _Q_TOL) counts as <= q_max
_BLOCK = 256              # particles per block of the calculator's tables (in cache)
_CHUNK = 512              # wave vectors per product, at most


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
        b * width + (np.arange(t) if t <= per_bin
                     else np.sort(rng.choice(t, per_bin, replace=False)))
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
            raise InputError(f"q_max = {q_max!r} is below the smallest |q| = 2 pi / "
                             f"{self.box.max():.6g} = {step.min():.6g} of this box")
        q2_max = (q_max * (1 + _Q_TOL)) ** 2
        nmax = np.floor(q_max * (1 + _Q_TOL) / step).astype(np.int64)
        if (nmax[0] + 1) * (2 * nmax[1] + 1) * (2 * nmax[2] + 1) > MAX_ENUMERATED:
            raise InputError(f"q_max = {q_max:g} needs more than {MAX_ENUMERATED} grid points "
                             "in this box")

        n, q2, shell = _exact_shells(step, shells, q2_max)
        n_shells = int(shell.max(initial=-1)) + 1
        nb, qb, b, total = _sampled_bins(nmax, step, q2_max, q2.max(initial=0.0), per_bin, len(n))
        n, q2 = np.concatenate([n, nb]), np.concatenate([q2, qb])
        # no empty bins
        _, group = np.unique(np.concatenate([shell, n_shells + b]), return_inverse=True)
        order = np.lexsort((n[:, 2], n[:, 1], n[:, 0], group))
        self.n, self.group = n[order], group[order].astype(np.int64)
        self.counts = np.bincount(self.group).astype(np.int64)
        self.q = np.bincount(self.group, weights=np.sqrt(q2[order])) / self.counts
        self.exact = np.arange(len(self.counts)) < n_shells
        self.total = np.concatenate([self.counts[:n_shells], total[total > 0]])


class StructureFactorCalculator:
    """Per group of ``waves``: the mean over its vectors of ``|sum_i v_i exp(-i q.R_i)|^2 / N``
    (collective).

    ``positions`` (n_own, 3): this rank's reference positions R_i (fixed, so
    the phases are tabulated once). Per axis a table ``exp(-i 2 pi n_a x_a /
    L_a)`` of the values n_a the vectors use, stored per block of 256
    particles: ``16 n_own (n_x + n_y + n_z values)`` bytes. Per sample,
    vectors sorted by n_x: for each block the x phases go into the
    velocities, the y and z phases are multiplied for the vectors of one n_x
    (at most 512 at once: 2 MB, in cache) and contracted with those by a
    complex GEMM; then one Allreduce of the M x 3 complex sums (memory and
    time: docs/methods.md).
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
        v = local_entries(v).reshape(self.n_own, 3)
        sums, block, buf = (np.zeros((len(self._group), 3), dtype=np.complex128), self._block,
                            self._buf)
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


class StructureFactorObservable(Observable):
    """S_v(q) on the groups of a :class:`WaveVectors` (:class:`StructureFactorCalculator`)."""

    name = "sv"

    def __init__(self, setup):
        p = setup.packing
        self.every = setup.every[1]
        self.waves = WaveVectors(p.box, setup.q_max, setup.shells, setup.per_bin)
        self.structure = StructureFactorCalculator(setup.comm, p.positions, p.box, self.waves,
                                                   p.n)
        self.blocks = {"sv": BlockAverage((len(self.waves.q),))}

    def sample(self, now):
        self.blocks["sv"].add(self.structure.sample(now.va))

    def result(self):
        w, block = self.waves, self.blocks["sv"]
        data = series_datasets("sv", block)
        data.update(sv_q=w.q, sv_counts=w.counts, sv_exact_shell=w.exact)
        return data, dict(n_sv_samples=block.count), {}

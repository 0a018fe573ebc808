"""Column reductions of per-particle terms: the largest |term|, and exact integer sums.

:func:`scaled_int_sum` rounds each term, scaled to a fixed-point grid, to an
integer and sums the integers: the sum does not depend on the order of the
terms, so :func:`granmpi.parallel.exact_sum` is the same on any number of
ranks. The compiled loops run column by column with the accumulator in a
register (accumulating into ``out[c]`` row by row chains every addition
through memory). With three columns below 2**51 on the grid, adding
``1.5 * 2**52`` rounds a term to an integer, ties to even as ``np.rint``
does: the sum lies in [2**52, 2**53), where the spacing of doubles is 1, and
the low bits of its IEEE pattern are then ``rint(y) + 2**51 + 2**52``. That
path has no branch, so it vectorises, and gives the same integers.
"""

import numpy as np

from .registry import kernel

__all__ = ["column_absmax", "scaled_int_sum"]

_ROUNDER = 6755399441055744.0  # 1.5 * 2**52
_ROUNDER_BITS = int(np.array([_ROUNDER]).view(np.int64)[0])
_ROUNDER_LIMIT = 2.0 ** 51


def _column_absmax_numpy(terms):
    return np.abs(terms).max(axis=0)


@kernel(twin=_column_absmax_numpy)
def _column_absmax(terms):
    out = np.zeros(terms.shape[1])
    for c in range(terms.shape[1]):
        top, nan = 0.0, False
        for i in range(terms.shape[0]):
            t = abs(terms[i, c])
            nan |= t != t  # a NaN sticks
            top = max(top, t)
        out[c] = np.nan if nan else top
    return out


def column_absmax(terms):
    """Largest |term| of each column of a 2-D array (NaN if any is NaN)."""
    if not terms.shape[0]:
        return np.zeros(terms.shape[1])
    return _column_absmax(np.ascontiguousarray(terms))


def _scaled_int_sum_numpy(terms, scale):
    return np.rint(terms * scale).astype(np.int64).sum(axis=0)


@kernel(twin=_scaled_int_sum_numpy)
def _scaled_int_sum(terms, scale):
    out = np.zeros(terms.shape[1], np.int64)
    for c in range(terms.shape[1]):
        total, sc = np.int64(0), scale[c]
        for i in range(terms.shape[0]):
            total += np.int64(np.rint(terms[i, c] * sc))
        out[c] = total
    return out


def _scaled_int_sum3_numpy(terms, scale, rounder_bits):
    return _scaled_int_sum_numpy(terms, scale)


@kernel(twin=_scaled_int_sum3_numpy)
def _scaled_int_sum3(terms, scale, rounder_bits):
    n = terms.shape[0]
    tmp = np.empty((n, 3))
    s0, s1, s2 = scale[0], scale[1], scale[2]
    for i in range(n):
        tmp[i, 0] = terms[i, 0] * s0 + 6755399441055744.0
        tmp[i, 1] = terms[i, 1] * s1 + 6755399441055744.0
        tmp[i, 2] = terms[i, 2] * s2 + 6755399441055744.0
    bits = tmp.reshape(-1).view(np.int64)
    a0, a1, a2 = np.int64(0), np.int64(0), np.int64(0)
    for i in range(n):
        a0 += bits[3 * i] - rounder_bits
        a1 += bits[3 * i + 1] - rounder_bits
        a2 += bits[3 * i + 2] - rounder_bits
    out = np.empty(3, np.int64)
    out[0], out[1], out[2] = a0, a1, a2
    return out


def scaled_int_sum(terms, scale, absmax=None):
    """Column sums of rint(terms * scale) as int64 (exact, order-free).

    ``absmax``: the columns' largest |term| (:func:`column_absmax`), if known; with
    three columns and every |term * scale| below 2**51 by it, the sums take a
    branch-free path that gives the same integers."""
    if not terms.shape[0]:
        return np.zeros(terms.shape[1], np.int64)
    terms = np.ascontiguousarray(terms)
    if (absmax is not None and terms.shape[1] == 3
            and all(m * c < _ROUNDER_LIMIT for m, c in zip(absmax.tolist(), scale.tolist()))):
        return _scaled_int_sum3(terms, scale, _ROUNDER_BITS)
    return _scaled_int_sum(terms, scale)

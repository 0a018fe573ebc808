"""The FIRE minimisation's per-iteration passes over particles: the sums and the move.

Per particle F.v, v.v and F.F (summed left to right, as numpy sums a row of
three), their column maxima for the exact sums of
:func:`granmpi.parallel.exact_sum`, and the velocity and displacement update
with the largest displacement since the pair list was built. The FIRE loop
itself is :func:`granmpi.minimize.fire`.
"""

import numpy as np

from .reductions import _column_absmax_numpy
from .registry import kernel

__all__ = ["fire_terms", "fire_terms_max", "fire_move"]


def _fire_terms_numpy(f, v):
    return np.stack([(f * v).sum(axis=1), (v * v).sum(axis=1), (f * f).sum(axis=1)], axis=1)


@kernel(twin=_fire_terms_numpy)
def _fire_terms(f, v):
    n = f.shape[0]
    out = np.empty((n, 3))
    for i in range(n):
        out[i, 0] = (f[i, 0] * v[i, 0] + f[i, 1] * v[i, 1]) + f[i, 2] * v[i, 2]
        out[i, 1] = (v[i, 0] * v[i, 0] + v[i, 1] * v[i, 1]) + v[i, 2] * v[i, 2]
        out[i, 2] = (f[i, 0] * f[i, 0] + f[i, 1] * f[i, 1]) + f[i, 2] * f[i, 2]
    return out


def fire_terms(f, v):
    """Per-particle F.v, v.v and F.F as an (n, 3) array."""
    return _fire_terms(f, v)


def _fire_terms_max_numpy(f, v, out):
    out[...] = _fire_terms_numpy(f, v)
    return _column_absmax_numpy(out)


@kernel(twin=_fire_terms_max_numpy)
def _fire_terms_max(f, v, out):
    n = f.shape[0]
    for i in range(n):
        out[i, 0] = (f[i, 0] * v[i, 0] + f[i, 1] * v[i, 1]) + f[i, 2] * v[i, 2]
        out[i, 1] = (v[i, 0] * v[i, 0] + v[i, 1] * v[i, 1]) + v[i, 2] * v[i, 2]
        out[i, 2] = (f[i, 0] * f[i, 0] + f[i, 1] * f[i, 1]) + f[i, 2] * f[i, 2]
    # the largest |term| by its IEEE pattern with the sign cleared: for doubles >= 0 the
    # patterns order as the numbers, and every NaN's lies above +inf's (an integer
    # maximum vectorises, a float one does not)
    bits = out.reshape(-1).view(np.int64)
    no_sign = 0x7FFFFFFFFFFFFFFF
    t0, t1, t2 = np.int64(0), np.int64(0), np.int64(0)
    for i in range(n):
        t0 = max(t0, bits[3 * i] & no_sign)
        t1 = max(t1, bits[3 * i + 1] & no_sign)
        t2 = max(t2, bits[3 * i + 2] & no_sign)
    top = np.empty(3, np.int64)
    top[0], top[1], top[2] = t0, t1, t2
    res = top.view(np.float64).copy()
    for q in range(3):
        if top[q] > 0x7FF0000000000000:
            res[q] = np.nan
    return res


def fire_terms_max(f, v, out):
    """:func:`fire_terms` into ``out`` (n, 3), and its column maxima of |term|
    (:func:`~granmpi.kernels.column_absmax`), in one pass and without allocation:
    the FIRE loop's per-iteration sums."""
    if not len(f):
        out[...] = _fire_terms_numpy(f, v)
        return out, np.zeros(3)
    return out, _fire_terms_max(f, v, out)


def _fire_move_numpy(u, v, f, c, mix, keep, beta, dt):
    v += c * f
    if mix:
        v *= keep
        v += beta * f
    u += dt * v
    return float(np.max(u[:, 0] ** 2 + u[:, 1] ** 2 + u[:, 2] ** 2))


@kernel(twin=_fire_move_numpy)
def _fire_move(u, v, f, c, mix, keep, beta, dt):
    # the update in loops without branches (they vectorise), the maximum apart
    n = u.shape[0]
    if mix:
        for i in range(n):
            for q in range(3):
                w = v[i, q] + c * f[i, q]
                w = w * keep
                v[i, q] = w + beta * f[i, q]
                u[i, q] = u[i, q] + dt * v[i, q]
    else:
        for i in range(n):
            for q in range(3):
                v[i, q] = v[i, q] + c * f[i, q]
                u[i, q] = u[i, q] + dt * v[i, q]
    worst = 0.0
    for i in range(n):
        worst = max(worst, (u[i, 0] * u[i, 0] + u[i, 1] * u[i, 1]) + u[i, 2] * u[i, 2])
    return worst


def fire_move(u, v, f, c, mix, keep, beta, dt):
    """FIRE velocity and displacement update in place; returns max |u|^2.

    ``v += c f``; if ``mix``: ``v = keep v + beta f``; then ``u += dt v``. ``u`` is
    the displacement since the pair list was built (:class:`~granmpi.minimize.LocalForces`).
    """
    if not len(u):
        return 0.0
    return _fire_move(u, v, f, float(c), bool(mix), float(keep), float(beta), float(dt))

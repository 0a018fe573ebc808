"""Harmonic pair forces ``k (sigma - r) n`` on the owned particles, from a pair list.

Each particle's force is the sum of its pair terms in pair order, which with
pairs sorted by ``(gid[a], gid[b])`` is the order of its partners' global
indices and the order of the rows of D^T (:func:`~granmpi.kernels.incidence_csr`):
the compiled scatter and the numpy twin's product with D^T add the same
terms in the same order, so forces are bitwise the same with or without
numba and on any number of ranks. A pair out of contact adds +-0, which
changes no sum that starts at +0, so the compiled loop computes every pair
without a branch on the contact.

Below ``THREE_PASS_MAX_PAIRS`` pairs the pass runs in three (separations,
force factors, scatter) through scratch from :func:`pair_scratch`: the
square root and the division then vectorise, and the forces are the fused
pass's bit for bit. Above it the scratch no longer stays near the core and
the fused pass is as fast or faster (``docs/benchmarks/packing.md``).
"""

import numpy as np
import scipy.sparse as sp

from .incidence import incidence_csr
from .registry import compiled, kernel, numba_enabled

__all__ = ["separations", "pair_forces", "pair_scratch", "THREE_PASS_MAX_PAIRS"]

#: pairs (a rank) up to which :func:`pair_forces` takes the three-pass form (8 MB of scratch)
THREE_PASS_MAX_PAIRS = 1 << 18


def separations(x, a, b, shift_t):
    """Separation components ``x[a] - x[b] + shift`` (3, P), contiguous, and distances."""
    xt = np.ascontiguousarray(x.T)
    d = np.empty((3, len(a)))
    for c in range(3):
        np.take(xt[c], a, out=d[c])
        d[c] -= xt[c].take(b)
        d[c] += shift_t[c]
    return d, np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])


def _pair_forces_csr(x, a, b, shift_t, incidence_rows, sigma, k):
    """The numpy pass, the own rows of D^T (scipy CSR) given."""
    d, r = separations(x, a, b, shift_t)
    s = sigma - r
    np.maximum(s, 0.0, out=s)
    np.divide(s, r, out=s, where=r > 0)
    if k != 1.0:
        s *= k
    f = np.empty((incidence_rows.shape[0], 3))
    for c in range(3):
        d[c] *= s
        f[:, c] = incidence_rows @ d[c]
    return f


def _pair_forces_numpy(x, a, b, shift_t, n_own, sigma, k):
    indptr, cols, vals = incidence_csr(a, b, n_own)
    incidence_rows = sp.csr_matrix((vals, cols, indptr), shape=(n_own, len(a)), copy=False)
    return _pair_forces_csr(x, a, b, shift_t, incidence_rows, sigma, k)


@compiled
def add_pair(f, i, j, n_own, w0, w1, w2):
    """``f[i] += w``, ``f[j] -= w`` for the partners that are owned (index < n_own)."""
    if i < n_own:
        f[i, 0] += w0
        f[i, 1] += w1
        f[i, 2] += w2
    if j < n_own:
        f[j, 0] -= w0
        f[j, 1] -= w1
        f[j, 2] -= w2


@kernel(twin=_pair_forces_numpy)
def _pair_forces(x, a, b, shift_t, n_own, sigma, k):
    f = np.zeros((n_own, 3))
    for p in range(a.shape[0]):
        i, j = a[p], b[p]
        d0 = (x[i, 0] - x[j, 0]) + shift_t[0, p]
        d1 = (x[i, 1] - x[j, 1]) + shift_t[1, p]
        d2 = (x[i, 2] - x[j, 2]) + shift_t[2, p]
        r = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        s = max(sigma - r, 0.0) / r if r > 0.0 else 0.0
        if k != 1.0:
            s = s * k
        add_pair(f, i, j, n_own, d0 * s, d1 * s, d2 * s)
    return f


# the three-pass form of _pair_forces (tests/test_kernels.py checks it against it)

@compiled
def _pair_separations(x, a, b, shift_t, d, r2):
    for p in range(a.shape[0]):
        i, j = a[p], b[p]
        d0 = (x[i, 0] - x[j, 0]) + shift_t[0, p]
        d1 = (x[i, 1] - x[j, 1]) + shift_t[1, p]
        d2 = (x[i, 2] - x[j, 2]) + shift_t[2, p]
        d[0, p], d[1, p], d[2, p] = d0, d1, d2
        r2[p] = d0 * d0 + d1 * d1 + d2 * d2


@compiled(error_model="numpy")
def _pair_factors(r2, sigma, k):
    # in place, r^2 -> max(sigma - r, 0) / r (0 for r = 0), the fused loop's s exactly
    # (error_model "numpy": no zero-division branch, so the loop vectorises)
    for p in range(r2.shape[0]):
        r = np.sqrt(r2[p])
        t = sigma - r
        t = t if t > 0.0 else 0.0
        q = t / r
        r2[p] = q if r > 0.0 else 0.0
    if k != 1.0:
        for p in range(r2.shape[0]):
            r2[p] = r2[p] * k


@compiled
def _pair_scatter(a, b, d, s, n_own):
    # f allocated here: with f an argument that might alias the others, the loop is slower
    f = np.zeros((n_own, 3))
    for p in range(a.shape[0]):
        q = s[p]
        add_pair(f, a[p], b[p], n_own, d[0, p] * q, d[1, p] * q, d[2, p] * q)
    return f


def pair_forces(x, a, b, shift_t, incidence_rows, sigma, k, n_own=None, scratch=None):
    """Harmonic forces (n_own, 3) from local positions and a pair list.

    ``shift_t`` (3, P) is each pair's periodic image shift, ``incidence_rows`` the scipy
    CSR own rows of D^T from :func:`incidence_csr` (only the numpy twin uses
    it, and builds it when it is None; ``n_own`` must then be given).
    ``scratch``: arrays (3, P) and (P,) from :func:`pair_scratch`, for the
    three-pass form (the same forces bit for bit).
    """
    n_own = incidence_rows.shape[0] if n_own is None else int(n_own)
    if not numba_enabled() and incidence_rows is not None:
        return _pair_forces_csr(x, a, b, shift_t, incidence_rows, sigma, k)
    x = np.ascontiguousarray(x)
    if scratch is not None and numba_enabled():
        d, r2 = scratch
        _pair_separations(x, a, b, shift_t, d, r2)
        _pair_factors(r2, float(sigma), float(k))
        return _pair_scatter(a, b, d, r2, n_own)
    return _pair_forces(x, a, b, shift_t, n_own, float(sigma), float(k))


def pair_scratch(n_pairs):
    """Scratch for the three-pass :func:`pair_forces`, or None where it is not used
    (without numba, or above ``THREE_PASS_MAX_PAIRS``)."""
    if not numba_enabled() or not 0 < n_pairs <= THREE_PASS_MAX_PAIRS:
        return None
    return np.empty((3, n_pairs)), np.empty(n_pairs)

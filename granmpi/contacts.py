"""Harmonic contact forces on a rank's particles, from a Verlet pair list.

The pair potential is ``phi(r) = k/2 (sigma - r)^2`` for ``r < sigma``. A
:class:`PairList` holds every pair within ``cutoff`` (sigma plus a skin) that
has at least one partner owned by this rank, each pair once, oriented so that
the partner with the smaller global index comes first and sorted by the global
indices of both. Two sparse matrices do the work:

- ``D`` (pairs x local particles), +1 and -1 per row, gives the separation
  vectors ``d = D x + shift`` (the periodic image shift is fixed at build time,
  so positions need not be re-wrapped until the next build);
- ``Dt`` (own particles x pairs) = the own rows of ``D^T`` sums the pair forces
  onto particles.

Each particle's force is summed over its pairs in the order of its partners'
global indices, whatever the rank count, so forces are bitwise independent
of the domain decomposition.
"""

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .decomposition import wrap

__all__ = ["PairList", "brute_force"]


class PairList:
    """Pairs within ``cutoff`` of local positions ``x`` (own first, then ghosts)."""

    def __init__(self, x, gid, n_own, box, cutoff):
        box = np.asarray(box, dtype=np.float64)
        xw = wrap(x, box)
        if len(xw):
            pairs = cKDTree(xw, boxsize=box).query_pairs(cutoff, output_type="ndarray")
        else:
            pairs = np.zeros((0, 2), dtype=np.int64)
        a, b = pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.int64)
        keep = (a < n_own) | (b < n_own)
        a, b = a[keep], b[keep]
        swap = gid[a] > gid[b]
        a, b = np.where(swap, b, a), np.where(swap, a, b)
        order = np.lexsort((gid[b], gid[a]))
        self.a, self.b = a[order], b[order]
        self.n_own, self.n_local = n_own, len(x)
        self.box = box
        d = x[self.a] - x[self.b]
        self.shift = -box * np.rint(d / box)
        n_pairs = len(self.a)
        pair = np.arange(n_pairs)
        self.D = sp.csr_matrix(
            (np.tile([1.0, -1.0], n_pairs), np.stack([self.a, self.b], axis=1).ravel(),
             np.arange(0, 2 * n_pairs + 1, 2)), shape=(n_pairs, self.n_local))
        # own rows of D^T, each row's pairs in increasing pair order
        rows = np.concatenate([self.a, self.b])
        cols = np.concatenate([pair, pair])
        vals = np.concatenate([np.ones(n_pairs), -np.ones(n_pairs)])
        own = rows < n_own
        rows, cols, vals = rows[own], cols[own], vals[own]
        order = np.argsort(rows * max(n_pairs, 1) + cols, kind="stable")
        indptr = np.zeros(n_own + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows, minlength=n_own), out=indptr[1:])
        self.Dt = sp.csr_matrix((vals[order], cols[order], indptr), shape=(n_own, n_pairs))
        self.gid_a, self.gid_b = gid[self.a], gid[self.b]

    def __len__(self):
        return len(self.a)

    def separations(self, x):
        """Separation vectors x_a - x_b (minimum image) and distances."""
        d = self.D @ x
        d += self.shift
        r = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
        return d, r

    def forces(self, x, sigma=1.0, k=1.0):
        """Forces (n_own, 3) on the owned particles."""
        d, r = self.separations(x)
        overlap = sigma - r
        s = np.where(overlap > 0, k * overlap / np.where(r > 0, r, 1.0), 0.0)
        d *= s[:, None]
        return self.Dt @ d

    def contacts(self, x, sigma=1.0):
        """Mask of the pairs in contact (r < sigma), their separations and distances."""
        d, r = self.separations(x)
        return r < sigma, d, r


def brute_force(x, box, sigma=1.0, k=1.0):
    """O(N^2) forces and total energy, the independent reference for tests."""
    d = x[:, None, :] - x[None, :, :]
    d -= box * np.rint(d / box)
    r = np.sqrt((d * d).sum(-1))
    np.fill_diagonal(r, np.inf)
    overlap = np.clip(sigma - r, 0.0, None)
    energy = 0.25 * k * (overlap * overlap).sum()
    f = (k * overlap / r)[..., None] * d
    return f.sum(axis=1), energy

"""Harmonic contact forces on a rank's particles, from a Verlet pair list.

The pair potential is ``phi(r) = k/2 (sigma - r)^2`` for ``r < sigma``. A
:class:`PairList` holds every pair within ``cutoff`` (sigma plus a skin) that
has at least one partner owned by this rank, each pair once, oriented so that
the partner with the smaller global index comes first and sorted by the global
indices of both. The work per step:

- separations ``d = x_a - x_b + shift``, where the periodic image shift is
  fixed at build time, so positions need not be re-wrapped until the next
  build. After :meth:`PairList.anchor` the list takes displacements ``u`` from
  the build positions instead, ``d = d_built + (u_a - u_b)``: the same work, but
  ``u`` resolves moves far below the spacing of doubles at the box's scale
  (FIRE's end game, :class:`~granmpi.minimize.LocalForces`);
- ``incidence_rows`` (own particles x pairs), the own rows of the signed incidence matrix
  transposed, sums the pair forces onto particles.

Each particle's force is summed over its pairs in the order of its partners'
global indices, whatever the rank count, so forces are bitwise independent
of the domain decomposition.
"""

import numpy as np
import scipy.sparse as sp

from . import kernels
from .decomposition import wrap

__all__ = ["PairList", "brute_force"]


class PairList:
    """Pairs within ``cutoff`` of local positions ``x`` (own first, then ghosts)."""

    def __init__(self, x, gid, n_own, box, cutoff):
        box = np.asarray(box, dtype=np.float64)
        self.a, self.b = kernels.pair_list(wrap(x, box), gid, n_own, box, cutoff)
        self.n_own, self.n_local = n_own, len(x)
        self.box = box
        self._shift_t = kernels.image_shifts(x, self.a, self.b, box)
        self._incidence_rows = None
        self._scratch = None  # the three-pass force form's, made on first use (() for none)
        self.gid_a, self.gid_b = gid[self.a], gid[self.b]
        self.anchored = False

    def anchor(self, x):
        """Take displacements from ``x`` (the build positions) from now on.

        The per-pair image shifts become the separations at ``x`` in place (no
        memory added; the same values as :meth:`separations` of ``x``), so
        :meth:`separations` and :meth:`forces` of ``u`` are those at ``x + u``,
        with ``u``'s rounding instead of that of positions of the box's size.
        """
        if self.anchored:
            raise RuntimeError("the pair list is anchored already")
        xt = np.ascontiguousarray(np.asarray(x, dtype=np.float64).T)
        for c in range(3):
            self._shift_t[c] += xt[c].take(self.a) - xt[c].take(self.b)
        self.anchored = True

    @property
    def incidence_rows(self):
        """The own rows of D^T (scipy CSR), built on first use: the compiled force pass
        does not need it (2.5 % of a FIRE run at N = 16000 to 64000), its numpy twin does."""
        if self._incidence_rows is None:
            indptr, cols, vals = kernels.incidence_csr(self.a, self.b, self.n_own)
            self._incidence_rows = sp.csr_matrix((vals, cols, indptr),
                                                 shape=(self.n_own, len(self.a)), copy=False)
        return self._incidence_rows

    def __len__(self):
        return len(self.a)

    def separations(self, x):
        """Separation vectors x_a - x_b (P, 3), minimum image, and distances."""
        d, r = kernels.separations(x, self.a, self.b, self._shift_t)
        return np.ascontiguousarray(d.T), r

    def forces(self, x, sigma=1.0, k=1.0):
        """Forces (n_own, 3) on the owned particles."""
        if self._scratch is None:
            self._scratch = kernels.pair_scratch(len(self.a)) or ()
        rows = None if kernels.numba_enabled() else self.incidence_rows
        return kernels.pair_forces(x, self.a, self.b, self._shift_t, rows, sigma, k,
                                   self.n_own, self._scratch or None)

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

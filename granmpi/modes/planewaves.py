"""Plane waves of the periodic box: the starting block of the lowest modes.

At long wavelength the lowest modes of a packing are close to transverse and
longitudinal plane waves ``u_i = e cos(q . x_i)`` and ``e sin(q . x_i)`` with
``q = (2 pi / L) n`` on the lowest shells of integer ``|n|^2``, at
``lambda ~ m c^2 |q|^2``. :func:`plane_wave_block` returns those of the
lowest shells, three polarisations each (so both branches are in), in
whole shells until there are at least ``count`` of them: a starting block
from which a block eigensolver converges in a few iterations, and which
does not cut a degenerate shell in two. Which of them are the lowest modes
is left to the Rayleigh-Ritz step of the solver (no sound speed needed).
"""

import numpy as np

__all__ = ["shells", "plane_wave_block"]


def shells(max_norm2):
    """Integer vectors n != 0, one of each pair +-n, grouped by |n|^2 <= max_norm2.

    Returns a list of (|n|^2, array (m, 3)) in increasing |n|^2, each shell's
    vectors in lexicographic order (the same on every rank).
    """
    r = int(np.floor(np.sqrt(max_norm2)))
    g = np.arange(-r, r + 1)
    n = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    n2 = (n * n).sum(axis=1)
    # keep the first nonzero component positive: one of +-n
    first = np.array([v[np.flatnonzero(v)[0]] if v.any() else 0 for v in n])
    keep = (n2 > 0) & (n2 <= max_norm2) & (first > 0)
    n, n2 = n[keep], n2[keep]
    out = []
    for s in np.unique(n2):
        out.append((int(s), n[n2 == s]))
    return out


def plane_wave_block(positions, box, count, max_norm2=64):
    """Plane waves on this rank's particles, (n_own * 3, >= count), columns unit-free.

    Columns come in whole shells, in order of |n|^2, each wave vector as
    (cos, sin) x (x, y, z polarisation). Columns are not normalised (the
    solver orthonormalises the block globally).
    """
    x = np.asarray(positions, dtype=np.float64)
    chosen, total = [], 0
    for _, vectors in shells(max_norm2):  # whole shells until there are count columns
        chosen.append(vectors)
        total += 6 * len(vectors)
        if total >= count:
            break
    # filled in place: at N = 512000 on 2 ranks 100 columns are 0.6 GB a rank, and a list
    # of columns stacked at the end held them twice
    out = np.zeros((3 * len(x), total))
    column = 0
    for vectors in chosen:
        for n in vectors:
            phase = x @ (2.0 * np.pi * n / np.asarray(box, dtype=np.float64))
            for f in (np.cos(phase), np.sin(phase)):
                for axis in range(3):
                    out[axis::3, column] = f
                    column += 1
    return out

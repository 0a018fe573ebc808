"""Rows of the product with a pair Hessian given by its contacts (matrix-free).

Row p of H x is ``sum_e k n_e (n_e . d_e) + b_e (d_e - n_e (n_e . d_e))``
over p's entries e (in their order), ``d_e = x_p - x_q`` for the partner q
of the entry and ``n_e`` its unit normal: the product with the blocks
``-(k n n^T + b (I - n n^T))`` off the diagonal and minus their sum on it,
without the matrix. :func:`granmpi.operators.contact_hessian` is the PETSc
operator built on it.
"""

import numpy as np

from .registry import kernel

__all__ = ["contact_product"]


def _contact_rows_numpy(indptr, partner, nrm, k, b, x_own, x_ghost, add, has_add, rows, out):
    if not len(rows):
        return
    n_own = x_own.shape[0]
    lens = indptr[rows + 1] - indptr[rows]
    ent = (np.repeat(indptr[rows] - np.cumsum(np.r_[0, lens[:-1]]), lens)
           + np.arange(int(lens.sum())))
    row_of = np.repeat(np.arange(len(rows)), lens)
    q = partner[ent].astype(np.int64)
    ghost = q >= n_own
    y = np.empty((len(ent), 3))
    y[~ghost] = x_own[q[~ghost]]
    y[ghost] = x_ghost[q[ghost] - n_own]
    d = x_own[rows[row_of]] - y
    n = nrm[ent]
    t = n[:, 0] * d[:, 0] + n[:, 1] * d[:, 1] + n[:, 2] * d[:, 2]
    terms = (k * t)[:, None] * n
    if len(b):
        terms += b[ent][:, None] * (d - t[:, None] * n)
    s = np.zeros((len(rows), 3))
    np.add.at(s, row_of, terms)  # sequential: each row summed in entry order from +0
    out[rows] = add[rows] + s if has_add else s


@kernel(twin=_contact_rows_numpy)
def _contact_rows(indptr, partner, nrm, k, b, x_own, x_ghost, add, has_add, rows, out):
    n_own = x_own.shape[0]
    transverse = b.shape[0] > 0  # loop-invariant: no measurable cost against two loops
    for r in range(rows.shape[0]):
        p = rows[r]
        x0, x1, x2 = x_own[p, 0], x_own[p, 1], x_own[p, 2]
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        for e in range(indptr[p], indptr[p + 1]):
            q = partner[e]
            if q < n_own:
                d0, d1, d2 = x0 - x_own[q, 0], x1 - x_own[q, 1], x2 - x_own[q, 2]
            else:
                g = q - n_own
                d0, d1, d2 = x0 - x_ghost[g, 0], x1 - x_ghost[g, 1], x2 - x_ghost[g, 2]
            n0, n1, n2 = nrm[e, 0], nrm[e, 1], nrm[e, 2]
            t = n0 * d0 + n1 * d1 + n2 * d2
            at = k * t
            if transverse:
                be = b[e]
                s0 += at * n0 + be * (d0 - t * n0)
                s1 += at * n1 + be * (d1 - t * n1)
                s2 += at * n2 + be * (d2 - t * n2)
            else:
                s0 += at * n0
                s1 += at * n1
                s2 += at * n2
        if has_add:
            s0, s1, s2 = add[p, 0] + s0, add[p, 1] + s1, add[p, 2] + s2
        out[p, 0] = s0
        out[p, 1] = s1
        out[p, 2] = s2


def contact_product(indptr, partner, nrm, k, b, x_own, x_ghost, add, rows, out):
    """Rows ``rows`` of ``out = add + H x`` for a pair Hessian given by its contacts.

    Row p of H x is ``sum_e k n_e (n_e . d_e) + b_e (d_e - n_e (n_e . d_e))``
    over p's entries e = indptr[p] .. indptr[p + 1] (in that order), with
    ``d_e = x_p - x_q``, q = ``partner[e]`` (a local index: own particles
    first, then the rows of ``x_ghost``) and ``n_e`` its unit normal: the
    product with the blocks ``-(k n n^T + b (I - n n^T))`` off the diagonal
    and minus their sum on it. ``k`` is a uniform stiffness, ``b`` empty (no
    transverse part) or one per entry. ``add`` is None or (n_own, 3);
    ``out`` (n_own, 3) may be ``add``.
    """
    _contact_rows(indptr, partner, nrm, float(k), b, x_own, x_ghost,
                  out if add is None else add, add is not None, rows, out)

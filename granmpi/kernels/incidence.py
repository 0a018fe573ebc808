"""Incidence and halo sends: the own rows of D^T, and which own particles other ranks need.

Row i of D^T (the signed pair-particle incidence matrix transposed) lists
the pairs where i is the second partner (-1), then those where it is the
first (+1), each in pair order: with pairs sorted by ``(gid[a], gid[b])``
that is the order of the partners' global indices, the order in which every
force pass sums a particle's pair terms. A particle goes to another rank as
a ghost when that rank owns a particle in its cell or a neighbouring one.
"""

import numpy as np

from .pairs import _neighbour_cells
from .registry import kernel

__all__ = ["incidence_csr", "halo_sends"]


def _incidence_numpy(a, b, n_own):
    n_pairs = len(a)
    pair = np.arange(n_pairs)
    rows = np.concatenate([b, a])
    cols = np.concatenate([pair, pair])
    vals = np.concatenate([-np.ones(n_pairs), np.ones(n_pairs)])
    own = rows < n_own
    rows, cols, vals = rows[own], cols[own], vals[own]
    order = np.argsort(rows, kind="stable")
    indptr = np.zeros(n_own + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=n_own), out=indptr[1:])
    return indptr, cols[order].astype(np.int64), vals[order]


@kernel(twin=_incidence_numpy)
def _incidence(a, b, n_own):
    n_pairs = a.shape[0]
    indptr = np.zeros(n_own + 1, np.int64)
    for p in range(n_pairs):
        if a[p] < n_own:
            indptr[a[p] + 1] += 1
        if b[p] < n_own:
            indptr[b[p] + 1] += 1
    for i in range(n_own):
        indptr[i + 1] += indptr[i]
    fill = indptr[:-1].copy()
    cols = np.empty(indptr[n_own], np.int64)
    vals = np.empty(indptr[n_own], np.float64)
    for p in range(n_pairs):  # second partner: -1, in pair order
        if b[p] < n_own:
            cols[fill[b[p]]] = p
            vals[fill[b[p]]] = -1.0
            fill[b[p]] += 1
    for p in range(n_pairs):  # then first partner: +1, in pair order
        if a[p] < n_own:
            cols[fill[a[p]]] = p
            vals[fill[a[p]]] = 1.0
            fill[a[p]] += 1
    return indptr, cols, vals


def incidence_csr(a, b, n_own):
    """CSR arrays (indptr, indices, data) of the own rows of D^T.

    Row i lists the pairs where i is the second partner (-1), then those where
    it is the first (+1), each in pair order: with pairs sorted by
    ``(gid[a], gid[b])`` that is the order of the partners' global indices.
    """
    return _incidence(np.ascontiguousarray(a, np.int64), np.ascontiguousarray(b, np.int64),
                      int(n_own))


def _halo_sends_numpy(cid, mine, all_cells, owner, ncell, rank, size):
    mc = np.stack(np.unravel_index(mine, tuple(ncell)), axis=1)
    off = np.array([(a, b, d) for a in (-1, 0, 1) for b in (-1, 0, 1) for d in (-1, 0, 1)])
    nb = (mc[:, None, :] + off[None, :, :]) % ncell
    nb_id = ((nb[..., 0] * ncell[1] + nb[..., 1]) * ncell[2] + nb[..., 2]).ravel()
    src = np.repeat(mine, 27)
    lo = np.searchsorted(all_cells, nb_id, side="left")
    hi = np.searchsorted(all_cells, nb_id, side="right")
    reps = hi - lo
    idx = np.repeat(lo - np.cumsum(np.r_[0, reps[:-1]]), reps) + np.arange(int(reps.sum()))
    pair_cell = np.repeat(src, reps)
    pair_rank = owner[idx]
    sel = pair_rank != rank
    n_cells = int(np.prod(ncell))
    wanted = np.unique(pair_rank[sel] * n_cells + pair_cell[sel])  # (rank, cell), sorted
    scounts = np.zeros(size, dtype=np.int64)
    send = []
    for r in np.unique(wanted // n_cells):
        cells_r = wanted[wanted // n_cells == r] % n_cells
        idx_r = np.flatnonzero(np.isin(cid, cells_r))
        scounts[r] = len(idx_r)
        send.append(idx_r)
    send_index = np.concatenate(send).astype(np.int64) if send else np.zeros(0, np.int64)
    return send_index, scounts


@kernel(twin=_halo_sends_numpy)
def _halo_sends(cid, mine, all_cells, owner, ncell, rank, size):
    n_cells = ncell[0] * ncell[1] * ncell[2]
    ptr = np.zeros(n_cells + 1, np.int64)  # owners of each cell, CSR over cells
    for c in all_cells:
        ptr[c + 1] += 1
    for c in range(n_cells):
        ptr[c + 1] += ptr[c]
    slot = np.full(n_cells, -1, np.int64)
    for t in range(mine.shape[0]):
        slot[mine[t]] = t
    want = np.zeros((mine.shape[0], size), np.bool_)
    active = np.zeros(size, np.bool_)
    for t in range(mine.shape[0]):
        nbc = _neighbour_cells(mine[t], ncell)
        for q in range(nbc.shape[0]):
            for m in range(ptr[nbc[q]], ptr[nbc[q] + 1]):
                r = owner[m]
                if r != rank:
                    want[t, r] = True
                    active[r] = True
    scounts = np.zeros(size, np.int64)
    for r in range(size):
        if active[r]:
            for i in range(cid.shape[0]):
                if want[slot[cid[i]], r]:
                    scounts[r] += 1
    send_index = np.empty(scounts.sum(), np.int64)
    k = 0
    for r in range(size):
        if active[r]:
            for i in range(cid.shape[0]):
                if want[slot[cid[i]], r]:
                    send_index[k] = i
                    k += 1
    return send_index, scounts


def halo_sends(cid, mine, all_cells, owner, ncell, rank, size):
    """Own particles to send to each rank as ghosts: (send_index, counts).

    ``cid`` is the cell of each own particle, ``mine`` the sorted distinct
    cells of this rank, ``all_cells``/``owner`` every rank's cells sorted by
    cell. A particle goes to every other rank that owns a particle in its
    cell or a neighbouring one; ``send_index`` lists them by rank, then by
    local index.
    """
    ints = (np.ascontiguousarray(v, np.int64) for v in (cid, mine, all_cells, owner, ncell))
    return _halo_sends(*ints, int(rank), int(size))

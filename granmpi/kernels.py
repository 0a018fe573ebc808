"""Compiled inner loops, each with a numpy twin.

Two users: the FIRE minimisation of the packing and the matrix-free contact
Hessian of the dynamics (:func:`contact_product`).

The FIRE minimisation spends its time in a few passes over pairs and
particles: building the Verlet pair list, summing pair forces, the power and
norm sums, and the velocity and position update. When numba is importable
(Debian's ``python3-numba``, or ``pip install numba`` on a cluster) these run
as compiled loops; otherwise, or with ``GRANMPI_JIT=0`` in the environment,
the numpy versions run.

Both versions perform the same floating-point operations in the same order
(no reassociation, no fused multiply-add), so a packing is bitwise the same
with or without numba, and on any number of ranks. ``tests/test_kernels.py``
checks each pair of twins against the other.
"""

import os

import numpy as np

try:
    if os.environ.get("GRANMPI_JIT", "1") == "0":
        raise ImportError("disabled by GRANMPI_JIT=0")
    import numba
except ImportError:
    numba = None

__all__ = ["JIT", "compiled", "pair_list", "image_shifts", "separations", "halo_sends", "incidence_csr", "pair_forces", "pair_scratch", "fire_terms",
           "fire_terms_max", "column_absmax", "scaled_int_sum", "fire_move", "contact_product"]

#: True when the compiled versions are in use.
JIT = numba is not None


def compiled(fn=None, **options):
    """fn compiled with numba (cached, no GIL, and ``options``), or None without numba
    (use the twin). As ``@compiled`` or ``@compiled(error_model="numpy")``."""
    if fn is None:
        return lambda f: compiled(f, **options)
    return numba.njit(cache=True, nogil=True, **options)(fn) if JIT else None


# ---------------------------------------------------------------- pair list

def _pair_list_py(xw, gid, n_own, box, cutoff):
    from scipy.spatial import cKDTree

    if len(xw):
        pairs = cKDTree(xw, boxsize=box).query_pairs(cutoff, output_type="ndarray")
    else:
        pairs = np.zeros((0, 2), dtype=np.int64)
    a, b = pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.int64)
    keep = (a < n_own) | (b < n_own)
    a, b = a[keep], b[keep]
    swap = gid[a] > gid[b]
    a, b = np.where(swap, b, a), np.where(swap, a, b)
    order = np.argsort(gid[a] * (int(gid.max(initial=0)) + 1) + gid[b])
    return a[order], b[order]


@compiled
def _cells(xw, box, cutoff):
    """Cell of each point (cells of side >= cutoff) and the points by cell."""
    n = xw.shape[0]
    nc = np.empty(3, np.int64)
    for c in range(3):
        nc[c] = max(1, int(np.floor(box[c] / cutoff)))
    cell = np.empty(n, np.int64)
    for i in range(n):
        cx = min(int(np.floor(xw[i, 0] / box[0] * nc[0])), nc[0] - 1)
        cy = min(int(np.floor(xw[i, 1] / box[1] * nc[1])), nc[1] - 1)
        cz = min(int(np.floor(xw[i, 2] / box[2] * nc[2])), nc[2] - 1)
        cell[i] = (cx * nc[1] + cy) * nc[2] + cz
    n_cells = nc[0] * nc[1] * nc[2]
    start = np.zeros(n_cells + 1, np.int64)
    for i in range(n):
        start[cell[i] + 1] += 1
    for c in range(n_cells):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    members = np.empty(n, np.int64)
    for i in range(n):
        members[fill[cell[i]]] = i
        fill[cell[i]] += 1
    return nc, cell, start, members


@compiled
def _neighbour_cells(cell, nc):
    """The distinct cells adjacent to ``cell`` (itself included)."""
    cz = cell % nc[2]
    cy = (cell // nc[2]) % nc[1]
    cx = cell // (nc[1] * nc[2])
    own = (cx, cy, cz)
    lists = np.empty((3, 3), np.int64)
    counts = np.zeros(3, np.int64)
    for c in range(3):
        for off in (-1, 0, 1):
            v = (own[c] + off) % nc[c]
            seen = False
            for q in range(counts[c]):
                if lists[c, q] == v:
                    seen = True
            if not seen:
                lists[c, counts[c]] = v
                counts[c] += 1
    out = np.empty(27, np.int64)
    m = 0
    for p in range(counts[0]):
        for q in range(counts[1]):
            for s in range(counts[2]):
                out[m] = (lists[0, p] * nc[1] + lists[1, q]) * nc[2] + lists[2, s]
                m += 1
    return out[:m]


@compiled
def _image(d, side):
    """Minimum image of a difference of two wrapped coordinates."""
    if d > 0.5 * side:
        return d - side
    if d < -0.5 * side:
        return d + side
    return d


@compiled
def _image_r2(xw, j, x0, x1, x2, box):
    """Squared minimum-image distance from (x0, x1, x2) to wrapped point j."""
    d0 = _image(xw[j, 0] - x0, box[0])
    d1 = _image(xw[j, 1] - x1, box[1])
    d2 = _image(xw[j, 2] - x2, box[2])
    return d0 * d0 + d1 * d1 + d2 * d2


@compiled
def _sort_by_gid(idx, lo, hi, gid):
    """Insertion sort of idx[lo:hi] by gid[idx]: a dozen partners at most."""
    for p in range(lo + 1, hi):
        v = idx[p]
        r = p - 1
        while r >= lo and gid[idx[r]] > gid[v]:
            idx[r + 1] = idx[r]
            r -= 1
        idx[r + 1] = v


@compiled
def _pair_list_full(xw, gid, n_own, box, cutoff):
    """Any number of cells: each i visits its distinct neighbour cells."""
    n = xw.shape[0]
    nc, cell, start, members = _cells(xw, box, cutoff)
    c2 = cutoff * cutoff
    buf = np.empty(8 * n + 16, np.int64)
    seg = np.empty(n, np.int64)
    cnt = np.zeros(n, np.int64)
    k = 0
    # cell by cell; for each i its partners j with gid[j] > gid[i], at least
    # one of the two owned, within the cutoff (minimum image of wrapped x)
    for cid in range(start.shape[0] - 1):
        if start[cid] == start[cid + 1]:
            continue
        nbc = _neighbour_cells(cid, nc)
        for mi in range(start[cid], start[cid + 1]):
            i = members[mi]
            gi = gid[i]
            ghost_i = i >= n_own
            x0, x1, x2 = xw[i, 0], xw[i, 1], xw[i, 2]
            seg[i] = k
            for q in range(nbc.shape[0]):
                for m in range(start[nbc[q]], start[nbc[q] + 1]):
                    j = members[m]
                    if gid[j] <= gi or (ghost_i and j >= n_own):
                        continue
                    if _image_r2(xw, j, x0, x1, x2, box) <= c2:
                        if k == buf.shape[0]:
                            grown = np.empty(2 * k, np.int64)
                            grown[:k] = buf
                            buf = grown
                        buf[k] = j
                        k += 1
            cnt[i] = k - seg[i]
            _sort_by_gid(buf, seg[i], k, gid)
    # lay the segments out in the order of the first partner's global index
    a = np.empty(k, np.int64)
    b = np.empty(k, np.int64)
    t = 0
    for i in np.argsort(gid):
        for p in range(seg[i], seg[i] + cnt[i]):
            a[t] = i
            b[t] = buf[p]
            t += 1
    return a, b


_HALF_SHELL = np.array([(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
                        if (dx, dy, dz) > (0, 0, 0)], dtype=np.int64)


@compiled
def _pair_list_half(xw, gid, n_own, box, cutoff, half_shell):
    """At least 3 cells per side: each unordered pair is visited once."""
    n = xw.shape[0]
    nc, cell, start, members = _cells(xw, box, cutoff)
    occupancy = 0
    for c in range(start.shape[0] - 1):
        occupancy = max(occupancy, start[c + 1] - start[c])
    c2 = cutoff * cutoff
    cap = 8 * n + 16
    pa = np.empty(cap, np.int64)
    pb = np.empty(cap, np.int64)
    nbs = np.empty(13, np.int64)
    shift = np.empty((13, 3))
    k = 0
    for cid in range(start.shape[0] - 1):
        lo, hi = start[cid], start[cid + 1]
        if lo == hi:
            continue
        need = k + (hi - lo) * 14 * occupancy
        if need > cap:  # candidates are written before the distance test
            cap = 2 * need
            grown = np.empty(cap, np.int64)
            grown[:k] = pa[:k]
            pa = grown
            grown = np.empty(cap, np.int64)
            grown[:k] = pb[:k]
            pb = grown
        # the 13 neighbour cells of the half shell and the periodic shift that
        # brings each next to this one (cells of side >= cutoff, at least 3 a
        # side: a pair within the cutoff lies in adjacent cells, and this
        # shift is its minimum image)
        cz = cid % nc[2]
        cy = (cid // nc[2]) % nc[1]
        cx = cid // (nc[1] * nc[2])
        own = (cx, cy, cz)
        for q in range(13):
            o = half_shell[q]
            idx = 0
            for c in range(3):
                v = own[c] + o[c]
                shift[q, c] = 0.0
                if v < 0:
                    v += nc[c]
                    shift[q, c] = -box[c]
                elif v >= nc[c]:
                    v -= nc[c]
                    shift[q, c] = box[c]
                idx = idx * nc[c] + v
            nbs[q] = idx
        for mi in range(lo, hi):
            i = members[mi]
            ghost_i = i >= n_own
            x0, x1, x2 = xw[i, 0], xw[i, 1], xw[i, 2]
            for m in range(mi + 1, hi):  # own cell: later members only, no shift
                j = members[m]
                if ghost_i and j >= n_own:
                    continue
                d0, d1, d2 = xw[j, 0] - x0, xw[j, 1] - x1, xw[j, 2] - x2
                pa[k] = i
                pb[k] = j
                k += d0 * d0 + d1 * d1 + d2 * d2 <= c2
            for q in range(13):
                s0, s1, s2 = shift[q, 0], shift[q, 1], shift[q, 2]
                nb = nbs[q]
                for m in range(start[nb], start[nb + 1]):
                    j = members[m]
                    if ghost_i and j >= n_own:
                        continue
                    d0 = (xw[j, 0] - x0) + s0
                    d1 = (xw[j, 1] - x1) + s1
                    d2 = (xw[j, 2] - x2) + s2
                    pa[k] = i
                    pb[k] = j
                    k += d0 * d0 + d1 * d1 + d2 * d2 <= c2
    # orient by global index, then order by (gid[a], gid[b]): a radix sort of
    # two stable counting sorts on the ranks of the gids, b's first, then a's
    # (an insertion sort of b within each a's segment took 3 times as long)
    rank = np.empty(n, np.int64)
    by_gid = np.argsort(gid)
    for t in range(n):
        rank[by_gid[t]] = t
    count_a = np.zeros(n + 1, np.int64)
    count_b = np.zeros(n + 1, np.int64)
    for p in range(k):
        if gid[pa[p]] > gid[pb[p]]:
            pa[p], pb[p] = pb[p], pa[p]
        count_a[rank[pa[p]] + 1] += 1
        count_b[rank[pb[p]] + 1] += 1
    for t in range(n):
        count_a[t + 1] += count_a[t]
        count_b[t + 1] += count_b[t]
    # the two scatters are written out: as one compiled helper called twice the
    # ordering took 10 ms instead of 8 at N = 16000
    ta = np.empty(k, np.int64)
    tb = np.empty(k, np.int64)
    for p in range(k):
        r = rank[pb[p]]
        q = count_b[r]
        ta[q] = pa[p]
        tb[q] = pb[p]
        count_b[r] = q + 1
    a = np.empty(k, np.int64)
    b = np.empty(k, np.int64)
    for p in range(k):
        r = rank[ta[p]]
        q = count_a[r]
        a[q] = ta[p]
        b[q] = tb[p]
        count_a[r] = q + 1
    return a, b


def pair_list(xw, gid, n_own, box, cutoff):
    """Local index pairs (a, b) within ``cutoff`` (minimum image).

    ``xw`` are wrapped local positions, own particles first; a pair is kept if
    either partner is owned. ``gid[a] < gid[b]``, and the pairs are sorted by
    ``(gid[a], gid[b])``, so the list does not depend on the decomposition.
    Pairs at a distance equal to the cutoff to within rounding may or may not
    be listed; they carry no force.
    """
    gid = np.ascontiguousarray(gid, dtype=np.int64)
    box = np.ascontiguousarray(box, dtype=np.float64)
    if JIT and len(xw):
        xw = np.ascontiguousarray(xw, dtype=np.float64)
        if np.all(np.floor(box / cutoff) >= 3):
            return _pair_list_half(xw, gid, int(n_own), box, float(cutoff), _HALF_SHELL)
        return _pair_list_full(xw, gid, int(n_own), box, float(cutoff))
    return _pair_list_py(xw, gid, n_own, box, cutoff)


def _image_shifts_py(x, a, b, box):
    d = x[a] - x[b]
    return np.ascontiguousarray((-box * np.rint(d / box)).T)


@compiled
def _image_shifts_jit(x, a, b, box):
    out = np.empty((3, a.shape[0]))
    for p in range(a.shape[0]):
        for c in range(3):
            out[c, p] = -box[c] * np.rint((x[a[p], c] - x[b[p], c]) / box[c])
    return out


def image_shifts(x, a, b, box):
    """Periodic shifts (3, P) that make ``x[a] - x[b] + shift`` the minimum image."""
    if JIT:
        return _image_shifts_jit(np.ascontiguousarray(x, np.float64), a, b, box)
    return _image_shifts_py(x, a, b, box)


# ------------------------------------------------- incidence (own rows of D^T)

def _incidence_py(a, b, n_own):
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


@compiled
def _incidence_jit(a, b, n_own):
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
    if JIT:
        return _incidence_jit(np.ascontiguousarray(a, np.int64), np.ascontiguousarray(b, np.int64), int(n_own))
    return _incidence_py(a, b, n_own)


# ---------------------------------------------------------------- ghosts

def _halo_sends_py(cid, mine, all_cells, owner, ncell, rank, size):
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


@compiled
def _halo_sends_jit(cid, mine, all_cells, owner, ncell, rank, size):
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
    if JIT:
        return _halo_sends_jit(np.ascontiguousarray(cid, np.int64), np.ascontiguousarray(mine, np.int64),
                               np.ascontiguousarray(all_cells, np.int64), np.ascontiguousarray(owner, np.int64),
                               np.ascontiguousarray(ncell, np.int64), int(rank), int(size))
    return _halo_sends_py(cid, mine, all_cells, owner, ncell, rank, size)


# ---------------------------------------------------------------- forces

def separations(x, a, b, shift_t):
    """Separation components ``x[a] - x[b] + shift`` (3, P), contiguous, and distances."""
    xt = np.ascontiguousarray(x.T)
    d = np.empty((3, len(a)))
    for c in range(3):
        np.take(xt[c], a, out=d[c])
        d[c] -= xt[c].take(b)
        d[c] += shift_t[c]
    return d, np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])


def _pair_forces_py(x, a, b, shift_t, Dt, sigma, k):
    d, r = separations(x, a, b, shift_t)
    s = sigma - r
    np.maximum(s, 0.0, out=s)
    np.divide(s, r, out=s, where=r > 0)
    if k != 1.0:
        s *= k
    f = np.empty((Dt.shape[0], 3))
    for c in range(3):
        d[c] *= s
        f[:, c] = Dt @ d[c]
    return f


@compiled
def _pair_forces_jit(x, a, b, shift_t, n_own, sigma, k):
    # scattering in pair order adds each particle's pair forces in the order
    # of its partners' global indices, the order of the rows of D^T.
    # A pair out of contact adds +-0, which changes no sum that starts at +0
    # (no sum of nonzero terms is -0), so every pair is computed without a
    # branch on the contact: 1.6 to 1.9 times faster than skipping the pairs
    # out of contact (a branch mispredicted for a third to a half of them)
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
        w0, w1, w2 = d0 * s, d1 * s, d2 * s
        if i < n_own:
            f[i, 0] += w0
            f[i, 1] += w1
            f[i, 2] += w2
        if j < n_own:
            f[j, 0] -= w0
            f[j, 1] -= w1
            f[j, 2] -= w2
    return f


# The pass in three (pair_forces with scratch): the square root and the division are what
# the fused loop waits for (7.7 ns a pair at N = 8000, all in cache), and numba does not
# vectorise a loop with gathers and scatters. Apart, the force factors vectorise (1.1 ns a
# pair, with error_model "numpy": no zero-division branch), and the whole is 6.6 ns. It
# needs 32 bytes of scratch a pair, and pays only while that stays near the core: the
# FIRE loop at N = 8000 (60000 pairs, 1.9 MB) was 9 % faster on 1 rank and 7 % on 2; at
# N = 16000 on 1 rank (120000 pairs) 3 %, N = 32000 on 1 rank (240000) 4 % and on 2 ranks
# (120000 a rank) 8 % faster; at N = 64000 on 2 ranks (about 300000 pairs a rank) 20 %
# slower in one measurement (seed 3) and even in two later ones (seeds 1 and 3), on 1 rank
# (550000) even (docs/benchmarks/packing.md). Hence the limit: 2^18 pairs, 8 MB of scratch.
THREE_PASS_MAX_PAIRS = 1 << 18


@compiled
def _pair_separations_jit(x, a, b, shift_t, d, r2):
    for p in range(a.shape[0]):
        i, j = a[p], b[p]
        d0 = (x[i, 0] - x[j, 0]) + shift_t[0, p]
        d1 = (x[i, 1] - x[j, 1]) + shift_t[1, p]
        d2 = (x[i, 2] - x[j, 2]) + shift_t[2, p]
        d[0, p], d[1, p], d[2, p] = d0, d1, d2
        r2[p] = d0 * d0 + d1 * d1 + d2 * d2


@compiled(error_model="numpy")
def _pair_factors_jit(r2, sigma, k):
    # in place, r^2 -> max(sigma - r, 0) / r (0 for r = 0), the fused loop's s exactly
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
def _pair_scatter_jit(a, b, d, s, n_own):
    # f allocated here: with f an argument that might alias the others, the loop is slower
    f = np.zeros((n_own, 3))
    for p in range(a.shape[0]):
        i, j = a[p], b[p]
        sp = s[p]
        w0, w1, w2 = d[0, p] * sp, d[1, p] * sp, d[2, p] * sp
        if i < n_own:
            f[i, 0] += w0
            f[i, 1] += w1
            f[i, 2] += w2
        if j < n_own:
            f[j, 0] -= w0
            f[j, 1] -= w1
            f[j, 2] -= w2
    return f


def pair_forces(x, a, b, shift_t, Dt, sigma, k, n_own=None, scratch=None):
    """Harmonic forces (n_own, 3) from local positions and a pair list.

    ``shift_t`` (3, P) is each pair's periodic image shift, ``Dt`` the scipy
    CSR own rows of D^T from :func:`incidence_csr` (only the numpy twin uses
    it: with numba it may be None when ``n_own`` is given). ``scratch``: arrays
    (3, P) and (P,) from :func:`pair_scratch`, for the three-pass form (the same
    forces bit for bit).
    """
    n_own = Dt.shape[0] if n_own is None else int(n_own)
    if JIT:
        x = np.ascontiguousarray(x)
        if scratch is not None:
            d, r2 = scratch
            _pair_separations_jit(x, a, b, shift_t, d, r2)
            _pair_factors_jit(r2, float(sigma), float(k))
            return _pair_scatter_jit(a, b, d, r2, n_own)
        return _pair_forces_jit(x, a, b, shift_t, n_own, float(sigma), float(k))
    return _pair_forces_py(x, a, b, shift_t, Dt, sigma, k)


def pair_scratch(n_pairs):
    """Scratch for the three-pass :func:`pair_forces`, or None where it is not used
    (without numba, or above ``THREE_PASS_MAX_PAIRS``)."""
    if not JIT or not 0 < n_pairs <= THREE_PASS_MAX_PAIRS:
        return None
    return np.empty((3, n_pairs)), np.empty(n_pairs)


# ------------------------------------------------------------ FIRE per step

@compiled
def _fire_terms_jit(f, v):
    n = f.shape[0]
    out = np.empty((n, 3))
    for i in range(n):
        out[i, 0] = (f[i, 0] * v[i, 0] + f[i, 1] * v[i, 1]) + f[i, 2] * v[i, 2]
        out[i, 1] = (v[i, 0] * v[i, 0] + v[i, 1] * v[i, 1]) + v[i, 2] * v[i, 2]
        out[i, 2] = (f[i, 0] * f[i, 0] + f[i, 1] * f[i, 1]) + f[i, 2] * f[i, 2]
    return out


def fire_terms(f, v):
    """Per-particle F.v, v.v and F.F as an (n, 3) array."""
    if JIT:
        return _fire_terms_jit(f, v)
    return np.stack([(f * v).sum(axis=1), (v * v).sum(axis=1), (f * f).sum(axis=1)], axis=1)


@compiled
def _fire_terms_max_jit(f, v, out):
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
    """:func:`fire_terms` into ``out`` (n, 3), and its :func:`column_absmax`, in one pass.

    The FIRE loop's per-iteration sums: one kernel call instead of two and no
    allocation (at N = 8000 on 2 ranks an iteration is about 0.6 ms, so the
    calls' overhead counts)."""
    if JIT and len(f):
        return out, _fire_terms_max_jit(f, v, out)
    out[...] = fire_terms(f, v)
    return out, column_absmax(out)


# The column reductions run column by column with the accumulator in a
# register: accumulating into out[c] row by row chains every addition through
# memory (4 to 13 times slower at n = 16000).

@compiled
def _column_absmax_jit(terms):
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
    if JIT and terms.shape[0]:
        return _column_absmax_jit(np.ascontiguousarray(terms))
    return np.abs(terms).max(axis=0) if terms.shape[0] else np.zeros(terms.shape[1])


@compiled
def _scaled_int_sum_jit(terms, scale):
    out = np.zeros(terms.shape[1], np.int64)
    for c in range(terms.shape[1]):
        total, sc = np.int64(0), scale[c]
        for i in range(terms.shape[0]):
            total += np.int64(np.rint(terms[i, c] * sc))
        out[c] = total
    return out


# y + 1.5 * 2**52 rounds y to an integer, ties to even as np.rint does, for |y| < 2**51:
# the sum lies in [2**52, 2**53), where the spacing of doubles is 1, and the low bits of
# its IEEE pattern are then rint(y) + 2**51 + 2**52 as an integer. Branch-free, so the
# 3-column loop vectorises: twice as fast as np.rint and a conversion per term.
_ROUNDER = 6755399441055744.0
_ROUNDER_BITS = int(np.array([_ROUNDER]).view(np.int64)[0])
_ROUNDER_LIMIT = 2.0 ** 51


@compiled
def _scaled_int_sum3_jit(terms, scale, rounder_bits):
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
    if JIT and terms.shape[0]:
        terms = np.ascontiguousarray(terms)
        if (absmax is not None and terms.shape[1] == 3
                and all(m * c < _ROUNDER_LIMIT for m, c in zip(absmax.tolist(), scale.tolist()))):
            return _scaled_int_sum3_jit(terms, scale, _ROUNDER_BITS)
        return _scaled_int_sum_jit(terms, scale)
    if not terms.shape[0]:
        return np.zeros(terms.shape[1], np.int64)
    return np.rint(terms * scale).astype(np.int64).sum(axis=0)


@compiled
def _fire_move_jit(u, v, f, c, mix, keep, beta, dt):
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
    if JIT and len(u):
        return _fire_move_jit(u, v, f, float(c), bool(mix), float(keep), float(beta), float(dt))
    v += c * f
    if mix:
        v *= keep
        v += beta * f
    u += dt * v
    if not len(u):
        return 0.0
    return float(np.max(u[:, 0] ** 2 + u[:, 1] ** 2 + u[:, 2] ** 2))


# ------------------------------------------------- matrix-free contact Hessian

def _contact_product_py(indptr, partner, nrm, k, b, x_own, x_ghost, add, rows, out):
    if not len(rows):
        return
    n_own = x_own.shape[0]
    lens = indptr[rows + 1] - indptr[rows]
    ent = np.repeat(indptr[rows] - np.cumsum(np.r_[0, lens[:-1]]), lens) + np.arange(int(lens.sum()))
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
    out[rows] = s if add is None else add[rows] + s


@compiled
def _contact_rows_jit(indptr, partner, nrm, k, b, x_own, x_ghost, add, has_add, rows, out):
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
    if JIT:
        _contact_rows_jit(indptr, partner, nrm, float(k), b, x_own, x_ghost,
                          out if add is None else add, add is not None, rows, out)
    else:
        _contact_product_py(indptr, partner, nrm, k, b, x_own, x_ghost, add, rows, out)

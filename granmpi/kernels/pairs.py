"""Verlet pair lists: the pairs within a cutoff, found through cells, and their image shifts.

Cells of side at least the cutoff bin the wrapped positions; each pair
within the cutoff then lies in adjacent cells. With at least 3 cells a side
the half shell visits each unordered pair once; with fewer, each particle
visits its distinct neighbour cells. Either way the list comes out oriented
and sorted by the partners' global indices, so it does not depend on the
domain decomposition; the numpy twin (a k-d tree) gives the same list.
"""

import numpy as np

from .registry import compiled, kernel

__all__ = ["pair_list", "image_shifts"]


def _pair_list_numpy(xw, gid, n_own, box, cutoff):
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


@kernel(twin=_pair_list_numpy)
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


def _pair_list_half_numpy(xw, gid, n_own, box, cutoff, half_shell):
    return _pair_list_numpy(xw, gid, n_own, box, cutoff)


@kernel(twin=_pair_list_half_numpy)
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
    # (faster than an insertion sort of b within each a's segment)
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
    # the two scatters are written out (faster than one compiled helper called twice)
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
    if not len(xw):
        return _pair_list_numpy(xw, gid, n_own, box, cutoff)
    xw = np.ascontiguousarray(xw, dtype=np.float64)
    if np.all(np.floor(box / cutoff) >= 3):
        return _pair_list_half(xw, gid, int(n_own), box, float(cutoff), _HALF_SHELL)
    return _pair_list_full(xw, gid, int(n_own), box, float(cutoff))


def _image_shifts_numpy(x, a, b, box):
    d = x[a] - x[b]
    return np.ascontiguousarray((-box * np.rint(d / box)).T)


@kernel(twin=_image_shifts_numpy)
def _image_shifts(x, a, b, box):
    out = np.empty((3, a.shape[0]))
    for p in range(a.shape[0]):
        for c in range(3):
            out[c, p] = -box[c] * np.rint((x[a[p], c] - x[b[p], c]) / box[c])
    return out


def image_shifts(x, a, b, box):
    """Periodic shifts (3, P) that make ``x[a] - x[b] + shift`` the minimum image."""
    return _image_shifts(np.ascontiguousarray(x, np.float64), a, b, box)

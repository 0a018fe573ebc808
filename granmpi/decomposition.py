"""Particle ownership: one global order along a space-filling curve, ghosts.

Particles are numbered along a Morton (Z-order) curve over cells of the box, so
that a contiguous range of global indices is a spatially compact domain. Rank r
of P owns the balanced contiguous range ``ownership_range(N, P, r)``; the
distributed matrices of later stages use the same ownership (3 rows per
particle). The order depends only on positions and a tie-breaking identity, never
on the number of ranks.

A :class:`Halo` holds the ghosts of a rank: copies of the particles of other
ranks within a cutoff of its own, refreshed with one ``Alltoallv``.
"""

import numpy as np
from mpi4py import MPI

from . import kernels

__all__ = [
    "ownership_range",
    "morton_keys",
    "wrap",
    "sfc_order",
    "Halo",
    "reorder",
    "max_ranks",
]

_BITS = 21  # bits per dimension in a 63-bit Morton key


def ownership_range(n_global, size, rank):
    """The contiguous range [lo, hi) of global indices that a rank owns."""
    return (n_global * rank) // size, (n_global * (rank + 1)) // size


def wrap(x, box):
    """Positions wrapped into the periodic box [0, L) in every dimension."""
    w = x - box * np.floor(x / box)
    return np.where(w >= box, w - box, w)


def _spread_bits(v):
    v = v.astype(np.uint64) & np.uint64(0x1FFFFF)
    v = (v | (v << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x1249249249249249)
    return v


def morton_cells(box, cell):
    """Cells per side of the Morton grid: the power of two at or above L / ``cell``.

    A power of two makes every level of the curve split the box into equal
    halves, so a rank's range of the curve is a compact block. With
    floor(L / cell) cells the curve's top level split the box at 2^k cells
    of side ``cell``: at N = 512000 (71 cells a side) its first octant held
    73 % of the particles, and the second of 2 ranks got the rest of it
    plus thin shells spanning the box, with 2.6 times the ghosts of a slab
    and a pair-list rebuild 2 to 3 times as slow as the first rank's.
    """
    n = np.maximum(1, np.floor(np.asarray(box, dtype=np.float64) / cell)).astype(np.int64)
    return np.left_shift(1, np.ceil(np.log2(n)).astype(np.int64))


def morton_keys(x, box, cell):
    """Morton keys of the cells (side between ``cell`` / 2 and ``cell``) holding ``x``."""
    ncell = morton_cells(box, cell)
    if np.any(ncell >= 2**_BITS):
        raise ValueError("box too large for 21-bit Morton keys")
    c = np.floor(wrap(x, box) / box * ncell).astype(np.int64)
    c = np.minimum(c, ncell - 1)
    return ((_spread_bits(c[:, 0]) << np.uint64(2)) | (_spread_bits(c[:, 1]) << np.uint64(1))
            | _spread_bits(c[:, 2]))


def sfc_order(x, box, tiebreak, cell=1.0):
    """Permutation that sorts particles along the curve, ties by ``tiebreak``."""
    return np.lexsort((tiebreak, morton_keys(x, box, cell)))


def max_ranks(box, cell):
    """The largest rank count whose domains are each at least one cell."""
    return int(np.prod(np.maximum(1, np.floor(box / cell))))


def _allgatherv(comm, local):
    local = np.ascontiguousarray(local)
    counts = np.array(comm.allgather(local.shape[0]), dtype=np.int64)
    width = int(np.prod(local.shape[1:], dtype=np.int64))
    out = np.empty((int(counts.sum()),) + local.shape[1:], dtype=local.dtype)
    mpitype = MPI._typedict[local.dtype.char]
    comm.Allgatherv(local, [out, counts * width, _displs(counts) * width, mpitype])
    return out, counts


def _displs(counts):
    d = np.zeros_like(counts)
    np.cumsum(counts[:-1], out=d[1:])
    return d


def reorder(comm, gid, arrays, x, box, keep=None, cell=1.0):
    """Renumber particles along the curve of positions ``x``; rebalance.

    ``gid`` are the current global indices of the local particles, ``arrays``
    per-particle arrays (positions among them) to carry along, ``keep`` a mask
    of particles to keep (removed particles leave the numbering). Returns the
    new global indices of the particles this rank owns afterwards (a
    contiguous range), the carried arrays in that order, and the new total.
    The result is independent of the rank count: the order is decided on
    identical gathered keys.
    """
    if keep is None:
        keep = np.ones(len(gid), dtype=bool)
    keys = morton_keys(x[keep], box, cell).astype(np.int64)
    gathered, counts = _allgatherv(comm, np.stack([keys, gid[keep]], axis=1))
    order = np.lexsort((gathered[:, 1], gathered[:, 0]))
    n_new = len(order)
    new_index = np.empty(n_new, dtype=np.int64)
    new_index[order] = np.arange(n_new)
    start = int(_displs(counts)[comm.Get_rank()])
    new_gid = new_index[start:start + int(counts[comm.Get_rank()])]
    size = comm.Get_size()
    bounds = np.array([ownership_range(n_new, size, r)[0] for r in range(size)])
    dest = np.searchsorted(bounds, new_gid, side="right") - 1
    out = [_send_to(comm, dest, new_gid)]
    out += [_send_to(comm, dest, np.asarray(a)[keep]) for a in arrays]
    perm = np.argsort(out[0])
    return out[0][perm], [a[perm] for a in out[1:]], n_new


def _send_to(comm, dest, rows):
    """Send each row of ``rows`` to rank ``dest[i]``; returns rows received."""
    rows = np.asarray(rows)
    size = comm.Get_size()
    order = np.argsort(dest, kind="stable")
    send = np.ascontiguousarray(rows[order])
    scounts = np.bincount(dest, minlength=size).astype(np.int64)
    rcounts = np.array(comm.alltoall(scounts.tolist()), dtype=np.int64)
    width = int(np.prod(rows.shape[1:], dtype=np.int64))
    recv = np.empty((int(rcounts.sum()),) + rows.shape[1:], dtype=rows.dtype)
    mpitype = MPI._typedict[rows.dtype.char]
    comm.Alltoallv(
        [send, scounts * width, _displs(scounts) * width, mpitype],
        [recv, rcounts * width, _displs(rcounts) * width, mpitype],
    )
    return recv


class Halo:
    """Ghost copies of other ranks' particles within ``cutoff`` of this rank's.

    Built from wrapped positions. A particle is sent to every rank that owns a
    particle in its cell or a neighbouring cell (cells of side >= cutoff), so
    every pair closer than the cutoff has both partners on the rank that owns
    either one. On one rank there are no ghosts (periodic images are handled
    by the minimum-image convention).
    """

    def __init__(self, comm, x_own, box, cutoff):
        self.comm = comm
        size, rank = comm.Get_size(), comm.Get_rank()
        self.n_own = len(x_own)
        self.scounts = np.zeros(size, dtype=np.int64)
        self.send_index = np.zeros(0, dtype=np.int64)
        if size > 1:
            self._build(x_own, box, cutoff, size, rank)
        self.rcounts = (np.array(comm.alltoall(self.scounts.tolist()), dtype=np.int64) if size > 1
                        else np.zeros(1, np.int64))
        self.n_ghost = int(self.rcounts.sum())
        # per (row shape, dtype): the Alltoallv layout and a send buffer, made on first use
        # (FIRE exchanges positions at every step; rebuilding these took a sixth of it)
        self._plans = {}

    def _build(self, x_own, box, cutoff, size, rank):
        ncell = np.maximum(1, np.floor(box / cutoff)).astype(np.int64)
        c = np.minimum(np.floor(wrap(x_own, box) / box * ncell).astype(np.int64), ncell - 1)
        cid = (c[:, 0] * ncell[1] + c[:, 1]) * ncell[2] + c[:, 2]
        mine = np.unique(cid)
        all_cells, counts = _allgatherv(self.comm, mine)
        owner = np.repeat(np.arange(size), counts)
        srt = np.argsort(all_cells, kind="stable")
        all_cells, owner = all_cells[srt], owner[srt]
        self.send_index, self.scounts = kernels.halo_sends(cid, mine, all_cells, owner, ncell,
                                                           rank, size)

    def _layouts(self, shape, dtype):
        """The Alltoallv (counts, displacements, type) of rows of ``shape``: send, receive."""
        width = int(np.prod(shape, dtype=np.int64))
        mpitype = MPI._typedict[np.dtype(dtype).char]
        return ((self.scounts * width, _displs(self.scounts) * width, mpitype),
                (self.rcounts * width, _displs(self.rcounts) * width, mpitype))

    def exchange(self, own_values, out=None):
        """Ghost values (n_ghost, ...) of per-particle ``own_values`` (n_own, ...).

        ``out``: a C-contiguous array of that shape and dtype to receive them
        into (e.g. the ghost rows of a local array), returned."""
        own_values = np.asarray(own_values)
        shape = own_values.shape[1:]
        if out is None:
            recv = np.empty((self.n_ghost,) + shape, dtype=own_values.dtype)
        else:
            recv = out
            if (recv.shape != (self.n_ghost,) + shape or recv.dtype != own_values.dtype
                    or not recv.flags.c_contiguous):
                raise ValueError(f"out must be C-contiguous {(self.n_ghost,) + shape} "
                                 f"{own_values.dtype}, got {recv.shape} {recv.dtype}")
        if self.comm.Get_size() == 1:
            return recv
        key = (shape, own_values.dtype.char)
        plan = self._plans.get(key)
        if plan is None:
            plan = self._plans[key] = (
                np.empty((len(self.send_index),) + shape, dtype=own_values.dtype),
                *self._layouts(shape, own_values.dtype))
        send, slayout, rlayout = plan
        # (mode "clip": with the default "raise" numpy buffers the output; the indices are
        # this rank's own rows by construction)
        np.take(own_values, self.send_index, axis=0, out=send, mode="clip")
        self.comm.Alltoallv([send, *slayout], [recv, *rlayout])
        return recv

    def exchange_many(self, arrays, outs):
        """The ghost rows of several per-particle arrays in one Alltoallv.

        ``arrays``: (n_own, ...) arrays of one row shape and dtype; ``outs``: for
        each an array (n_ghost, ...) of that row shape and dtype (e.g. the ghost
        rows of a local array) that receives its ghosts. One message per
        neighbour instead of one per array: DPD-VV's step 3 needs the ghosts'
        displacements and velocities at once."""
        arrays = [np.asarray(a) for a in arrays]
        if len(arrays) != len(outs) or not arrays:
            raise ValueError("exchange_many needs one out per array, and at least one")
        shape, dtype = arrays[0].shape[1:], arrays[0].dtype
        for a, out in zip(arrays, outs):
            if a.shape[1:] != shape or a.dtype != dtype or out.shape != (self.n_ghost,) + shape \
                    or out.dtype != dtype:
                raise ValueError(f"exchange_many: every array must be (n_own, {shape}) "
                                 f"{dtype} and every out ({self.n_ghost}, {shape}) {dtype}")
        if self.comm.Get_size() == 1:
            return outs
        k = len(arrays)
        key = ("many", k, shape, dtype.char)
        plan = self._plans.get(key)
        if plan is None:
            plan = self._plans[key] = (
                np.empty((len(self.send_index), k) + shape, dtype=dtype),
                np.empty((self.n_ghost, k) + shape, dtype=dtype),
                *self._layouts((k,) + shape, dtype))
        send, recv, slayout, rlayout = plan
        for j, a in enumerate(arrays):
            send[:, j] = a[self.send_index]
        self.comm.Alltoallv([send, *slayout], [recv, *rlayout])
        for j, out in enumerate(outs):
            out[...] = recv[:, j]
        return outs

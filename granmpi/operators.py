"""Distributed linear operators of a packing: Hessians, compatibility, damping.

Physics (units sigma, m, k). Contacts are harmonic, ``phi(r) = k/2 (sigma - r)^2``
for ``r < sigma``. For a contact (i, j), i < j, with ``n = (x_i - x_j) / r``
(minimum image):

- unstressed Hessian H: ``H_ij = -k n n^T``, ``H_ii = k sum_l n_il n_il^T``;
- stressed Hessian K: ``K_ij = -(k n n^T - k (sigma - r)/r (I - n n^T))``;
- both have ``X_ii = -sum_j X_ij``, so the three uniform translations are a
  null space (rotations are not: the box is periodic);
- compatibility matrix A (M x 3N): the row of contact c = (i, j) holds n^T in
  the columns of i and -n^T in those of j, so ``H = k A^T A``;
- damping Gamma (see :class:`Damping`): 'stokes' ``eta_s I``; 'normal'
  ``(eta_n/k) H``; 'mixed' ``eta_s I + (eta_n/k) H``; 'tangential' normal and
  tangential dashpots in one matrix, ``Gamma_ij = -(eta_n n n^T + eta_t (I - n n^T))``
  (pass ``eta_n=0`` for tangential dashpots alone).

Ownership. Rank r owns particles [offset, offset + n_own) (``ownership_range``)
and so rows and columns 3*offset .. 3*(offset + n_own) of every 3N operator,
and the rows of A of the contacts whose first particle i it owns (contacts are
numbered in (i, j) order, so the numbering does not depend on the rank
count). Each rank assembles its own rows completely from the contacts that
touch its particles (found through a :class:`~granmpi.decomposition.Halo`):
nothing is sent during assembly, each contact enters each of its two rows
once, and a diagonal block is summed in the order of the partners' global
indices, so the matrices are bitwise the same on any number of ranks.

Matrices are 'aij' with block size 3 (what GAMG and MUMPS Cholesky accept
directly), preallocated exactly: per block row, 1 + the owned partners in the
diagonal part, the other partners in the off-diagonal part. Each has an
options prefix and ``setFromOptions()`` is the last configuration call
before preallocation, so ``-granmpi_hessian_mat_type baij`` (or sbaij) works;
PETSc reads the command line only if the entry point called
``petsc4py.init(sys.argv)`` before importing this module.

Lifetime. Every function here is collective and every PETSc object it returns
belongs to the caller, who must ``destroy()`` it on every rank in the same
order (the garbage collector does not). :class:`Damping` is a context
manager; :func:`destroying` turns any objects into one.
"""

import functools
import math
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from . import kernels
# DENSE_LIMIT: to_dense refuses larger operators (a dense 30000 x 30000 copy is 7.2 GB a rank)
from .params import DENSE_LIMIT, ETA, MODELS
from .contacts import PairList
from .decomposition import Halo
from .errors import InputError

__all__ = ["Destroyable", "contact_geometry", "assemble_hessian", "contact_hessian",
           "compatibility_matrix", "contact_laplacian", "translation_nullspace",
           "translation_vectors", "damping_operator", "Damping", "DAMPING_MODELS",
           "to_dense", "destroying", "DENSE_LIMIT", "floppiness", "require_rigid",
           "cg_solver", "incidences", "prestress_stiffness"]

DAMPING_MODELS = MODELS

_Opt = PETSc.Mat.Option


def _touching(packing):
    """Contacts with a particle owned here (i, j, n, r, in (i, j) order), checked.

    Collective: raises InputError on every rank unless those with i owned
    here are exactly ``packing.contacts``.
    """
    sigma, comm = packing.attrs["diameter"], packing.comm
    x = np.asarray(packing.positions, dtype=np.float64)
    halo = Halo(comm, x, packing.box, sigma)
    xl = np.concatenate([x, halo.exchange(x)])
    gl = np.concatenate([packing.gid, halo.exchange(packing.gid)])
    pairs = PairList(xl, gl, len(x), packing.box, sigma)
    touching, d, r = pairs.contacts(xl, sigma)
    i, j, r = pairs.gid_a[touching], pairs.gid_b[touching], r[touching]
    own = (i >= packing.offset) & (i < packing.offset + len(x))
    expected = np.asarray(packing.contacts, dtype=np.int64).reshape(-1, 2)
    expected = expected[np.lexsort((expected[:, 1], expected[:, 0]))]
    same = np.array_equal(np.stack([i[own], j[own]], axis=1), expected)
    if not comm.allreduce(int(same), op=MPI.MIN):
        found, held = comm.allreduce(int(own.sum())), comm.allreduce(len(expected))
        raise InputError(
            f"the contacts recomputed from the positions (r < sigma = {sigma}), {found} of "
            f"them, are not packing.contacts ({held}): the positions or the diameter "
            "changed after the contacts were found")
    return i, j, d[touching] / r[:, None], r, own


def contact_geometry(packing):
    """(i, j, n (m, 3), r (m,)) of this rank's contacts, in (i, j) order (collective).

    Recomputed from the positions (through a Halo of cutoff sigma and a
    PairList); raises InputError on every rank if they are not ``packing.contacts``.
    """
    i, j, n, r, own = _touching(packing)
    return i[own], j[own], n[own], r[own]


def _create(comm, rows, cols, bsize, prefix):
    mat = PETSc.Mat().create(comm=comm)
    mat.setSizes(((rows, PETSc.DECIDE), (cols, PETSc.DECIDE)), bsize=bsize)
    mat.setType(PETSc.Mat.Type.AIJ)
    mat.setOptionsPrefix(prefix)
    mat.setFromOptions()
    return mat


def _kind(mat, prefix, allowed=("sbaij", "baij", "aij")):
    kind = mat.getType()
    family = next((f for f in ("sbaij", "baij", "aij") if f in kind), None)
    if family in allowed:
        return family
    mat.destroy()
    raise InputError(f"-{prefix}mat_type {kind} is not supported: use one of {', '.join(allowed)}")


def prestress_stiffness(r, k, sigma):
    """The transverse coefficient of the stressed K's contact blocks, ``-k (sigma - r) / r``:
    K_c = k n n^T + this (I - n n^T) (the unstressed H has none)."""
    return -k * (sigma - r) / r


def incidences(packing):
    """Each contact once per owned end: (p, q, n, r), p the owned particle, q its
    partner (global indices), sorted by (p, q), so every row lists its partners
    in the order of their global indices (collective)."""
    i, j, n, r, own_i = _touching(packing)
    lo, hi = packing.offset, packing.offset + len(packing.positions)
    own_j = (j >= lo) & (j < hi)
    p = np.concatenate([i[own_i], j[own_j]])
    q = np.concatenate([j[own_i], i[own_j]])
    order = np.lexsort((q, p))
    n = np.concatenate([n[own_i], n[own_j]])[order]
    r = np.concatenate([r[own_i], r[own_j]])[order]
    return p[order], q[order], n, r


def _pair_operator(packing, prefix, normal, transverse):
    """Sum over contacts of blocks -(normal n n^T + transverse (I - n n^T)).

    ``normal`` and ``transverse`` map the contact distances r to per-contact
    coefficients. Diagonal blocks are minus the sum of the row's others.
    """
    p, q, n, r = incidences(packing)
    lo, n_own = packing.offset, len(packing.positions)
    hi = lo + n_own
    nn = n[:, :, None] * n[:, None, :]
    b = -(normal(r)[:, None, None] * nn + transverse(r)[:, None, None] * (np.eye(3) - nn))
    del nn
    diag = np.zeros((n_own, 3, 3))
    np.subtract.at(diag, p - lo, b)  # sequential, in partner order
    rows = np.concatenate([p, np.arange(lo, hi)])
    cols = np.concatenate([q, np.arange(lo, hi)])
    vals = np.concatenate([b, diag])
    del b, diag

    mat = _create(packing.comm, 3 * n_own, 3 * n_own, 3, prefix)
    kind = _kind(mat, prefix)
    if kind == "sbaij":  # upper block triangle only
        keep = cols >= rows
        rows, cols, vals = rows[keep], cols[keep], vals[keep]
    inside = (cols >= lo) & (cols < hi)
    d = np.bincount(rows[inside] - lo, minlength=n_own)
    o = np.bincount(rows[~inside] - lo, minlength=n_own)
    if kind == "aij":
        d, o = np.repeat(3 * d, 3), np.repeat(3 * o, 3)
    mat.setPreallocationNNZ((d.astype(PETSc.IntType), o.astype(PETSc.IntType)))
    mat.setOption(_Opt.NEW_NONZERO_ALLOCATION_ERR, True)
    if kind == "sbaij":
        mat.setOption(_Opt.IGNORE_LOWER_TRIANGULAR, True)
    _set_block_csr(mat, lo, n_own, rows, cols, vals)
    mat.setOption(_Opt.SYMMETRIC, True)
    mat.setOption(_Opt.SYMMETRY_ETERNAL, True)
    nullspace = translation_nullspace(mat)
    mat.setNullSpace(nullspace)
    mat.setNearNullSpace(nullspace)
    nullspace.destroy()  # the matrix keeps its own reference
    return mat


def _set_block_csr(mat, lo, n_own, rows, cols, vals):
    """Insert 3 x 3 blocks (block rows and columns ``rows``, ``cols``, unique pairs; own
    block rows lo .. lo + n_own) as scalar CSR rows; assemble. The same CSR as
    :func:`_set_csr` of the blocks' entries, built from the blocks' order alone: at
    N = 512000 on 2 ranks the broadcast scalar (row, column, value) triples and their
    sort took 1.7 GB a rank, the whole of the assembly's peak."""
    order = np.lexsort((cols, rows))
    rows, cols, vals = rows[order], cols[order], vals[order]
    count = np.bincount(rows - lo, minlength=n_own)  # blocks per block row
    start = np.cumsum(count) - count
    j = np.arange(len(rows))
    s, k = start[rows - lo], count[rows - lo]
    scalar_cols = np.empty(9 * len(rows), dtype=PETSc.IntType)
    scalar_vals = np.empty(9 * len(rows))
    for a in range(3):  # scalar row 3 p + a holds, block after block, the blocks' row a
        at = 9 * s + 3 * (a * k + (j - s))
        for c in range(3):
            scalar_cols[at + c] = 3 * cols + c
            scalar_vals[at + c] = vals[:, a, c]
    indptr = np.zeros(3 * n_own + 1, dtype=PETSc.IntType)
    np.cumsum(np.repeat(3 * count, 3), out=indptr[1:])
    mat.setOption(_Opt.NO_OFF_PROC_ENTRIES, True)  # own rows only: no assembly messages
    mat.setValuesCSR(indptr, scalar_cols, scalar_vals)
    mat.assemble()


def _set_csr(mat, row0, n_rows, rows, cols, vals):
    """Insert scalar entries (any shape, broadcast together) into own rows; assemble."""
    rows, cols, vals = (a.ravel() for a in np.broadcast_arrays(rows, cols, vals))
    order = np.lexsort((cols, rows))
    mat.setOption(_Opt.NO_OFF_PROC_ENTRIES, True)  # own rows only: no assembly messages
    indptr = np.zeros(n_rows + 1, dtype=PETSc.IntType)
    np.cumsum(np.bincount(rows - row0, minlength=n_rows), out=indptr[1:])
    mat.setValuesCSR(indptr, cols[order].astype(PETSc.IntType), vals[order])
    mat.assemble()


def assemble_hessian(packing, stressed=False, prefix="granmpi_hessian_"):
    """The 3N x 3N Hessian H (or the stressed K) as a PETSc Mat (collective).

    Symmetric, the translation null space attached (also as near null space,
    for GAMG). The unstressed H is flagged SPD for CG/GAMG although it is only
    semi-definite: solve with it only on the complement of the translations.
    """
    k, sigma = packing.attrs["spring_constant"], packing.attrs["diameter"]
    transverse = (lambda r: prestress_stiffness(r, k, sigma)) if stressed else np.zeros_like
    mat = _pair_operator(packing, prefix, lambda r: np.full_like(r, k), transverse)
    if not stressed and mat.getType() != PETSc.Mat.Type.MPIBAIJ:  # 3.18 MPIBAIJ refuses MAT_SPD
        mat.setOption(_Opt.SPD, True)
    mat.setAttr("granmpi_stressed", bool(stressed))
    mat.setAttr("granmpi_max_force", packing.attrs.get("max_force"))  # named if K is not PSD
    return mat


class _ContactProduct:
    """The PETSc 'python' Mat context of :func:`contact_hessian`.

    Rows are computed by :func:`granmpi.kernels.contact_product` from this
    rank's incidences; the partners' positions on other ranks arrive by one
    PETSc scatter per product, overlapped with the rows that need none.
    """

    def __init__(self, comm, lo, n_own, p, q, n, k, b):
        owned = (q >= lo) & (q < lo + n_own)
        ghosts = np.unique(q[~owned])
        partner = np.where(owned, q - lo, n_own + np.searchsorted(ghosts, q))
        self.partner = partner.astype(np.int32 if n_own + len(ghosts) < 2**31 else np.int64)
        self.indptr = np.zeros(n_own + 1, dtype=np.int64)
        np.cumsum(np.bincount(p - lo, minlength=n_own), out=self.indptr[1:])
        self.nrm = np.ascontiguousarray(n, dtype=np.float64)
        self.k = float(k)
        self.b = np.ascontiguousarray(b, dtype=np.float64)
        far = np.zeros(n_own, dtype=bool)
        far[p[~owned] - lo] = True
        self.interior = np.flatnonzero(~far)  # rows whose partners are all owned
        self.boundary = np.flatnonzero(far)
        self.n_own = n_own
        self.ghost = PETSc.Vec().createSeq(3 * len(ghosts), comm=PETSc.COMM_SELF)
        self._x_ghost = self.ghost.getArray(readonly=True).reshape(-1, 3)
        template = PETSc.Vec().createMPI((3 * n_own, PETSc.DECIDE), comm=comm)
        index = PETSc.IS().createBlock(3, ghosts.astype(PETSc.IntType), comm=PETSc.COMM_SELF)
        self.scatter = PETSc.Scatter().create(template, index, self.ghost, None)
        index.destroy()
        template.destroy()

    def _apply(self, x, w, y):
        forward = PETSc.ScatterMode.FORWARD
        self.scatter.begin(x, self.ghost, PETSc.InsertMode.INSERT_VALUES, forward)
        xa = x.getArray(readonly=True).reshape(-1, 3)
        same = w is not None and w.handle == y.handle
        add = None if w is None or same else w.getArray(readonly=True).reshape(-1, 3)
        with y as ya:
            out = ya.reshape(-1, 3)
            if same:
                add = out
            args = (self.indptr, self.partner, self.nrm, self.k, self.b, xa, self._x_ghost, add)
            kernels.contact_product(*args, self.interior, out)
            self.scatter.end(x, self.ghost, PETSc.InsertMode.INSERT_VALUES, forward)
            kernels.contact_product(*args, self.boundary, out)

    def mult(self, mat, x, y):
        self._apply(x, None, y)

    def multAdd(self, mat, x, w, y):
        self._apply(x, w, y)

    multTranspose = mult  # symmetric

    def getDiagonal(self, mat, d):
        rows = np.repeat(np.arange(self.n_own), np.diff(self.indptr))
        nn = self.nrm * self.nrm
        vals = self.k * nn + (self.b[:, None] * (1.0 - nn) if len(self.b) else 0.0)
        diag = np.zeros((self.n_own, 3))
        np.add.at(diag, rows, vals)
        with d as da:
            da[:] = diag.ravel()

    def destroy(self, mat):
        if PETSc.Sys.isFinalized():  # collected at exit, after PETSc finalised
            return
        for obj in (self.scatter, self.ghost):
            obj.destroy()


def contact_hessian(packing, stressed=False):
    """H (or the stressed K) as a matrix-free PETSc Mat: products from the contacts.

    The same operator as :func:`assemble_hessian` (to rounding), of type
    'python': a product ``H x`` is a loop over each owned particle's contacts,
    ``sum_j k n_ij (n_ij . (x_i - x_j))`` (plus the transverse term for K), in
    the order of the partners' global indices, so it is bitwise the same on
    any number of ranks. It stores 28 bytes per contact end against more than
    108 for the 3 x 3 blocks of the assembled matrix, and is that much less
    memory traffic: the fast operator for time stepping (``docs/benchmarks/md.md``).
    It supports mult, multAdd, multTranspose and getDiagonal, not
    factorisation or GAMG (use the assembled matrix for modes and solves).
    Same sizes, attributes and null space as :func:`assemble_hessian`;
    collective; the caller destroys it.
    """
    k, sigma = packing.attrs["spring_constant"], packing.attrs["diameter"]
    p, q, n, r = incidences(packing)
    lo, n_own = packing.offset, len(packing.positions)
    # blocks -(k n n^T + b (I - n n^T)), b = -k (sigma - r) / r for K
    b = prestress_stiffness(r, k, sigma) if stressed else np.zeros(0)
    comm = packing.comm
    n_total = comm.allreduce(n_own)
    ctx = _ContactProduct(comm, lo, n_own, p, q, n, k, b)
    mat = PETSc.Mat().createPython(((3 * n_own, 3 * n_total), (3 * n_own, 3 * n_total)),
                                   ctx, comm=comm)
    mat.setUp()
    mat.setOption(_Opt.SYMMETRIC, True)
    nullspace = translation_nullspace(mat)
    mat.setNullSpace(nullspace)
    nullspace.destroy()
    mat.setAttr("granmpi_stressed", bool(stressed))
    return mat


def compatibility_matrix(packing, prefix="granmpi_compatibility_"):
    """A (M x 3N), ``H = k A^T A``; rows of the contacts owned here (collective)."""
    i, j, n, _ = contact_geometry(packing)
    lo, n_own = packing.offset, len(packing.positions)
    comm, m = packing.comm, len(i)
    row0 = comm.exscan(m) or 0
    mat = _create(comm, m, 3 * n_own, (1, 3), prefix)
    _kind(mat, prefix, allowed=("aij",))
    far = 3 * ((j < lo) | (j >= lo + n_own)).astype(np.int64)
    mat.setPreallocationNNZ(((6 - far).astype(PETSc.IntType), far.astype(PETSc.IntType)))
    mat.setOption(_Opt.NEW_NONZERO_ALLOCATION_ERR, True)
    cols = np.concatenate([3 * i[:, None] + np.arange(3), 3 * j[:, None] + np.arange(3)], axis=1)
    _set_csr(mat, row0, m, (row0 + np.arange(m))[:, None], cols, np.concatenate([n, -n], axis=1))
    return mat


def damping_factor(packing, eta_n, eta_t=0.0, prefix="granmpi_damping_factor_"):
    """C with ``C^T C`` the contact dashpots (M r x 3N, r = 1 or 3 rows a contact; collective).

    Row (c, 0) is ``sqrt(eta_n) n^T (e_i - e_j)``; with ``eta_t > 0`` rows (c, 1)
    and (c, 2) are ``sqrt(eta_t) t^T (e_i - e_j)`` for two unit tangents t
    orthogonal to n and to each other, so ``C^T C = sum_c (e_i - e_j)(e_i -
    e_j)^T (eta_n n n^T + eta_t (I - n n^T))``: the normal (``eta_n A^T A``) or
    tangential model's Gamma. ``C^T z`` for standard normal z has covariance
    ``C^T C``. Rows of the contacts owned here, in the order of A's.
    """
    i, j, n, _ = contact_geometry(packing)
    lo, n_own = packing.offset, len(packing.positions)
    comm, m = packing.comm, len(i)
    r = 3 if eta_t > 0 else 1
    dirs = [math.sqrt(eta_n) * n]
    if r == 3:
        axis = np.eye(3)[np.argmin(np.abs(n), axis=1)]  # the axis least along n
        t1 = np.cross(n, axis)
        t1 /= np.linalg.norm(t1, axis=1)[:, None]
        dirs += [math.sqrt(eta_t) * t1, math.sqrt(eta_t) * np.cross(n, t1)]
    vals = np.stack([np.concatenate([d, -d], axis=1) for d in dirs], axis=1).reshape(r * m, 6)
    row0 = r * (comm.exscan(m) or 0)
    mat = _create(comm, r * m, 3 * n_own, (1, 3), prefix)
    _kind(mat, prefix, allowed=("aij",))
    far = 3 * np.repeat((j < lo) | (j >= lo + n_own), r).astype(np.int64)
    mat.setPreallocationNNZ(((6 - far).astype(PETSc.IntType), far.astype(PETSc.IntType)))
    mat.setOption(_Opt.NEW_NONZERO_ALLOCATION_ERR, True)
    cols = np.concatenate([3 * i[:, None] + np.arange(3), 3 * j[:, None] + np.arange(3)], axis=1)
    _set_csr(mat, row0, r * m, (row0 + np.arange(r * m))[:, None], np.repeat(cols, r, axis=0),
             vals)
    return mat


def contact_laplacian(packing, prefix="granmpi_laplacian_"):
    """The contact-graph Laplacian L with 3 x 3 identity blocks (3N x 3N, collective).

    ``L_ij = -I_3`` for each contact (i, j) and ``L_ii = N_i I_3``, N_i the
    number of contacts of i: ``(L w)_i = sum_j (w_i - w_j)``, so that
    ``w_i . (L w)_i = N_i |w_i|^2 - sum_j w_i . w_j`` (the alignment Psi_i of
    :mod:`granmpi.observables`). Same layout, options and null space as H.
    """
    return _pair_operator(packing, prefix, np.ones_like, np.ones_like)


def translation_vectors(mat):
    """The 3 normalised uniform translations in the layout of a 3N operator.

    The caller owns (and destroys) the Vecs.
    """
    vectors = []
    for axis in range(3):
        v = mat.createVecs("right")
        with v as a:  # get and restore the array, so PETSc sees the change
            a[:] = 0.0
            a[axis::3] = 1.0 / math.sqrt(mat.getSize()[1] // 3)
        vectors.append(v)
    return vectors


def translation_nullspace(mat):
    """The 3 normalised uniform translations of a 3N operator, as a PETSc NullSpace."""
    vectors = translation_vectors(mat)
    nullspace = PETSc.NullSpace().create(constant=False, vectors=vectors, comm=mat.getComm())
    for v in vectors:
        v.destroy()
    return nullspace


class Destroyable:
    """Objects that own PETSc objects: ``destroy()`` destroys the attributes named in
    ``OWNED``, in that order, those not None, and sets them to None (collective, so
    the order is the same on every rank); ``with obj:`` calls it on leaving.

    A subclass's ``__init__`` that raises destroys what it had made (``destroy()``
    on the half-made object, before the error goes on): an object that was never
    returned cannot be destroyed by its caller, and left to the garbage collector
    its PETSc objects would outlive PETSc.
    """

    OWNED = ()

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        init = cls.__dict__.get("__init__")
        if init is None:
            return

        @functools.wraps(init)
        def __init__(self, *args, **kw):
            try:
                init(self, *args, **kw)
            except BaseException:
                try:
                    self.destroy()
                except Exception:  # a half-made object: the first error is the one to see
                    pass
                raise

        cls.__init__ = __init__

    def destroy(self):
        for name in self.OWNED:
            obj = getattr(self, name, None)
            if obj is not None:
                obj.destroy()
                setattr(self, name, None)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.destroy()


@dataclass
class Damping(Destroyable):
    """Gamma = scale * I + hessian_factor * H + matrix (matrix: None, or a Mat).

    For the tangential model ``matrix`` holds the normal dashpots too, so
    every model costs at most one MatMult. Destroy it (or use ``with``).
    """

    OWNED = ("matrix",)

    model: str
    scale: float
    hessian_factor: float
    matrix: object = None

    def __post_init__(self):
        if self.matrix is not None and self.hessian_factor:
            raise ValueError("a Damping holds either a matrix or a hessian_factor, not both")

    def mult(self, hessian, v, out):
        """out = Gamma v; ``hessian`` is the unstressed H (unused by stokes and tangential)."""
        if self.matrix is not None:
            self.matrix.mult(v, out)
            if self.scale:
                out.axpy(self.scale, v)
        elif self.hessian_factor:
            hessian.mult(v, out)
            out.axpby(self.scale, self.hessian_factor, v)  # out = scale v + factor H v
        else:
            out.axpby(self.scale, 0.0, v)  # beta = 0: out is not read


def damping_operator(model, hessian, packing, eta_s=ETA, eta_n=ETA, eta_t=0.0,
                     prefix="granmpi_damping_"):
    """The damping operator of ``model`` (collective for 'tangential').

    ``hessian`` must be the unstressed H for 'normal' and 'mixed' (it is not
    copied); parameters a model does not use are ignored. 'tangential' needs
    eta_t > 0. With the stressed K as ``hessian`` (``granmpi_stressed``),
    'normal' and 'mixed' get their normal dashpots ``(eta_n/k) H`` as a
    separate assembled matrix (Gamma no longer a multiple of the operator of
    the dynamics; collective).
    """
    if model not in DAMPING_MODELS:
        raise InputError(f"unknown damping model {model!r}: "
                         f"choose one of {', '.join(DAMPING_MODELS)}")
    for name, value in (("eta_s", eta_s), ("eta_n", eta_n), ("eta_t", eta_t)):
        if not (isinstance(value, (int, float, np.integer, np.floating))
                and math.isfinite(value) and value >= 0):
            raise InputError(f"{name} must be a non-negative finite number, got {value!r}")
    k = packing.attrs["spring_constant"]
    if model in ("normal", "mixed") and hessian is None:
        raise InputError(f"the {model} damping model needs the Hessian")
    if model in ("normal", "mixed") and hessian.getAttr("granmpi_stressed"):
        matrix = _pair_operator(packing, prefix, lambda r: np.full_like(r, eta_n),
                                np.zeros_like)
        return Damping(model, float(eta_s) if model == "mixed" else 0.0, 0.0, matrix)
    if model == "stokes":
        return Damping(model, float(eta_s), 0.0)
    if model == "normal":
        return Damping(model, 0.0, eta_n / k)
    if model == "mixed":
        return Damping(model, float(eta_s), eta_n / k)
    if eta_t <= 0:
        raise InputError(f"eta_t must be positive for the tangential damping model, got {eta_t!r}")
    matrix = _pair_operator(packing, prefix, lambda r: np.full_like(r, eta_n),
                            lambda r: np.full_like(r, eta_t))
    return Damping(model, 0.0, 0.0, matrix)


def cg_solver(mat, prefix, rtol=1e-10, max_it=20_000):
    """A PETSc CG solver with a GAMG preconditioner for ``mat`` (collective).

    For H (singular, with its translation null space attached) the right-hand
    sides must be orthogonal to the translations. Options under ``prefix``
    (``-PREFIXksp_type``, ``-PREFIXpc_type hypre``, ...) apply last. The
    caller destroys it.
    """
    ksp = PETSc.KSP().create(comm=mat.getComm())
    ksp.setOperators(mat)
    ksp.setType(PETSc.KSP.Type.CG)
    ksp.getPC().setType(PETSc.PC.Type.GAMG)
    ksp.setTolerances(rtol=rtol, atol=0.0, max_it=max_it)
    ksp.setOptionsPrefix(prefix)
    ksp.setFromOptions()
    return ksp


def floppiness(packing, min_contacts=4):
    """(particles with fewer than ``min_contacts`` contacts, clusters of the contact graph).

    A rigid packing has (0, 1): a rattler or a cluster detached from the rest
    adds zero modes to H beyond the three translations. Collective; the
    contact list is gathered on rank 0 (16 bytes a contact).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    comm = packing.comm
    parts = comm.gather(np.asarray(packing.contacts, dtype=np.int64).reshape(-1, 2), root=0)
    result = None
    if comm.Get_rank() == 0:
        c = np.concatenate(parts) if parts else np.zeros((0, 2), np.int64)
        counts = np.bincount(c.ravel(), minlength=packing.n)
        graph = coo_matrix((np.ones(len(c)), (c[:, 0], c[:, 1])), shape=(packing.n,) * 2)
        n_comp = connected_components(graph, directed=False)[0] if packing.n else 0
        result = (int((counts < min_contacts).sum()), int(n_comp))
    return comm.bcast(result, root=0)


def require_rigid(packing, what):
    """InputError (on every rank) unless the contact network is free of floppy parts."""
    low, clusters = floppiness(packing)
    if low or clusters > 1:
        raise InputError(
            f"{what} needs a rigid contact network, but {low} particles have fewer than 4 "
            f"contacts and the contact graph has {clusters} clusters: the Hessian has zero "
            "modes beyond the translations (rattlers, detached clusters), along which the "
            "noise drives an unbounded random walk; remove them first (granmpi pack --from "
            "FILE --min-contacts 4)")


def to_dense(mat):
    """The whole of a PETSc Mat as a numpy array on every rank (collective; small only)."""
    n_rows, n_cols = mat.getSize()
    if max(n_rows, n_cols) > DENSE_LIMIT:
        raise InputError(f"to_dense refuses a {n_rows} x {n_cols} matrix: more than "
                         f"{DENSE_LIMIT} rows or columns")
    full = mat.convert(PETSc.Mat.Type.AIJ) if "sbaij" in mat.getType() else mat
    lo, hi = full.getOwnershipRange()
    indptr, cols, vals = full.getValuesCSR()
    if full is not mat:
        full.destroy()
    rows = lo + np.repeat(np.arange(hi - lo), np.diff(indptr))
    comm = mat.getComm().tompi4py()
    dense = np.zeros((n_rows, n_cols))
    for r, c, v in comm.allgather((rows, cols, vals)):
        dense[r, c] = v
    return dense


@contextmanager
def destroying(*objects):
    """``with destroying(a, b) as (a, b):`` destroys a, then b, on leaving."""
    try:
        yield objects[0] if len(objects) == 1 else objects
    finally:
        for obj in objects:
            if obj is not None:
                obj.destroy()

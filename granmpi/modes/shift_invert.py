"""The shifted operator H - sigma I: its sparse Cholesky factor and block solves.

Every shift-and-invert method uses the same shift, a small negative sigma
(:func:`shift_target`), so that H - sigma I is positive definite despite the
zero modes (the translations) and a Cholesky factorisation exists. The factor
is CHOLMOD's (SuiteSparse, its own fill-reducing ordering) on one rank, the
fastest here, and MUMPS on several (:func:`factor_package`).

granmpi's block methods apply (H - sigma I)^-1 to a whole block at once (one
``matSolve``): a triangular solve reads the whole factor, so a block of 8 to
16 columns costs what a few single solves cost. On several ranks the factor is
*redundant*: every rank gathers the matrix, factors it whole and solves a share
of each block's columns (:class:`SplitColumnSolves`), because Debian's
distributed factorisation (MUMPS with PORD only) is slower than CHOLMOD's on
one rank. The same KSP with one GAMG V-cycle instead of the factor is the
preconditioner of ``lobpcg-amg``. Every KSP has the options prefix
``granmpi_st_``.
"""

import time

import numpy as np
from petsc4py import PETSc

from ..errors import InputError
from .blocks import dense_mat, from_dense_mat
from .constants import PREFIX, REDUNDANT_FACTOR

__all__ = ["shift_target", "factor_package", "shifted_ksp", "shifted_solves", "gather_matrix",
           "SplitColumnSolves", "DeferredSolves"]


def shift_target(threshold):
    """The shift sigma of every shift-and-invert method: small and negative, so that
    H - sigma I is positive definite despite the zero modes."""
    return -max(threshold, 1e-12) * 1e3


def factor_package(comm):
    """CHOLMOD (SuiteSparse, nested-dissection/AMD orderings) on one rank, else MUMPS."""
    if comm.Get_size() == 1 and PETSc.Sys.hasExternalPackage("suitesparse"):
        return "cholmod"
    if PETSc.Sys.hasExternalPackage("mumps"):
        return "mumps"
    return "petsc"


def shifted_ksp(comm, H, sigma, redundant, factor=True):
    """A KSP (prefix ``granmpi_st_``, options read, not set up) for H - sigma I: a sparse
    Cholesky factorisation (``factor``) or one GAMG V-cycle; with ``redundant``, of the
    whole matrix gathered on every rank. Returns (ksp, shifted, gathered) to destroy."""
    shifted = H.duplicate(copy=True)
    shifted.shift(-sigma)
    near = H.getNearNullSpace()
    if near:
        shifted.setNearNullSpace(near)
    ksp = PETSc.KSP().create(PETSc.COMM_SELF if redundant else comm)
    gathered = None
    ksp.setOptionsPrefix(PREFIX + "st_")
    if redundant:
        gathered = gather_matrix(comm, shifted)
        ksp.setOperators(gathered)
    else:
        ksp.setOperators(shifted)
    ksp.setType(PETSc.KSP.Type.PREONLY)
    pc = ksp.getPC()
    if factor:
        pc.setType(PETSc.PC.Type.CHOLESKY)
        pc.setFactorSolverType(factor_package(PETSc.COMM_SELF if redundant else comm))
    else:
        pc.setType(PETSc.PC.Type.GAMG)
    ksp.setFromOptions()
    return ksp, shifted, gathered


def shifted_solves(comm, H, ksp, redundant, method):
    """Block solves r -> (H - sigma I)^-1 r (or V-cycles) with a set-up :func:`shifted_ksp`:
    (apply_t, factored)."""
    pc = ksp.getPC()
    n_global = H.getSize()[0]
    lo, hi = H.getOwnershipRange()
    factored = pc.getType() in ("cholesky", "lu")
    solve = pc.getFactorMatrix().matSolve if factored else pc.matApply
    if not redundant:
        return _distributed_solves(comm, solve, n_global), factored
    if not factored:
        raise InputError(f"{method} on several ranks needs a factorisation "
                         f"(-{PREFIX}st_pc_type cholesky), got {pc.getType()}")
    return SplitColumnSolves(comm, lo, hi, n_global, solve), factored


def _distributed_solves(comm, solve, n_global):
    """Block solves r -> (H - sigma I)^-1 r with a distributed factor's ``matSolve``."""

    def apply_t(r):
        b = dense_mat(comm, r, n_global)
        y = dense_mat(comm, np.zeros_like(r), n_global)
        solve(b, y)
        out = from_dense_mat(y)
        b.destroy()
        y.destroy()
        return out

    return apply_t


def gather_matrix(comm, mat):
    """The whole of a distributed AIJ matrix on every rank, as a sequential matrix (collective)."""
    n = mat.getSize()[0]
    indptr, indices, values = mat.getValuesCSR()
    nnz = comm.allgather(len(values))
    all_indices = np.empty(sum(nnz), dtype=indices.dtype)
    all_values = np.empty(sum(nnz), dtype=values.dtype)
    comm.Allgatherv(indices, [all_indices, nnz])
    comm.Allgatherv(values, [all_values, nnz])
    counts = np.array(comm.allgather(len(indptr) - 1))
    row_nnz = np.empty(counts.sum(), dtype=indptr.dtype)
    comm.Allgatherv(np.diff(indptr).astype(indptr.dtype), [row_nnz, list(counts)])
    full_ptr = np.zeros(n + 1, dtype=indptr.dtype)
    np.cumsum(row_nnz, out=full_ptr[1:])
    seq = PETSc.Mat().createAIJ(size=(n, n), bsize=mat.getBlockSize(),
                                csr=(full_ptr, all_indices, all_values), comm=PETSc.COMM_SELF)
    seq.setOption(PETSc.Mat.Option.SYMMETRIC, True)
    seq.setOption(PETSc.Mat.Option.SPD, True)
    return seq


class SplitColumnSolves:
    """Block solves with a redundant factor: each rank solves a share of the columns.

    The block (rows distributed) is transposed by one Alltoallv into whole
    columns, each rank solves its columns with its own (sequential) factor,
    and a second Alltoallv brings the rows back.
    """

    def __init__(self, comm, lo, hi, n_global, solve):
        self.comm, self.solve, self.n = comm, solve, n_global
        self.ranges = comm.allgather((lo, hi))

    def __call__(self, r):
        comm, size, rank = self.comm, self.comm.Get_size(), self.comm.Get_rank()
        m = r.shape[1]
        bounds = [m * q // size for q in range(size + 1)]
        mine = bounds[rank + 1] - bounds[rank]
        rows = [b - a for a, b in self.ranges]
        send = np.concatenate([r[:, bounds[q]:bounds[q + 1]].ravel(order="F") for q in range(size)])
        send_counts = [r.shape[0] * (bounds[q + 1] - bounds[q]) for q in range(size)]
        recv_counts = [rows[q] * mine for q in range(size)]
        recv = np.empty(sum(recv_counts))
        comm.Alltoallv([send, send_counts], [recv, recv_counts])
        full = np.empty((self.n, mine), order="F")
        at = 0
        for q, (a, b) in enumerate(self.ranges):
            full[a:b] = recv[at:at + recv_counts[q]].reshape((b - a, mine), order="F")
            at += recv_counts[q]
        if mine:
            bmat = PETSc.Mat().createDense((self.n, mine), array=full.ravel(order="F"),
                                           comm=PETSc.COMM_SELF)
            ymat = PETSc.Mat().createDense((self.n, mine), comm=PETSc.COMM_SELF)
            ymat.setUp()
            self.solve(bmat, ymat)
            full = np.array(ymat.getDenseArray(), order="F", copy=True)
            bmat.destroy()
            ymat.destroy()
        send = np.concatenate([full[a:b].ravel(order="F") for a, b in self.ranges])
        recv = np.empty(r.shape[0] * m)
        comm.Alltoallv([send, recv_counts], [recv, send_counts])
        out = np.empty_like(r)
        at = 0
        for q in range(size):
            k = bounds[q + 1] - bounds[q]
            out[:, bounds[q]:bounds[q + 1]] = recv[at:at + r.shape[0] * k].reshape(
                (r.shape[0], k), order="F")
            at += r.shape[0] * k
        return out


class DeferredSolves:
    """Block solves with (H - sigma I)^-1, the factor made at the first call: the check
    and refinement of ``chebyshev`` need them only on a near-degenerate spectrum."""

    def __init__(self, comm, H, sigma, logger=None):
        self.comm, self.H, self.sigma, self.logger = comm, H, sigma, logger
        self.redundant = comm.Get_size() > 1 and REDUNDANT_FACTOR
        self.objects, self.apply = (), None
        self.seconds = 0.0

    def __call__(self, r):
        if self.apply is None:
            start = time.perf_counter()
            ksp, shifted, gathered = shifted_ksp(self.comm, self.H, self.sigma, self.redundant)
            self.objects = (ksp, shifted, gathered)
            ksp.setUp()
            apply_t, factored = shifted_solves(self.comm, self.H, ksp, self.redundant,
                                               "chebyshev")
            if not factored:
                raise InputError("chebyshev's check needs a factorisation "
                                 f"(-{PREFIX}st_pc_type cholesky), got {ksp.getPC().getType()}")
            self.apply = apply_t
            self.seconds = time.perf_counter() - start
            if self.logger:
                self.logger.info("modes check: factored H - sigma I for its block solves in "
                                 "%.3g s", self.seconds)
        return self.apply(r)

    def destroy(self):
        for obj in self.objects:
            if obj is not None:
                obj.destroy()

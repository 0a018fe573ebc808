"""Blocks of vectors as numpy arrays of this rank's rows, and their PETSc plumbing.

granmpi's own eigensolvers (:mod:`~granmpi.modes.lobpcg`,
:mod:`~granmpi.modes.krylov`) work on blocks of columns held as numpy arrays
(n_own, m) rather than on PETSc Vecs: a product with H or a triangular solve
then acts on the whole block at once (one ``MatMatMult``, one ``matSolve``),
which reads the matrix or the factor once for m columns, and every global
inner product is one ``Allreduce`` of a small matrix. This module holds what
they share: global Gram matrices, column norms and SVQB orthonormalisation;
block products with H; the translations as columns; a start block that
depends on the global row only (so a solve is the same on any rank count);
and the true residuals of a set of eigenpairs.
"""

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from ..operators import translation_vectors

__all__ = ["DROP", "gram", "svqb", "column_norms", "symmetric", "dense_mat", "from_dense_mat",
           "h_products", "deterministic_block", "translation_columns", "block_residuals",
           "true_residuals"]

DROP = 1e-12  # SVQB: directions with relative Gram eigenvalue below this are dropped
# columns per block product when residuals are recomputed: a product of 16 columns runs
# near the rate of 64 and, at N = 512000 on 2 ranks, holds 3 x 98 MB instead of 3 x 393 MB
RESIDUAL_CHUNK = 16


def gram(comm, a, b):
    """The global a^T b of two blocks of rows (collective)."""
    g = a.T @ b
    comm.Allreduce(MPI.IN_PLACE, g, op=MPI.SUM)
    return g


def svqb(comm, v, hv=None):
    """Orthonormalise the columns of v (and apply the same map to hv); drops dependent ones."""
    if v.shape[1] == 0:
        return v, hv
    g = gram(comm, v, v)
    d = np.sqrt(np.maximum(np.diag(g), np.finfo(float).tiny))
    g = g / d[:, None] / d[None, :]
    w, u = np.linalg.eigh(0.5 * (g + g.T))
    keep = w > DROP * w.max()
    s = (u[:, keep] / np.sqrt(w[keep])) / d[:, None]
    return v @ s, (None if hv is None else hv @ s)


def column_norms(comm, r):
    """The global 2-norm of each column of r (collective)."""
    s = np.einsum("ij,ij->j", r, r)
    comm.Allreduce(MPI.IN_PLACE, s, op=MPI.SUM)
    return np.sqrt(s)


def symmetric(a):
    """The symmetric part of a small matrix."""
    return 0.5 * (a + a.T)


def dense_mat(comm, block, n_global):
    """A PETSc dense matrix (n_global, m) on this rank's rows of ``block``."""
    a = np.asfortranarray(block)
    return PETSc.Mat().createDense(((a.shape[0], n_global), (PETSc.DECIDE, a.shape[1])),
                                   array=a.ravel(order="F"), comm=comm)


def from_dense_mat(mat):
    """This rank's rows of a PETSc dense matrix, as a numpy array."""
    return np.array(mat.getDenseArray(), order="C", copy=True)


def h_products(comm, H):
    """Block products x -> H x of this rank's rows (one MatMatMult; collective)."""
    n_global = H.getSize()[0]

    def apply_h(x):
        b = dense_mat(comm, x, n_global)
        c = H.matMult(b)
        out = from_dense_mat(c)
        b.destroy()
        c.destroy()
        return out

    return apply_h


def deterministic_block(lo, hi, count):
    """A start block that depends on the global row only (the same on any rank count)."""
    g = np.arange(lo, hi, dtype=np.float64)[:, None]
    j = np.arange(count, dtype=np.float64)[None, :]
    v = np.sin(g * 12.9898 + (j + 1.0) * 78.233) * 43758.5453
    return v - np.floor(v) - 0.5


def translation_columns(H):
    """This rank's rows of the three orthonormal translations, as the columns of an array."""
    translations = translation_vectors(H)
    constraints = np.stack([v.getArray().copy() for v in translations], axis=1)
    for v in translations:
        v.destroy()
    return constraints


def block_residuals(comm, apply_h, values, vectors):
    """True residuals ||H e - lambda e|| of the pairs (rows of ``vectors``): one block
    product per RESIDUAL_CHUNK pairs (collective)."""
    squares = np.empty(len(values))
    for at in range(0, len(values), RESIDUAL_CHUNK):  # the pairs are global: same on every rank
        part = slice(at, at + RESIDUAL_CHUNK)
        x = np.ascontiguousarray(vectors[part].T)
        r = apply_h(x) - x * values[part]
        squares[part] = np.einsum("ij,ij->j", r, r)
    comm.Allreduce(MPI.IN_PLACE, squares, op=MPI.SUM)
    return np.sqrt(squares)


def true_residuals(H, values, vectors):
    """True residuals ||H e - lambda e|| of local eigenvector rows (collective): one
    block product with H per RESIDUAL_CHUNK pairs."""
    comm = H.getComm().tompi4py()
    return block_residuals(comm, h_products(comm, H), values, vectors)

"""Distributed block Krylov-Schur (thick-restart block Lanczos) for shift-and-invert.

The lowest eigenpairs of a symmetric H from the largest ones of the operator
A = (H - sigma I)^-1, applied to a whole block at once: with a sparse
Cholesky factor a block triangular solve of 8 to 16 columns costs what 2.5 to
4 single solves cost (the factor is read once for the whole block, and a
single solve runs at memory bandwidth), while SLEPc's Krylov-Schur applies A
one vector at a time.

The method (Stewart, SIAM J. Matrix Anal. Appl. 23, 601, 2001; Zhou and Saad,
Math. Comput. 77, 2321, 2008, for the block form): an orthonormal basis V of
this rank's rows, expanded a block Q at a time by W = A Q, orthogonalised
against the constraints and the whole of V twice (classical block Gram-Schmidt
with reorthogonalisation), so that the Krylov decomposition

    A V = V T + Q_next B E^T       (T = V^T A V, symmetric; E: the last block)

holds; T is filled from the Gram-Schmidt coefficients. Rayleigh-Ritz on T
gives the Ritz pairs (theta, y = V s), and their residuals follow from the
decomposition without touching V: A y - theta y = Q_next B (E^T s), so

    H y - lambda y = -(H - sigma I) Q_next B (E^T s) / theta,  lambda = sigma + 1 / theta,

which is a product of H with the b columns of Q_next only: the true residual
of every Ritz pair at the cost of one block product. When the basis is full, the
``keep`` Ritz vectors of the largest theta are kept (V <- V S_keep, T <- diag
theta_keep) and the expansion goes on from Q_next: the thick restart. The
solve ends when the ``nev`` wanted pairs have ||H y - lambda y|| <= tol lambda.

The same decomposition serves other operators A with the lowest eigenvalues of H
as its largest (the ``transform`` argument): -H, a plain block Lanczos whose
Krylov residual is the true one, and a Chebyshev polynomial filter of H
(:class:`Chebyshev`), whose tests multiply the wanted Ritz vectors by H and take
their Rayleigh quotients as the eigenvalues (:mod:`granmpi.modes.chebyshev`).

A block of b columns finds up to b copies of an exactly degenerate eigenvalue
from a start that has components in all of them (a crystal's shells can hold
more; :mod:`granmpi.modes.checked` checks for missed copies after this solver).
"""

import numpy as np
from mpi4py import MPI

from .blocks import column_norms, gram, svqb

__all__ = ["block_krylov_schur", "KrylovResult", "ShiftInvert", "Negated", "Chebyshev"]

# the true residuals (one product of H with the block q) are computed at most every
# TEST_EVERY blocks, or sooner when the Krylov residuals, times each pair's ratio of true to
# Krylov residual at the last test, predict every wanted pair within PREDICT tol
TEST_EVERY = 4
PREDICT = 2.0
# a new column whose norm fell below this fraction in the Gram-Schmidt lies in the basis
DEPENDENT = 1e-12
# rows per slab of the restart's V S_keep, done in place: no second basis-sized array
ROW_CHUNK = 32768
# Ritz vectors formed (one pass over the basis) and multiplied by H per chunk in a test of
# the Chebyshev filter's pairs (N = 512000 on 2 ranks: 4 x 49 MB a rank)
TEST_CHUNK = 8


class KrylovResult:
    def __init__(self, values, vectors, residuals, restarts, applications, products,
                 converged):
        self.values = values          # the nev lowest eigenvalues of H found, ascending
        self.vectors = vectors        # their Ritz vectors (n_own, nev)
        self.residuals = residuals    # ||H y - lambda y|| from the Krylov decomposition
        self.restarts = restarts
        self.applications = applications  # columns through A
        self.products = products          # columns multiplied by H
        self.converged = converged        # leading pairs within tol


def _orthonormal_block(comm, w, basis, constraints):
    """w made orthogonal to the constraints and the basis (twice) and orthonormal.

    Returns (q, coefficients of basis, r) with w = basis c + q r (c's rows: the basis
    columns), q (n_own, <= b): columns dependent on the basis are dropped."""
    c = np.zeros((basis.shape[1], w.shape[1]))
    before = column_norms(comm, w)
    for _ in range(2):
        if constraints is not None and constraints.shape[1]:
            w = w - constraints @ gram(comm, constraints, w)
        if basis.shape[1]:
            d = gram(comm, basis, w)
            w = w - basis @ d
            c += d
    # columns that were in the span to rounding carry no new direction: an exhausted space
    w = np.where(column_norms(comm, w) > DEPENDENT * before, 1.0, 0.0) * w
    # w = q r by SVQB twice (the second mends the first's rounding): r = q^T w
    q, _ = svqb(comm, w)
    q, _ = svqb(comm, q)
    r = gram(comm, q, w)
    return q, c, r


class ShiftInvert:
    """A = (H - sigma I)^-1: lambda = sigma + 1 / theta, and the true residual of a Ritz pair
    from one product of H with the next block, H y - lambda y = -(H - sigma I) q c / theta
    (c = r E^T s, the pair's coefficients of q)."""

    free = False  # a residual test costs a block product

    def __init__(self, sigma, apply_h):
        self.sigma, self.apply_h = sigma, apply_h

    def eigenvalues(self, theta):
        return self.sigma + 1.0 / theta

    def test(self, comm, ritz, q, coupling, theta):
        """(lambda, ||H y - lambda y||, columns multiplied by H) of the wanted pairs."""
        hq = self.apply_h(q) - self.sigma * q
        return (self.eigenvalues(theta), column_norms(comm, hq @ coupling) / np.abs(theta),
                q.shape[1])


class Negated:
    """A = -H (a plain block Lanczos on H, lowest first): lambda = -theta, and
    H y - lambda y = -(A y - theta y) = -q c, so the true residual is ||c||, free
    (q is orthonormal; c = r E^T s)."""

    free = True

    @staticmethod
    def eigenvalues(theta):
        return -theta

    def test(self, comm, ritz, q, coupling, theta):
        return -theta, np.sqrt(np.einsum("ij,ij->j", coupling, coupling)), 0


class Chebyshev:
    """A = T_d((c - H) / e), c = (cut + upper) / 2, e = (upper - cut) / 2: a Chebyshev
    polynomial of degree d in H that stays within [-1, 1] on [cut, upper] and grows as
    cosh(d arccosh(x)) below the cut, so the lowest eigenvalues become the largest and
    best separated ones of A (a polynomial filter: d products with H per column).

    ``upper`` must bound the spectrum of H from above (above it |T_d| grows again).
    lambda = c - e cosh(arccosh(theta) / d) for theta > 1; a test multiplies the
    wanted Ritz vectors by H and returns their Rayleigh quotients and true residuals.
    """

    free = False

    def __init__(self, apply_h, cut, upper, degree):
        if not 0 < cut < upper or degree < 1:
            raise ValueError(f"a Chebyshev filter needs 0 < cut < upper and degree >= 1, got "
                             f"cut {cut}, upper {upper}, degree {degree}")
        self.apply_h, self.degree = apply_h, int(degree)
        self.centre, self.half = 0.5 * (upper + cut), 0.5 * (upper - cut)

    def __call__(self, x):
        """T_d((c - H) / e) x by the three-term recurrence (d products with H)."""
        scale = 1.0 / self.half
        prev, cur = x, scale * (self.centre * x - self.apply_h(x))
        for _ in range(self.degree - 1):
            prev, cur = cur, 2.0 * scale * (self.centre * cur - self.apply_h(cur)) - prev
        return cur

    def eigenvalues(self, theta):
        x = np.cosh(np.arccosh(np.maximum(theta, 1.0)) / self.degree)
        return self.centre - self.half * x

    def test(self, comm, ritz, q, coupling, theta):
        """``ritz(columns)``: those Ritz vectors; taken TEST_CHUNK at a time, so the test
        holds a few times that many columns beyond the basis."""
        want, step = len(theta), TEST_CHUNK
        lam, res = np.empty(want), np.empty(want)
        for at in range(0, want, step):
            part = slice(at, min(at + step, want))
            y = ritz(part)
            hy = self.apply_h(y)
            sums = np.stack([np.einsum("ij,ij->j", y, hy), np.einsum("ij,ij->j", y, y)])
            comm.Allreduce(MPI.IN_PLACE, sums, op=MPI.SUM)
            lam[part] = sums[0] / sums[1]
            res[part] = column_norms(comm, hy - y * lam[part])
        return lam, res, want


def block_krylov_schur(comm, apply_a, transform, start, nev, tol, max_columns, keep,
                       max_restarts, constraints=None, monitor=None):
    """The ``nev`` lowest eigenpairs of H, from the largest ones of A (collective).

    A is (H - sigma I)^-1 (``transform`` a :class:`ShiftInvert`), -H (a
    :class:`Negated`) or a Chebyshev filter of H (a :class:`Chebyshev`, which is also
    its ``apply_a``); ``apply_a`` maps a block (n_own, m) to a block (n_own, m);
    ``start`` (n_own, b) is the first block (its column count is the block size);
    ``constraints`` (n_own, c), orthonormal and invariant under A (the translations),
    is kept out of the space. The basis holds at most ``max_columns`` columns, and
    ``keep`` Ritz vectors are kept at a restart. A pair has converged when
    ||H y - lambda y|| <= tol lambda. Returns a :class:`KrylovResult`.
    """
    x = np.array(start, dtype=np.float64)
    if constraints is not None and constraints.shape[1]:
        x = x - constraints @ gram(comm, constraints, x)
    q, _ = svqb(comm, x)
    q, _ = svqb(comm, q)
    b = q.shape[1]
    n_own = q.shape[0]
    if not nev <= keep < max_columns:
        raise ValueError(f"block Krylov-Schur needs nev <= keep < max_columns, "
                         f"got nev {nev}, keep {keep}, max_columns {max_columns}")
    v = np.empty((n_own, max_columns + b), order="F")  # column blocks contiguous
    t = np.zeros((max_columns + b, max_columns + b))
    m = 0
    applications = products = restarts = 0
    ratio, since = None, 0
    while True:
        # expand by one block: one block solve
        k = q.shape[1]
        v[:, m:m + k] = q
        w = apply_a(q)
        applications += k
        q, c, r = _orthonormal_block(comm, w, v[:, :m + k], constraints)
        t[:m + k, m:m + k] = c
        t[m:m + k, :m + k] = c.T
        lo, m = m, m + k
        full = m + b > max_columns or not q.shape[1]
        if m < nev + b and not full:
            continue
        # Rayleigh-Ritz, largest theta first
        theta, s = np.linalg.eigh(0.5 * (t[:m, :m] + t[:m, :m].T))
        theta, s = theta[::-1].copy(), np.ascontiguousarray(s[:, ::-1])  # BLAS needs + strides
        lam = transform.eigenvalues(theta)
        want = min(nev, m)
        # A y - theta y = q r (E^T s): the coefficients of q for every Ritz pair, and
        # ||A y - theta y|| = ||coefficients|| (q is orthonormal)
        coupling = r[:q.shape[1]] @ s[lo:m, :want]
        estimate = np.sqrt(np.einsum("ij,ij->j", coupling, coupling))
        since += 1
        if (not transform.free and ratio is not None and not full and since < TEST_EVERY
                and np.any(estimate * ratio > PREDICT * tol * np.abs(lam[:want]))):
            continue  # the true residuals, predicted from the last test, are not there yet
        since = 0
        if q.shape[1]:
            lam[:want], res, used = transform.test(
                comm, lambda part: v[:, :m] @ s[:, part], q, coupling, theta[:want])
            products += used
        else:  # an invariant subspace: the Ritz pairs are exact
            res = np.zeros(want)
        # ||H y - lambda y|| / ||A y - theta y||, per pair: the prediction's factor
        ratio = res / np.maximum(estimate, np.finfo(float).tiny)
        done = res <= tol * np.abs(lam[:want])
        converged = int(np.argmin(np.append(done, False)))
        if monitor:
            monitor(restarts, lam[:want], res, converged)
        if converged >= nev or not q.shape[1] or (full and restarts >= max_restarts):
            break
        if full:
            # thick restart: keep the `keep` Ritz vectors of the largest theta; their
            # coupling to q (A Y = Y Theta + q (r E^T S)) enters T when q is expanded, as
            # the Gram-Schmidt coefficients of A q against Y
            restarts += 1
            kept = min(keep, m)
            for rows in range(0, n_own, ROW_CHUNK):  # in place, a slab of rows at a time
                slab = slice(rows, rows + ROW_CHUNK)
                v[slab, :kept] = v[slab, :m] @ s[:, :kept]
            t[:] = 0.0
            t[:kept, :kept] = np.diag(theta[:kept])
            m = kept
    order = np.argsort(lam[:want])
    y = v[:, :m] @ s[:, :want][:, order]
    return KrylovResult(lam[:want][order].copy(), y, res[order].copy(), restarts, applications,
                        products, converged)

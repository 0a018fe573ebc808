"""The stationary covariance of a damped linear oscillator network, in its modes.

``m a'' + g a' + diag(kappa) a = f`` with ``<f(t) f(s)^T> = 2 B I delta(t - s)``,
kappa > 0 the eigenvalues of the stiffness (K in its eigenbasis) and g the
symmetric positive-definite damping in the same basis: the stressed
linearisation under contact damping, where g is not diagonal because Gamma
does not commute with K. The covariance ``S = [[X, Y], [Y^T, Z]]`` of (a, a')
solves the Lyapunov equation ``A S + S A^T + D = 0`` of order 2n,

    A = [[0, I], [-kappa / m, -g / m]],   D = diag(0, 2 B / m^2 I).

LAPACK's Bartels-Stewart solve (``scipy.linalg.solve_continuous_lyapunov``)
costs a real Schur form of order 2n and a triangular Sylvester sweep: about
10 minutes at n = 3000 on one core, hours at n = 6000. :func:`modal_lyapunov`
uses the second-order structure instead (m = 1 below; the mass is scaled out).
The uu block of the equation says ``Y + Y^T = 0``, the uv block ``Z = X kappa +
Y g``; what remains, for X symmetric and Y antisymmetric, is

    (a)  X kappa - kappa X + Y g + g Y = 0              (antisymmetric: Z symmetric)
    (b)  Y kappa - kappa Y - g Z - Z g = -2 B I         (symmetric: the vv block)
         Z = sym(X kappa + Y g),

n^2 unknowns, and one application costs two products of n x n matrices (``g Y
= -(Y g)^T``, ``g Z = (Z g)^T``). With g replaced by its diagonal d (each mode's
own damping, the commuting surrogate) the equations split into one 2 x 2
system per pair i < j and one equation per i (``X_ii = B / (d_i kappa_i)``):
this exact inverse of the diagonal part is the preconditioner of a GMRES
solve. Each 2 x 2 block is the cross-covariance operator of two independent
damped oscillators, whose eigenvalues are sums of theirs (negative real
parts for d > 0): it is never singular. Because a mode's own damping is most
of what it feels, GMRES converges in 8 to 15 iterations for the normal and
mixed damping of jammed packings (about 30 for the tangential one) at every
size tried (n = 600 to 6000): 8.7 times faster than Bartels-Stewart at n =
1500, and the gap grows as n. The result is checked on the equations
themselves: the largest entry of the residual of (a) and (b) over 2 B/m^2
(``LYAPUNOV_RESIDUAL``); a solve that does not reach it falls back to
Bartels-Stewart (``method`` in the returned info says which ran).

Memory: about (restart + 12) n^2 doubles (GMRES's basis and the products),
2.6 GiB at n = 3000 and 10 GiB at n = 6000 with the default restart of 20.
"""

import math

import numpy as np

__all__ = ["modal_lyapunov", "bartels_stewart", "LYAPUNOV_TOL", "LYAPUNOV_RESIDUAL",
           "LYAPUNOV_RESTART"]

LYAPUNOV_TOL = 1e-12       # GMRES's tolerance on the preconditioned residual
LYAPUNOV_RESIDUAL = 1e-9   # largest accepted residual entry over 2 B / m^2
LYAPUNOV_RESTART = 20      # GMRES restart length (its basis: this many n x n blocks)
LYAPUNOV_MAXITER = 50      # restart cycles


def bartels_stewart(kappa, g, mass, B):
    """S from LAPACK's Schur-based solve of ``A S + S A^T + D = 0`` (order 2n)."""
    import scipy.linalg

    n = len(kappa)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-np.diag(kappa) / mass, -g / mass]])
    D = np.zeros((2 * n, 2 * n))
    D[n:, n:] = 2.0 * B / mass**2 * np.eye(n)
    S = scipy.linalg.solve_continuous_lyapunov(A, -D)
    return 0.5 * (S + S.T)


def _pack(X, Y):
    """X symmetric, Y antisymmetric -> one n x n array: X's upper triangle (with the
    diagonal), Y's strict upper triangle stored transposed below it."""
    return np.triu(X) + np.tril(Y.T, -1)


def _unpack(W):
    upper = np.triu(W)
    X = upper + np.triu(W, 1).T
    lower = np.tril(W, -1)  # (Y^T)'s strict lower triangle
    return X, lower.T - lower


class _Structured:
    """Equations (a), (b) and the diagonal-damping preconditioner, for m = 1."""

    def __init__(self, kappa, g):
        self.kappa, self.g = kappa, g
        d = np.diag(g).copy()
        ki, kj = kappa[:, None], kappa[None, :]
        di, dj = d[:, None], d[None, :]
        # X_ij, Y_ij (i < j) -> residuals of (a)_ij, (b)_ij with g = diag(d)
        self.a11, self.a12 = kj - ki, di + dj
        self.a21 = -(di + dj) * 0.5 * (ki + kj)
        self.a22 = (kj - ki) - (di + dj) * 0.5 * (dj - di)
        self.det = self.a11 * self.a22 - self.a12 * self.a21
        self.diag = -2.0 * d * kappa  # (b)_ii = -2 d_i kappa_i X_ii

    def equations(self, X, Y):
        """Residuals (a), (b) (without the -2 B I) and Z."""
        k = self.kappa
        Yg = Y @ self.g
        a = X * k[None, :] - k[:, None] * X + Yg - Yg.T
        Z = 0.5 * (X * k[None, :] + k[:, None] * X) + 0.5 * (Yg + Yg.T)
        Zg = Z @ self.g
        b = Y * k[None, :] - k[:, None] * Y - Zg - Zg.T
        return a, b, Z

    def apply(self, W):
        X, Y = _unpack(W)
        a, b, _ = self.equations(X, Y)
        return np.triu(b) + np.tril(a.T, -1)

    def precondition(self, W):
        ra, rb = np.tril(W, -1).T, np.triu(W, 1)
        X = np.triu((self.a22 * ra - self.a12 * rb) / self.det, 1)
        Y = np.triu((-self.a21 * ra + self.a11 * rb) / self.det, 1)
        out = X + np.tril(Y.T, -1)
        out[np.diag_indices(len(W))] = np.diag(W) / self.diag
        return out


def modal_lyapunov(kappa, g, mass, B, tol=LYAPUNOV_TOL, restart=LYAPUNOV_RESTART,
                   maxiter=LYAPUNOV_MAXITER):
    """Stationary covariance S (2n x 2n) of (a, a') for ``m a'' + g a' + diag(kappa) a = f``.

    ``kappa`` (n,) positive, ``g`` (n, n) symmetric with a positive diagonal.
    Returns (S, info): info has ``method`` ('structured GMRES' or
    'Bartels-Stewart'), ``iterations`` (GMRES's inner iterations) and
    ``residual`` (the largest entry of the equations' residual over 2 B / m^2).
    """
    import scipy.sparse.linalg as sla

    kappa = np.asarray(kappa, dtype=np.float64)
    g = np.asarray(g, dtype=np.float64)
    n = len(kappa)
    scale = 2.0 * B / mass**2
    if n == 0:
        return np.zeros((0, 0)), dict(method="structured GMRES", iterations=0, residual=0.0)
    if not (np.all(kappa > 0) and np.all(np.diag(g) > 0) and math.isfinite(scale)
            and scale > 0):
        S = bartels_stewart(kappa, g, mass, B)
        return S, dict(method="Bartels-Stewart", iterations=0, residual=float("nan"))
    eq = _Structured(kappa / mass, 0.5 * (g + g.T) / mass)
    rhs = np.zeros((n, n))
    rhs[np.diag_indices(n)] = -scale
    size = n * n
    op = sla.LinearOperator((size, size), dtype=np.float64,
                            matvec=lambda w: eq.apply(w.reshape(n, n)).ravel())
    pc = sla.LinearOperator((size, size), dtype=np.float64,
                            matvec=lambda w: eq.precondition(w.reshape(n, n)).ravel())
    count = [0]

    def counter(_):
        count[0] += 1

    x0 = eq.precondition(rhs).ravel()
    w, _ = sla.gmres(op, rhs.ravel(), x0=x0, M=pc, tol=tol, atol=0.0, restart=restart,
                     maxiter=maxiter, callback=counter, callback_type="pr_norm")
    X, Y = _unpack(w.reshape(n, n))
    del w
    a, b, Z = eq.equations(X, Y)
    b[np.diag_indices(n)] += scale
    residual = float(max(np.abs(a).max(), np.abs(b).max()) / scale)
    del a, b
    if not residual <= LYAPUNOV_RESIDUAL:
        S = bartels_stewart(kappa, g, mass, B)
        return S, dict(method="Bartels-Stewart", iterations=count[0], residual=residual)
    S = np.block([[X, Y], [Y.T, Z]])
    return 0.5 * (S + S.T), dict(method="structured GMRES", iterations=count[0],
                                 residual=residual)

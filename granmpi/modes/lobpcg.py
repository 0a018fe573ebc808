"""Distributed block LOBPCG for the lowest eigenpairs of a symmetric operator.

Knyazev's locally optimal block preconditioned conjugate gradient (SIAM J.
Sci. Comput. 23, 517, 2001) on blocks held as numpy arrays of this rank's
rows; every global inner product is one ``Allreduce`` of a small matrix. The
operator and the preconditioner are callables on blocks, so the products
and the preconditioner applications act on whole blocks (one PETSc
``MatMatMult``, one block triangular solve or V-cycle per iteration), and
the solver counts both.

Each iteration: residuals R = H X - X Theta of the k Ritz pairs; the
preconditioned residuals W = T R of the columns not yet converged, made
orthogonal to the constraints (the translations), to X and orthonormal
(SVQB, twice); the conjugate directions P of the same columns likewise
orthogonal to X and W; then Rayleigh-Ritz on the orthonormal basis [X, W, P],
so the projected problem is a standard symmetric one (no ill-conditioned
Gram matrix). Only W is multiplied by H; H X and H P follow from the same
linear combinations. A column has converged when its residual is at most
``tol`` times its Ritz value; the solve ends when the lowest ``nev`` have.
Converged leading pairs are locked (taken out of the block, and W kept
orthogonal to them), so the dense work shrinks as the solve proceeds.
"""

import numpy as np

from .blocks import DROP, column_norms, gram, svqb, symmetric

__all__ = ["lobpcg", "LobpcgResult"]

CLUSTER = 1e-10  # Ritz values this close (relative) are one degenerate eigenvalue


class LobpcgResult:
    def __init__(self, values, vectors, residuals, iterations, products, applications, converged):
        self.values = values
        self.vectors = vectors
        self.residuals = residuals
        self.iterations = iterations
        self.products = products
        self.applications = applications
        self.converged = converged


def _project_out(comm, basis, v, hbasis=None, hv=None):
    """v -= basis (basis^T v) for an orthonormal basis (and hv likewise)."""
    if basis is None or basis.shape[1] == 0 or v.shape[1] == 0:
        return v, hv
    c = gram(comm, basis, v)
    v = v - basis @ c
    if hv is not None:
        hv = hv - hbasis @ c
    return v, hv


def lobpcg(comm, apply_h, apply_t, x0, nev, tol, max_it, constraints=None, monitor=None,
           block=None):
    """The ``nev`` lowest eigenpairs of H from the start block ``x0`` (n_own, k >= nev).

    ``apply_h`` and ``apply_t`` map a block (n_own, m) to a block (n_own, m)
    (collective); ``constraints`` (n_own, c), orthonormal, is kept out of the
    search space. Returns a :class:`LobpcgResult` with the lowest ``nev``
    Ritz pairs (sorted), their residual norms, and the number of iterations,
    of products with H and of preconditioner applications (columns).
    With ``block`` < the columns of ``x0``, the lowest ``block`` Ritz vectors
    of the span of ``x0`` are the starting block.
    """
    products = applications = 0
    x, _ = _project_out(comm, constraints, np.array(x0, dtype=np.float64))
    x, _ = svqb(comm, x)
    x, _ = svqb(comm, x)
    k = x.shape[1]
    if k < nev:
        raise ValueError(f"start block has rank {k} < nev = {nev}")
    hx = apply_h(x)
    products += k
    theta, c = np.linalg.eigh(symmetric(gram(comm, x, hx)))
    if block is not None and block < k:
        k = max(block, nev)
        c, theta = c[:, :k], theta[:k]
    x, hx = x @ c, hx @ c
    p = hp = php = None
    locked, hlocked = x[:, :0], hx[:, :0]  # converged leading pairs, kept out of the search
    res = np.full(k, np.inf)
    it = 0
    while True:
        r = hx - x * theta
        res = column_norms(comm, r)
        done = res <= tol * np.abs(theta)
        want = nev - locked.shape[1]
        if monitor:
            monitor(it, theta, res, locked.shape[1] + int(done[:want].sum()))
        if done[:want].all() or it >= max_it:
            break
        # hard locking: the leading converged pairs leave the block (P stays orthogonal to
        # them: it is orthogonal to the whole of the previous x)
        lead = int(np.argmin(done[:want]))
        if lead:
            locked, hlocked = np.hstack([locked, x[:, :lead]]), np.hstack([hlocked, hx[:, :lead]])
            x, hx, r = x[:, lead:], hx[:, lead:], r[:, lead:]
            theta, res, done = theta[lead:], res[lead:], done[lead:]
            k -= lead
        it += 1
        active = np.flatnonzero(~done)
        w = apply_t(np.ascontiguousarray(r[:, active]))
        applications += len(active)
        w, _ = _project_out(comm, constraints, w)
        w, _ = _project_out(comm, locked, w)
        for _ in range(2):  # orthogonal to x and p, orthonormal: [x, w, p] is
            w, _ = _project_out(comm, x, w)
            w, _ = _project_out(comm, p, w)
            w, _ = svqb(comm, w)
        hw = apply_h(w)
        products += w.shape[1]
        mw, mp = w.shape[1], (0 if p is None else p.shape[1])
        a = np.zeros((k + mw + mp, k + mw + mp))
        a[:k, :k] = np.diag(theta)
        a[:k, k:k + mw] = gram(comm, x, hw)
        a[k:k + mw, k:k + mw] = gram(comm, w, hw)
        if mp:
            a[k:k + mw, k + mw:] = gram(comm, hw, p)
            a[:k, k + mw:] = gram(comm, x, hp)
            a[k + mw:, k + mw:] = php
        a = np.triu(a) + np.triu(a, 1).T
        theta_all, cc = np.linalg.eigh(a)
        cx, theta = cc[:, :k], theta_all[:k]
        # the new conjugate directions (Hetmaniuk and Lehoucq, J. Comput. Phys. 218, 324,
        # 2006): the w and p parts of the columns still active, made orthogonal to the new
        # x and orthonormal in the small space, so p needs no big-space orthogonalisation
        z = cx[:, active].copy()
        z[:k] = 0.0
        for _ in range(2):
            z -= cx @ (cx.T @ z)
            g = z.T @ z
            ev, u = np.linalg.eigh(0.5 * (g + g.T))
            keep = ev > DROP * max(ev.max(), 1e-300)
            z = z @ (u[:, keep] / np.sqrt(ev[keep]))
        php = symmetric(z.T @ a @ z)
        basis, hbasis = [x, w] + ([p] if mp else []), [hx, hw] + ([hp] if mp else [])
        x, hx = _combine(basis, cx), _combine(hbasis, cx)
        if z.shape[1]:
            p, hp = _combine(basis, z), _combine(hbasis, z)
        else:
            p = hp = php = None
    # the basis stays orthonormal to rounding; one last Rayleigh-Ritz makes it exact. Only
    # over the nev wanted columns: where a degenerate shell reaches past them into the guard
    # columns, which need not have converged, a Rayleigh-Ritz over the whole block would mix
    # those into the converged copies of the same eigenvalue (seen on FCC crystals: 59 of 60
    # converged pairs left after it)
    want = nev - locked.shape[1]
    x, hx = np.hstack([locked, x[:, :want]]), np.hstack([hlocked, hx[:, :want]])
    # Rayleigh-Ritz with the Gram matrix (x^T H x) c = (x^T x) c theta through its Cholesky
    # factor, whose map is triangular and close to the identity: an SVQB first would
    # rotate the columns arbitrarily (its Gram matrix is the identity to rounding)
    try:
        lt = np.linalg.inv(np.linalg.cholesky(symmetric(gram(comm, x, x)))).T
        theta, c = np.linalg.eigh(symmetric(lt.T @ gram(comm, x, hx) @ lt))
        c = lt @ c
    except np.linalg.LinAlgError:  # dependent columns: drop them (SVQB), as in the loop
        x, hx = svqb(comm, x, hx)
        theta, c = np.linalg.eigh(symmetric(gram(comm, x, hx)))
    c = _nearest_in_clusters(theta, c)
    x, hx = x @ c, hx @ c
    res = column_norms(comm, hx - x * theta)
    conv = int(np.argmin(np.append(res[:nev] <= tol * np.abs(theta[:nev]), False)))
    return LobpcgResult(theta[:nev].copy(), x[:, :nev].copy(), res[:nev].copy(), it, products,
                        applications, conv)


def _nearest_in_clusters(theta, c, rtol=CLUSTER):
    """``c`` with the eigenvectors of each cluster of equal ``theta`` rotated within it to
    the basis nearest the original columns (the orthogonal polar factor).

    Within an exactly degenerate eigenvalue any orthonormal basis is one of Ritz vectors,
    and LAPACK returns an arbitrary one. The columns going in have converged one by one;
    an arbitrary rotation of m of them can raise a residual by up to sqrt(m), past the
    tolerance. The nearest rotation keeps each column what it was."""
    cuts = np.flatnonzero(np.diff(theta) > rtol * np.abs(theta[1:])) + 1
    for group in np.split(np.arange(len(theta)), cuts):
        if len(group) > 1:
            cg = c[:, group]
            # the original columns the cluster is made of: its m largest rows
            rows = np.sort(np.argsort(-np.einsum("ij,ij->i", cg, cg), kind="stable")[:len(group)])
            u, _, vt = np.linalg.svd(cg[rows].T)  # q = u vt minimises ||cg q - I_rows||
            c[:, group] = cg @ (u @ vt)
    return c


def _combine(blocks, c):
    """sum_b blocks[b] @ (the rows of c that belong to block b)."""
    out, row = None, 0
    for b in blocks:
        part = b @ c[row:row + b.shape[1]]
        out = part if out is None else out + part
        row += b.shape[1]
    return out


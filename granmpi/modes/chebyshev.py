"""``chebyshev``: block Krylov-Schur on a Chebyshev polynomial filter of H.

The lowest modes from products with H only: no factorisation and no
preconditioner, so the memory is the basis plus H and the work divides with
the rows; the method of choice for few modes of a large packing. It runs
granmpi's block Krylov-Schur (:mod:`~granmpi.modes.krylov`) on
A = T_d((c - H) / e), which stays within [-1, 1] on [cut, upper] and grows as
cosh(d arccosh x) below the cut: the wanted eigenvalues become the largest of
A and their relative gaps widen, so a few hundred filtered columns do where a
plain Lanczos on H needs thousands.

The filter's ends: ``upper`` bounds lambda_max (:func:`spectrum_upper_bound`,
a few Lanczos steps); the cut (:func:`plane_wave_cut`) is a Ritz value of H on
the plane waves of the lowest shells, an upper bound of lambda_ceil(1.6 nev)
by Cauchy interlacing, so every wanted eigenvalue lies below it. The degree
d = ceil(2 sqrt(upper / cut)) keeps the filter's gain at 0 about the same at
any N. So the method needs ``positions`` and ``box``. Each residual test
multiplies the wanted Ritz vectors by H; the eigenvalues are their Rayleigh
quotients. The missed-copy check and refinement are those of
``sinvert-checked`` (:func:`~granmpi.modes.checked.checked_pairs`); they need
block solves, so H - sigma I is factored only when the check has to run (a
near-degenerate spectrum: a crystal), never on a jammed packing
(``settings["factored"]``).
"""

import numpy as np
from mpi4py import MPI

from ..errors import ConvergenceError, InputError
from .blocks import (DROP, RESIDUAL_CHUNK, column_norms, deterministic_block, gram, h_products,
                     symmetric, translation_columns)
from .checked import checked_pairs, converged_pairs, krylov_sizes
from .constants import (CHEBYSHEV_BLOCK, CHEBYSHEV_CUT_AT, CHEBYSHEV_CUT_MIN, CHEBYSHEV_DEGREE,
                        CHEBYSHEV_SIZES, CHEBYSHEV_TOL_MARGIN, CHEBYSHEV_UPPER_SAFETY,
                        CHEBYSHEV_UPPER_STEPS, KRYLOV_MAX_RESTARTS)
from .estimate import IterationEstimate
from .krylov import Chebyshev, block_krylov_schur
from .planewaves import plane_wave_block
from .result import Modes, prefixed_options
from .shift_invert import DeferredSolves, shift_target

__all__ = ["chebyshev_modes", "spectrum_upper_bound", "plane_wave_cut"]


def spectrum_upper_bound(comm, apply_h, lo, hi, constraints, steps=None):
    """An upper bound of lambda_max(H): ``steps`` Lanczos steps (full reorthogonalisation,
    a start that depends on the global row only), the largest Ritz value plus its
    residual norm, times CHEBYSHEV_UPPER_SAFETY (collective)."""
    steps = CHEBYSHEV_UPPER_STEPS if steps is None else steps
    v = deterministic_block(lo, hi, 1)
    v = v - constraints @ gram(comm, constraints, v)
    q = v / column_norms(comm, v)[0]
    t = np.zeros((steps + 1, steps + 1))  # Q^T H Q from the Gram-Schmidt coefficients
    for k in range(steps):
        w = apply_h(q[:, k:k + 1])
        for _ in range(2):  # against the translations and the whole basis, twice
            w = w - constraints @ gram(comm, constraints, w)
            c = gram(comm, q, w)
            w = w - q @ c
            t[:k + 1, k] += c[:, 0]
        norm = float(column_norms(comm, w)[0])
        t[k + 1, k] = norm
        if norm <= 1e-12 * np.abs(t[:k + 1, :k + 1]).max():  # an invariant space: exact
            break
        q = np.hstack([q, w / norm])
    k += 1
    ritz, s = np.linalg.eigh(symmetric(t[:k, :k]))
    # the top Ritz pair's residual: ||H y - theta y|| = beta_k |s_k|
    return CHEBYSHEV_UPPER_SAFETY * (float(ritz[-1]) + t[k, k - 1] * abs(s[-1, -1]))


def plane_wave_cut(comm, apply_h, positions, box, nev, constraints, room):
    """The filter's cut: from the Ritz values of H on the plane waves of the lowest shells
    (upper bounds of lambda_1, lambda_2, ...: Cauchy interlacing), the
    ceil(CHEBYSHEV_CUT_AT nev)-th, at least CHEBYSHEV_CUT_MIN times the nev-th
    (collective). Returns (cut, the plane-wave columns used)."""
    want = min(int(np.ceil(CHEBYSHEV_CUT_AT * nev)), room)
    waves = plane_wave_block(positions, box, want)
    if comm.allreduce(waves.shape[1], op=MPI.MIN) < want:
        waves = waves[:, :0]
    # Rayleigh-Ritz on the waves without the translations, H applied RESIDUAL_CHUNK
    # columns at a time (at N = 512000 the waves alone are 0.6 GB a rank)
    hw = np.empty((waves.shape[1], waves.shape[1]))
    for at in range(0, waves.shape[1], RESIDUAL_CHUNK):
        part = slice(at, at + RESIDUAL_CHUNK)
        waves[:, part] -= constraints @ gram(comm, constraints, waves[:, part])
    for at in range(0, waves.shape[1], RESIDUAL_CHUNK):
        part = slice(at, at + RESIDUAL_CHUNK)
        hw[:, part] = gram(comm, waves, apply_h(np.ascontiguousarray(waves[:, part])))
    overlaps = gram(comm, waves, waves)
    scale = np.sqrt(np.maximum(np.diag(overlaps), np.finfo(float).tiny))
    w, u = np.linalg.eigh(symmetric(overlaps / scale[:, None] / scale[None, :]))
    keep = w > DROP * w.max() if len(w) else w > 0
    if int(keep.sum()) < want:
        raise InputError(f"chebyshev: the plane waves of the box give only {int(keep.sum())} "
                         f"independent columns, fewer than the {want} its cut needs for "
                         f"nev {nev}: use --method sinvert-checked")
    to_orthonormal = u[:, keep] / np.sqrt(w[keep]) / scale[:, None]
    ritz = np.linalg.eigvalsh(symmetric(to_orthonormal.T @ hw @ to_orthonormal))
    return max(float(ritz[want - 1]), CHEBYSHEV_CUT_MIN * float(ritz[nev - 1])), int(keep.sum())


def chebyshev_modes(comm, H, nev, tol, max_it, threshold, positions, box, logger=None):
    """chebyshev: granmpi's block Krylov-Schur on a Chebyshev polynomial filter of H
    (products with H only, no factorisation), then the missed-copy check as for
    sinvert-checked, which factors H - sigma I only if it has to run."""
    if positions is None or box is None:
        raise InputError("chebyshev needs the particle positions and the box (its filter's "
                         "cut comes from plane waves): use --method sinvert-checked")
    n_global = H.getSize()[0]
    lo, hi = H.getOwnershipRange()
    constraints = translation_columns(H)
    block, basis, keep = krylov_sizes(nev, n_global, CHEBYSHEV_BLOCK, CHEBYSHEV_SIZES)
    max_restarts = max_it if max_it else KRYLOV_MAX_RESTARTS
    krylov_tol = float(tol) * CHEBYSHEV_TOL_MARGIN
    timer = IterationEstimate(comm, logger, "chebyshev", max_restarts) if logger else None
    if timer:
        timer.setup()
    count = [0]
    apply_products = h_products(comm, H)

    def apply_h(x):
        count[0] += x.shape[1]
        return apply_products(x)

    upper = spectrum_upper_bound(comm, apply_h, lo, hi, constraints)
    cut, waves = plane_wave_cut(comm, apply_h, positions, box, nev, constraints,
                                n_global - 3)
    if not cut < upper:
        raise InputError(f"chebyshev: the filter's cut {cut:.6g} is not below the bound "
                         f"{upper:.6g} of the largest eigenvalue (nev {nev} too large for "
                         f"this packing): use --method sinvert-checked or dense")
    degree = int(np.ceil(CHEBYSHEV_DEGREE * np.sqrt(upper / cut)))
    setup_products = count[0]
    filt = Chebyshev(apply_h, cut, upper, degree)
    if timer:
        timer.ready()
        timer.iteration(0)
    cycles = [0]

    def monitor(restarts, *_):
        if timer and restarts > cycles[-1]:
            cycles.append(restarts)
            timer.iteration(restarts)

    solves = DeferredSolves(comm, H, shift_target(threshold), logger)
    try:
        result = block_krylov_schur(comm, filt, filt, deterministic_block(lo, hi, block), nev,
                                    krylov_tol, basis, keep, max_restarts,
                                    constraints=constraints, monitor=monitor)
        settings = dict(eps_type="granmpi-krylov-schur", st_type="chebyshev",
                        degree=degree, cut=cut, upper=upper, plane_waves=int(waves),
                        start="deterministic", block_size=int(block), basis=int(basis),
                        keep=int(keep), krylov_schur_tol=krylov_tol, tol=float(tol),
                        max_it=int(max_restarts), iterations=int(result.restarts),
                        filter_columns=int(result.applications),
                        setup_products=int(setup_products), options=prefixed_options())
        values, vectors = converged_pairs(result, nev, threshold)
        if len(values) and values[-1] >= cut:  # cannot happen: the cut bounds lambda_nev
            raise ConvergenceError(f"chebyshev: lambda_{len(values)} = {values[-1]:.6g} is "
                                   f"not below the filter's cut {cut:.6g}")
        if len(values) < nev:
            # stopped short (--max-it): no check and no fall-back, which would factor
            # H - sigma I (out of reach where this method is chosen); lowest_modes raises
            # ConvergenceError with the converged pairs
            settings["check"] = dict(ran=False, missed=None, fallback=None,
                                     converged=len(values))
        else:
            values, vectors = checked_pairs(comm, H, solves, apply_h, nev, values, vectors,
                                            constraints, tol, threshold, settings, block,
                                            logger)
        settings.update(h_products=int(count[0]), factored=solves.apply is not None,
                        factor_seconds=solves.seconds)
    finally:
        solves.destroy()
    return Modes(values, None, vectors, "chebyshev", settings)

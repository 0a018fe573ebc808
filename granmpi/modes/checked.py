"""``sinvert-checked``: block Krylov-Schur on (H - sigma I)^-1, then the missed-copy check.

The pairs come from granmpi's block Krylov-Schur (:mod:`~granmpi.modes.krylov`,
a thick-restart block Lanczos) on (H - sigma I)^-1 with the sparse Cholesky
factor, in blocks of ``KRYLOV_BLOCK`` columns: a block solve reads the factor
once for all its columns, so it is the fastest factorising method. It stops on
the true residual ``||H e - lambda e|| <= tol lambda``, which the Krylov
decomposition gives for every Ritz pair from one product of H with the next
block; pairs the final recomputation still finds above tol are refined by the
block LOBPCG with the same factor (:func:`refined_pairs`).

Why a check. A Krylov space from b start columns holds min(b, m) copies of an
exactly degenerate eigenvalue of multiplicity m (a crystal's shells): true
eigenpairs, but not the lowest. A miss needs m > b, and then at least b copies
are among the returned pairs, so the check runs only when ``KRYLOV_BLOCK`` or
more returned eigenvalues lie within ``CHECK_CLUSTER`` relative of one another
(never on a jammed packing). :func:`missed_copy_check` runs ``CHECK_STEPS``
iterations of the block LOBPCG with ``CHECK_BLOCK`` columns, constrained to the
complement of the translations and the returned eigenvectors; its Ritz values
are upper bounds of the complement's eigenvalues, so one below lambda_nev (less
a margin) proves a missed copy, and a complete set cannot fail. After a miss
``sinvert-block`` runs with the same factor from its own deterministic block.
``chebyshev`` (:mod:`~granmpi.modes.chebyshev`) ends with the same check
(:func:`checked_pairs`). On several ranks the factor is redundant, as for
``sinvert-block``.

Recorded in ``settings["check"]`` (whether it ``ran``, the ``largest_cluster``,
its columns and steps, the lowest Ritz value, the ``bound``, the count
``below`` it, ``missed``, ``fallback``), ``settings["refine"]`` and, after a
fall-back, ``settings["fallback"]`` (its iterations and work).
"""

import numpy as np

from ..errors import InputError
from .block import block_size
from .blocks import block_residuals, deterministic_block, h_products, translation_columns
from .constants import (BLOCK_MAX_IT, CHECK_BLOCK, CHECK_CLUSTER, CHECK_MARGIN, CHECK_STEPS,
                        KRYLOV_BASIS, KRYLOV_BASIS_EXTRA, KRYLOV_BLOCK, KRYLOV_KEEP,
                        KRYLOV_KEEP_EXTRA, KRYLOV_MAX_RESTARTS, KRYLOV_TOL_DIVISOR, PREFIX,
                        REDUNDANT_FACTOR, REDUNDANT_RECORD)
from .estimate import IterationEstimate
from .krylov import ShiftInvert, block_krylov_schur
from .lobpcg import lobpcg
from .result import Modes, prefixed_options, refuse_zero_modes
from .shift_invert import shift_target, shifted_ksp, shifted_solves

__all__ = ["sinvert_checked_modes", "krylov_sizes", "converged_pairs", "checked_pairs",
           "refined_pairs", "missed_copy_check", "largest_cluster"]


def krylov_sizes(nev, n_global, block=KRYLOV_BLOCK, sizes=None):
    """The block Krylov-Schur's (block, basis columns, columns kept at a restart), within
    the complement of the translations; ``sizes`` (basis factor, basis extra, keep
    factor, keep extra): sinvert-checked's unless given."""
    room = n_global - 3
    block = min(block, room)
    basis_factor, basis_extra, keep_factor, keep_extra = sizes or (
        KRYLOV_BASIS, KRYLOV_BASIS_EXTRA, KRYLOV_KEEP, KRYLOV_KEEP_EXTRA)
    keep = max(nev + keep_extra, int(np.ceil(keep_factor * nev)))
    basis = max(basis_factor * nev, nev + basis_extra, keep + 2 * block)
    basis = block * int(np.ceil(basis / block))
    if basis >= room:  # the whole space fits: it is exhausted before the basis is full
        return block, room + block, min(keep, room)
    return block, basis, keep


def sinvert_checked_modes(comm, H, nev, tol, max_it, threshold, logger=None):
    """sinvert-checked: granmpi's block Krylov-Schur on (H - sigma I)^-1 with a sparse
    Cholesky factor, then the missed-copy check with the same factor (:func:`checked_pairs`)."""
    n_global = H.getSize()[0]
    lo, hi = H.getOwnershipRange()
    constraints = translation_columns(H)
    sigma = shift_target(threshold)
    redundant = comm.Get_size() > 1 and REDUNDANT_FACTOR
    block, basis, keep = krylov_sizes(nev, n_global)
    max_restarts = max_it if max_it else KRYLOV_MAX_RESTARTS
    krylov_tol = float(tol) / KRYLOV_TOL_DIVISOR
    timer = IterationEstimate(comm, logger, "sinvert-checked", max_restarts) if logger else None
    if timer:
        timer.setup()
    ksp, shifted, gathered = shifted_ksp(comm, H, sigma, redundant)
    try:
        ksp.setUp()
        if timer:
            timer.ready()
            timer.iteration(0)
        pc = ksp.getPC()
        apply_t, factored = shifted_solves(comm, H, ksp, redundant, "sinvert-checked")
        if not factored:
            raise InputError("sinvert-checked needs a factorisation "
                             f"(-{PREFIX}st_pc_type cholesky), got {pc.getType()}")
        apply_h = h_products(comm, H)
        cycles = [0]

        def monitor(restarts, *_):
            if timer and restarts > cycles[-1]:  # once per restart
                cycles.append(restarts)
                timer.iteration(restarts)

        result = block_krylov_schur(comm, apply_t, ShiftInvert(sigma, apply_h),
                                    deterministic_block(lo, hi, block), nev, krylov_tol,
                                    basis, keep, max_restarts,
                                    constraints=constraints, monitor=monitor)
        settings = dict(eps_type="granmpi-krylov-schur", st_type="sinvert",
                        factor=REDUNDANT_RECORD if redundant else "distributed",
                        ksp_type=ksp.getType(), pc_type=pc.getType(),
                        factor_package=pc.getFactorSolverType(), start="deterministic",
                        block_size=int(block), basis=int(basis), keep=int(keep),
                        krylov_schur_tol=krylov_tol, tol=float(tol),
                        max_it=int(max_restarts), iterations=int(result.restarts),
                        solves=int(result.applications), h_products=int(result.products),
                        options=prefixed_options())
        values, vectors = converged_pairs(result, nev, threshold)
        values, vectors = checked_pairs(comm, H, apply_t, apply_h, nev, values, vectors,
                                        constraints, tol, threshold, settings, block, logger)
    finally:
        ksp.destroy()
        shifted.destroy()
        if gathered is not None:
            gathered.destroy()
    return Modes(values, None, vectors, "sinvert-checked", settings)


def converged_pairs(result, nev, threshold):
    """The block Krylov-Schur's leading converged pairs, at most nev (the check needs
    nev of them: with fewer it is skipped), as (values, rows of vectors); extra zero
    modes are refused."""
    values = result.values
    refuse_zero_modes(values, threshold)
    n_conv = min(result.converged, nev)
    return values[:n_conv], np.ascontiguousarray(result.vectors[:, :n_conv].T)


def checked_pairs(comm, H, apply_t, apply_h, nev, values, vectors, constraints, tol,
                  threshold, settings, block, logger=None):
    """The block Krylov-Schur pairs after the missed-copy check, or sinvert-block's if it
    failed, both with the same block solves ``apply_t`` (and products ``apply_h``).

    Records ``settings["check"]`` (and ``settings["fallback"]`` after a fall-back).
    With fewer than nev converged pairs nothing is checked: sinvert-block follows.
    """
    n_global = H.getSize()[0]
    if len(values) < nev:  # the Krylov solve stopped short of nev pairs
        check = dict(block=0, steps=0, solves=0, h_products=0, lowest_ritz=None,
                     lambda_nev=None, bound=None, below=None, missed=None,
                     converged=len(values), fallback=None, ran=False, largest_cluster=None)
        outcome = f"block Krylov-Schur converged only {len(values)} of {nev} pairs"
    else:
        residuals = block_residuals(comm, apply_h, values, vectors)
        cluster = largest_cluster(values, CHECK_CLUSTER)
        if cluster < block:
            # from a start block of b columns the block Krylov space holds min(b, m) copies
            # of an eigenvalue of multiplicity m: a miss needs m > b, and then at least b
            # copies are among the returned pairs, within CHECK_CLUSTER of one another
            check = dict(block=0, steps=0, solves=0, h_products=0, lowest_ritz=None,
                         lambda_nev=float(values[-1]), bound=None, below=None, missed=False,
                         fallback=None, ran=False, largest_cluster=int(cluster))
            guard = deterministic_block(*H.getOwnershipRange(), CHECK_BLOCK)
            outcome = (f"not needed: at most {cluster} of the pairs within {CHECK_CLUSTER:g} "
                       f"relative of one another, fewer than the {block} columns of a block")
        else:
            check, guard = missed_copy_check(comm, H, apply_h, apply_t, values, vectors,
                                             constraints, residuals=residuals,
                                             return_vectors=True)
            check.update(ran=True, largest_cluster=int(cluster))
            outcome = (f"{cluster} pairs within {CHECK_CLUSTER:g} relative of one another; "
                       f"lowest Ritz value of the complement {check['lowest_ritz']:.6g}, "
                       f"lambda_nev {check['lambda_nev']:.6g}: "
                       + ("copies missed" if check["missed"] else "none missed"))
    settings["check"] = check
    fall_back = check["missed"] is not False
    if logger:
        logger.info("modes check (%d columns, %d block solves): %s%s", check["block"],
                    check["steps"], outcome, ", falling back to sinvert-block" if fall_back
                    else "")
    if not fall_back:
        return refined_pairs(comm, apply_h, apply_t, values, vectors, residuals, guard,
                             constraints, tol, settings, logger)
    # fall back to sinvert-block with the same factor, from its own deterministic block:
    # not from the Krylov pairs, whose converged copies of higher shells take block
    # columns that carry nothing of the shell they missed
    lo, hi = H.getOwnershipRange()
    block = block_size(nev, n_global)
    btol = float(tol)
    result = lobpcg(comm, apply_h, apply_t, deterministic_block(lo, hi, block), nev, btol,
                    BLOCK_MAX_IT, constraints=constraints, block=block)
    check["fallback"] = "sinvert-block"
    settings["fallback"] = dict(method="sinvert-block", start="deterministic", block_size=block,
                                tol=btol, max_it=BLOCK_MAX_IT,
                                iterations=int(result.iterations),
                                h_products=int(result.products),
                                pc_applications=int(result.applications))
    refuse_zero_modes(result.values, threshold)
    n_conv = result.converged
    return (result.values[:n_conv].copy(),
            np.ascontiguousarray(result.vectors[:, :n_conv].T))


def largest_cluster(values, rtol):
    """The most sorted ``values`` that lie within ``rtol`` (relative) of one another."""
    v = np.sort(np.asarray(values, dtype=float))
    if not len(v):
        return 0
    ends = np.searchsorted(v, v * (1.0 + rtol), side="right")
    return int(np.max(ends - np.arange(len(v))))


def refined_pairs(comm, apply_h, apply_t, values, vectors, residuals, guard, constraints, tol,
                  settings, logger=None):
    """The block Krylov-Schur's pairs, those above ``tol`` (||r|| / lambda) refined by
    block LOBPCG.

    The Krylov solve stops on its decomposition's residuals, which are the true ones
    above the solves' rounding floor; a pair the recomputation still finds above
    ``tol`` (or every pair, with ``KRYLOV_TOL_DIVISOR`` < 1) is refined here. After a
    passed (or unneeded) check the pairs are the right ones, so LOBPCG with the same
    factor starts from them, with guard columns (the check's Ritz vectors of the
    complement, or the deterministic block when the check did not run), and only the
    pairs above ``tol`` and the guard take solves (LOBPCG solves for unconverged columns
    only; the leading converged pairs are locked at once). Recorded in
    ``settings["refine"]``; with every pair within ``tol`` nothing runs."""
    above = int(np.sum(residuals > tol * values))
    settings["refine"] = dict(pairs_above=above, iterations=0, solves=0, h_products=0,
                              converged=None)
    if not above:
        return values, vectors
    nev = len(values)
    start = np.hstack([vectors.T, guard])
    result = lobpcg(comm, apply_h, apply_t, start, nev, float(tol), BLOCK_MAX_IT,
                    constraints=constraints)
    converged = result.converged == nev
    settings["refine"].update(iterations=int(result.iterations),
                              solves=int(result.applications),
                              h_products=int(result.products), converged=bool(converged))
    if logger:
        logger.info("modes refinement: %d pairs above --tol %g refined: %d block "
                    "iterations, %d solve columns%s", above, tol, result.iterations,
                    result.applications, "" if converged else ", not converged (only the "
                    "leading pairs within --tol are kept)")
    if not converged:  # only the leading pairs within tol count as converged
        within = int(np.argmin(np.append(residuals <= tol * values, False)))
        return values[:within], vectors[:within]
    return result.values.copy(), np.ascontiguousarray(result.vectors.T)


def missed_copy_check(comm, H, apply_h, apply_t, values, vectors, constraints,
                      columns=None, steps=None, residuals=None, return_vectors=False):
    """Whether an eigenvector orthogonal to the returned ones lies below lambda_nev.

    ``steps`` iterations of granmpi's block LOBPCG with ``columns`` columns from the
    deterministic block, preconditioned by the same (H - sigma I)^-1 and constrained
    to the complement of the translations and the returned eigenvectors; a Ritz
    value of that space below ``bound`` (just under lambda_nev) proves a missed
    eigenvector. Returns the record for ``settings["check"]`` (collective).
    """
    columns = CHECK_BLOCK if columns is None else columns
    steps = CHECK_STEPS if steps is None else steps
    lo, hi = H.getOwnershipRange()
    known = np.hstack([constraints, vectors.T])
    # the margin: the residuals R of the returned pairs couple them to the complement by
    # at most ||R||, which moves each sorted eigenvalue by at most about ||R|| (Weyl), so
    # a complete set cannot show a Ritz value below lambda_nev - (nev + 1) 2 ||R||_F;
    # CHECK_MARGIN relative above that keeps copies AT lambda_nev (a shell cut at the
    # top, an equally valid choice of the nev lowest) from counting as missed
    if residuals is None:
        residuals = block_residuals(comm, apply_h, values, vectors)
    residual = float(np.sqrt(np.sum(np.asarray(residuals) ** 2)))
    top = float(values[-1])
    bound = top - max(CHECK_MARGIN * top, 2.0 * (len(values) + 1) * residual)
    # tol 0: no column converges, every one of the steps is taken
    result = lobpcg(comm, apply_h, apply_t, deterministic_block(lo, hi, columns), columns,
                    0.0, steps, constraints=known)
    ritz = result.values
    below = int(np.sum(ritz < bound))
    record = dict(block=int(columns), steps=int(result.iterations),
                  solves=int(result.applications), h_products=int(result.products),
                  lowest_ritz=float(ritz[0]), lambda_nev=top, bound=float(bound), below=below,
                  missed=bool(below), fallback=None)
    return (record, result.vectors) if return_vectors else record

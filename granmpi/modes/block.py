"""``sinvert-block`` and ``lobpcg-amg``: granmpi's block LOBPCG on H.

``sinvert-block`` preconditions the block LOBPCG (:mod:`~granmpi.modes.lobpcg`)
with the exact inverse (H - sigma I)^-1, applied as one block triangular solve
per iteration with the sparse Cholesky factor of
:mod:`~granmpi.modes.shift_invert`; ``lobpcg-amg`` with one GAMG V-cycle of
H - sigma I, so its memory is linear in N. A block method returns every copy
of an exactly degenerate eigenvalue (a crystal's shells), which a Krylov space
from fewer start columns cannot; so ``sinvert-block`` is also the fall-back of
the missed-copy check (:mod:`~granmpi.modes.checked`).

The block has nev + max(8, nev / 5) columns (:func:`block_size`), so that a
degenerate shell is not cut in two. It starts from the plane waves of the
lowest |n|^2 shells (:mod:`~granmpi.modes.planewaves`; ``positions`` and
``box`` given), perturbed by ``PLANE_WAVE_NOISE`` times the deterministic block
(on a crystal the unperturbed waves are an invariant subspace), or else from
the deterministic block. It stops when each of the nev lowest has
``||H e - lambda e|| <= tol lambda``. Products with H and preconditioner
applications are counted in ``settings``.
"""

import numpy as np
from mpi4py import MPI

from .blocks import deterministic_block, h_products, translation_columns
from .constants import (BLOCK_GUARD, BLOCK_GUARD_MIN, BLOCK_MAX_IT, PLANE_WAVE_NOISE,
                        REDUNDANT_FACTOR, REDUNDANT_RECORD)
from .estimate import IterationEstimate
from .lobpcg import lobpcg
from .planewaves import plane_wave_block
from .result import Modes, prefixed_options, refuse_zero_modes
from .shift_invert import shift_target, shifted_ksp, shifted_solves

__all__ = ["block_lobpcg_modes", "block_size"]


def block_size(nev, n_global):
    """The block methods' block: nev + max(8, nev / 5) columns, so a shell is not cut in two."""
    return min(nev + max(BLOCK_GUARD_MIN, int(np.ceil(BLOCK_GUARD * nev))), n_global - 3)


def block_lobpcg_modes(comm, H, nev, method, tol, max_it, threshold, positions, box,
                       logger=None):
    """``sinvert-block`` or ``lobpcg-amg`` (``method``): the nev lowest pairs of H by the
    block LOBPCG, from plane waves when ``positions`` and ``box`` are given."""
    n_global = H.getSize()[0]
    lo, hi = H.getOwnershipRange()
    block = block_size(nev, n_global)
    if positions is not None and box is not None:
        start = plane_wave_block(positions, box, block)
        if comm.allreduce(start.shape[1], op=MPI.MIN) < block:
            start = None
        else:
            # On a crystal the plane waves are exact eigenvectors: unperturbed, the start is
            # an invariant subspace, every residual is zero at once, and the solver returns
            # the lowest of the start's waves, not the lowest modes. A small perturbation
            # that depends on the global row only gives every mode a component, which the
            # next iterations amplify.
            start = start + PLANE_WAVE_NOISE * deterministic_block(lo, hi, start.shape[1])
    else:
        start = None
    origin = "plane waves"
    if start is None or start.shape[1] > n_global - 3:
        start, origin = deterministic_block(lo, hi, block), "deterministic"
    constraints = translation_columns(H)
    redundant = method == "sinvert-block" and comm.Get_size() > 1 and REDUNDANT_FACTOR
    max_it = max_it if max_it else BLOCK_MAX_IT
    timer = IterationEstimate(comm, logger, method, max_it) if logger else None
    if timer:
        timer.setup()
    ksp, shifted, gathered = shifted_ksp(comm, H, shift_target(threshold), redundant,
                                         factor=method == "sinvert-block")
    try:
        ksp.setUp()
        if timer:
            timer.ready()
        pc = ksp.getPC()
        apply_t, factored = shifted_solves(comm, H, ksp, redundant, method)
        apply_h = h_products(comm, H)
        monitor = (lambda it, *_: timer.iteration(it)) if timer else None
        result = lobpcg(comm, apply_h, apply_t, start, nev, tol, max_it, constraints=constraints,
                        block=block, monitor=monitor)
        settings = dict(eps_type="granmpi-lobpcg", st_type="sinvert" if factored else "precond",
                        factor=REDUNDANT_RECORD if redundant else "distributed",
                        ksp_type=ksp.getType(), pc_type=pc.getType(),
                        factor_package=pc.getFactorSolverType() if factored else "",
                        start=origin,
                        block_size=int(block), tol=float(tol), max_it=int(max_it),
                        iterations=int(result.iterations), h_products=int(result.products),
                        pc_applications=int(result.applications), options=prefixed_options())
    finally:
        ksp.destroy()
        shifted.destroy()
        if gathered is not None:
            gathered.destroy()
    values = result.values
    refuse_zero_modes(values, threshold)
    n_conv = result.converged
    return Modes(values[:n_conv].copy(), None, np.ascontiguousarray(result.vectors[:, :n_conv].T),
                 method, settings)

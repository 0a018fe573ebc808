"""The lowest non-zero vibrational modes of the Hessian: ``lowest_modes``.

``lowest_modes(comm, H, nev)`` returns the ``nev`` smallest eigenvalues
lambda_l of H above the three uniform translations, which are deflated (kept
out of every search space), never returned as soft modes. A Hessian with more
zero modes than the translations (rattlers left in, a floppy cluster) is an
error, not a list of soft modes. Residuals ``||H e - lambda e||`` are
recomputed for every returned pair.

The methods (``--method``), and why ``auto`` (:func:`default_method`) takes each:

- ``dense`` (:mod:`~granmpi.modes.dense`): LAPACK on the gathered matrix,
  every mode; the fastest for 3N <= ``DENSE_AUTO``.
- ``chebyshev`` (:mod:`~granmpi.modes.chebyshev`): granmpi's block
  Krylov-Schur on a Chebyshev polynomial filter of H, products with H only;
  for few modes (nev <= 3N / ``CHEBYSHEV_AUTO_DOFS``) with the positions at
  hand, where it beats any factorisation in time and memory.
- ``sinvert-checked`` (:mod:`~granmpi.modes.checked`): granmpi's block
  Krylov-Schur on (H - sigma I)^-1 with a sparse Cholesky factor, then a check
  for copies of degenerate eigenvalues a Krylov space can miss; for more modes
  up to 3N = ``BLOCK_AUTO``, and for the stressed K.
- ``sinvert`` (:mod:`~granmpi.modes.slepc`): SLEPc's Krylov-Schur with the
  factor, one solve at a time; up to 3N = ``SINVERT_AUTO``.
- ``sinvert-cg``: the same with CG + GAMG solves, memory linear in N; beyond.
- ``sinvert-block``, ``lobpcg-amg`` (:mod:`~granmpi.modes.block`): granmpi's
  block LOBPCG with the exact inverse or a GAMG V-cycle; by name (and
  ``sinvert-block`` as the check's fall-back).
- ``lobpcg``, ``davidson``: SLEPc's, preconditioned by GAMG; by name.

Shared parts: :mod:`~granmpi.modes.lobpcg` and :mod:`~granmpi.modes.krylov`
(the two block eigensolvers), :mod:`~granmpi.modes.blocks` (blocks of
vectors as numpy arrays of this rank's rows), :mod:`~granmpi.modes.shift_invert`
(the factor of H - sigma I and its block solves),
:mod:`~granmpi.modes.planewaves` (start blocks), :mod:`~granmpi.modes.estimate`
(the early wall-time estimate), :mod:`~granmpi.modes.result` (what is returned
and refused) and :mod:`~granmpi.modes.constants` (the tuned numbers). Every
PETSc and SLEPc object carries the options prefix ``granmpi_`` (the block
methods' KSP ``granmpi_st_``), with ``setFromOptions`` last. docs/methods.md
has the measurements behind every choice.
"""

import numpy as np
from petsc4py import PETSc

from ..errors import ConvergenceError, InputError
from ..params import MODE_METHODS as METHODS
from ..params import config
from .block import block_lobpcg_modes
from .blocks import true_residuals
from .chebyshev import chebyshev_modes
from .checked import sinvert_checked_modes
from .constants import (BLOCK_AUTO, BLOCK_METHODS, BLOCK_TOL, CHEBYSHEV_AUTO_DOFS, DENSE_AUTO,
                        KRYLOV_METHODS, SINVERT_AUTO)
from .dense import dense_modes
from .estimate import dense_estimate
from .result import FloppyError, Modes, not_at_minimum, zero_threshold
from .slepc import slepc_modes

__all__ = ["METHODS", "Modes", "ModesConfig", "FloppyError", "lowest_modes", "default_method",
           "default_tol", "not_at_minimum"]


@config
class ModesConfig:
    """What ``granmpi modes`` computes: ``nev`` pairs (or 'all') by ``method`` to ``tol``
    (None: the method's default), the eigenvectors if ``store_vectors``, the elastic moduli
    if ``elastic``; fields and defaults from :data:`granmpi.params.SPEC`."""

    def check(self):
        if self.tol is not None and not (0 < self.tol < 1):
            raise InputError(f"--tol must lie between 0 and 1, got {self.tol!r}")
        return self


def default_method(n_dofs, ranks=1, nev=None, positions=False, stressed=False):
    """The method ``auto`` takes for ``n_dofs`` = 3N on ``ranks`` ranks, for ``nev`` modes
    (``positions``: the particle positions and box are at hand): ``chebyshev`` for
    nev <= 3N / CHEBYSHEV_AUTO_DOFS (it needs the positions; for more modes its cut
    rises into the spectrum and the factorisation of sinvert-checked pays). For the
    stressed K (``stressed``) sinvert-checked wherever it is the fall-back: the plane
    waves bound K's dense soft band poorly, so chebyshev's cut lies far above the wanted
    eigenvalues (measured: docs/methods.md, "What auto picks")."""
    if n_dofs <= DENSE_AUTO:
        return "dense"
    if stressed and n_dofs <= BLOCK_AUTO:
        return "sinvert-checked"
    if positions and nev is not None and nev <= n_dofs / CHEBYSHEV_AUTO_DOFS:
        return "chebyshev"
    if n_dofs <= BLOCK_AUTO:
        return "sinvert-checked"
    return "sinvert" if n_dofs <= SINVERT_AUTO else "sinvert-cg"


def default_tol(method):
    """The default relative tolerance of each method (``--tol``)."""
    return BLOCK_TOL if method in BLOCK_METHODS + KRYLOV_METHODS else 1e-10


def lowest_modes(comm, H, nev, method="auto", tol=None, max_it=None, zero_tol=1e-9,
                 keep_vectors=True, positions=None, box=None, logger=None):
    """The ``nev`` lowest non-translation eigenpairs of the symmetric H (collective).

    ``nev`` may be ``"all"`` with the dense method. Raises :class:`FloppyError`
    for extra zero modes, and :class:`ConvergenceError` (carrying the converged
    :class:`Modes` as ``exc.modes``) when fewer than ``nev`` pairs converge.
    With a ``logger`` (on every rank or on none) the wall time is estimated early.
    """
    n_dofs = H.getSize()[0]
    if method not in METHODS:
        raise InputError(f"--method must be one of {', '.join(METHODS)}, got {method!r}")
    if method == "auto":
        method = default_method(n_dofs, comm.Get_size(), None if nev == "all" else nev,
                                positions is not None and box is not None,
                                bool(H.getAttr("granmpi_stressed")))
    if nev == "all":
        if method != "dense":
            raise InputError("--nev all needs the dense method")
        nev = n_dofs - 3
    if not isinstance(nev, (int, np.integer)) or not 1 <= nev <= n_dofs - 3:
        raise InputError(f"--nev must be between 1 and 3N - 3 = {n_dofs - 3}, got {nev!r}")
    threshold = zero_threshold(H, zero_tol)
    if tol is None:
        tol = default_tol(method)
    try:
        if method == "dense":
            if logger:
                dense_estimate(comm, logger, n_dofs)
            modes = dense_modes(comm, H, nev, threshold)
        elif method == "sinvert-checked":
            modes = sinvert_checked_modes(comm, H, nev, tol, max_it, threshold, logger)
        elif method == "chebyshev":
            modes = chebyshev_modes(comm, H, nev, tol, max_it, threshold, positions, box, logger)
        elif method in BLOCK_METHODS:
            modes = block_lobpcg_modes(comm, H, nev, method, tol, max_it, threshold, positions,
                                       box, logger)
        else:
            modes = slepc_modes(comm, H, nev, method, tol, max_it, threshold, logger)
    except (FloppyError, PETSc.Error) as exc:
        if not H.getAttr("granmpi_stressed"):
            raise
        what = (f"{exc}. With the stressed K a negative eigenvalue counts as one too"
                if isinstance(exc, FloppyError) else
                f"the factorisation of the shifted stressed K failed ({str(exc).strip()})")
        raise not_at_minimum(what, H.getAttr("granmpi_max_force")) from None
    if H.getAttr("granmpi_stressed") and len(modes.eigenvalues) and modes.eigenvalues[0] < 0:
        raise not_at_minimum(f"the stressed K has a negative eigenvalue "
                             f"{modes.eigenvalues[0]:.3e}", H.getAttr("granmpi_max_force"))
    modes.residuals = true_residuals(H, modes.eigenvalues, modes.vectors)
    modes.settings.update(zero_threshold=threshold, n_requested=int(nev))
    if not keep_vectors:
        modes.vectors = np.zeros((len(modes.eigenvalues), 0))
    if len(modes.eigenvalues) < nev:
        hint = ("raise --max-it or --tol" if method in BLOCK_METHODS else
                "the missed-copy check's fall-back to sinvert-block stopped short: try "
                "--method sinvert-block with --max-it or --tol" if "fallback" in modes.settings
                else "raise --max-it (its block Krylov-Schur's restarts) or --tol"
                if method in KRYLOV_METHODS
                else "raise -granmpi_eps_max_it or change -granmpi_eps_type")
        exc = ConvergenceError(
            f"{method}: only {len(modes.eigenvalues)} of {nev} eigenpairs converged to "
            f"tol {tol:g}; {hint}")
        exc.modes = modes
        raise exc
    return modes

"""The lowest non-zero vibrational modes of the Hessian, with SLEPc.

``lowest_modes(comm, H, nev)`` returns the ``nev`` smallest eigenvalues
lambda_l of H above the three uniform translations, which are deflated (SLEPc
keeps its search space orthogonal to them), never returned as soft modes.
Methods:

- ``sinvert-block``: granmpi's own block LOBPCG (:mod:`granmpi.lobpcg`)
  preconditioned by the exact inverse (H - sigma I)^-1, applied as one block
  triangular solve per iteration with a sparse Cholesky factor (CHOLMOD on
  one rank; on several ranks every rank factors the whole matrix with CHOLMOD
  and solves a share of the block's columns, so solves and the dense block
  work split across ranks while the factorisation does not), from a start
  block of plane waves of the lowest |n|^2 shells (:mod:`granmpi.planewaves`;
  ``positions`` and ``box`` given) or a deterministic pseudo-random block.
  Block of nev + max(8, nev / 5) columns, so a degenerate shell is not cut
  in two. Stops when every one of the nev lowest has ``||H e - lambda e|| <=
  tol lambda`` (default 1e-9); the default for 3000 < 3N <= ``BLOCK_AUTO``
  on several ranks until ``sinvert-checked`` became faster there too (N = 16000,
  2 ranks: 13.8 / 14.2 s against 20.6 / 19.2 s; N = 64000: 123.9 against 133.9 s).
  The products with H and the preconditioner applications
  are counted in ``settings``.
- ``sinvert-checked``: granmpi's block Krylov-Schur (:mod:`granmpi.krylov`, a
  thick-restart block Lanczos) on (H - sigma I)^-1 with the CHOLMOD factor, in
  blocks of ``KRYLOV_BLOCK`` = 8 columns (a block solve of 8 costs what 2.6 single
  solves cost: each reads the whole factor), then a missed-copy check with the
  same factor, falling back to ``sinvert-block`` (same factor again) when it
  fails; the default for 3000 < 3N <= ``BLOCK_AUTO`` on any number of ranks
  where ``chebyshev`` is not (more than 3N / 600 modes, or no positions given)
  (N = 16000, 50 modes, 1 rank: 12.0 s, SLEPc's Krylov-Schur with CHOLMOD 14.7 s,
  with MUMPS 27.2 s).
  It stops on the true residual ``||H e - lambda e|| <= tol lambda`` (default
  1e-9), which its Krylov decomposition gives for every Ritz pair from one
  product of H with the next block; pairs still above tol after the final
  recomputation are refined by the block LOBPCG with the same factor
  (``settings["refine"]``; the Krylov solve runs at tol / ``KRYLOV_TOL_DIVISOR``).
  A Krylov space from b start columns holds min(b, m) copies of an exactly
  degenerate eigenvalue of multiplicity m (a crystal's shells: of the 24 copies
  of the lowest shell of the FCC crystal of the tests it returned 16, then the
  next shell): true eigenpairs, not the lowest. A miss needs m > b, and then at
  least b copies are among the returned pairs, so the check runs only when
  ``KRYLOV_BLOCK`` or more returned eigenvalues lie within ``CHECK_CLUSTER`` =
  1e-3 relative of one another (never on a jammed packing, whose eigenvalues are
  about 2 % apart; ``settings["check"]["ran"]`` and ``largest_cluster`` record
  it). The check: ``CHECK_STEPS`` iterations of the block LOBPCG with
  ``CHECK_BLOCK`` columns (the deterministic block), constrained to the
  complement of the translations and the returned eigenvectors. Its Ritz values
  are upper bounds of the complement's eigenvalues, so one below lambda_nev
  (less a margin: ``CHECK_MARGIN`` relative, or the coupling the residuals
  allow if larger) proves a missed copy, and no complete set can fail; copies
  AT lambda_nev (a shell cut at the top) are an equally valid choice and pass.
  Each LOBPCG iteration contains the block inverse-iteration step in its search
  space, at the same cost (one block solve), and converges faster: with 16
  columns, a copy missed at lambda_m is seen after 2 iterations when lambda_m <=
  0.6 lambda_nev, after 4 when lambda_m <= 0.9 lambda_nev and after 6 up to
  lambda_m = 0.985 lambda_nev (jammed N = 2000, nev 50, one returned vector left
  out), the error falling by about ((lambda_m - sigma) / (lambda_c - sigma))^2
  per step (lambda_c: the complement's eigenvalue beyond the block). The check
  does not add the copies it sees: a miss shows that this spectrum defeats the
  Krylov space, so the block LOBPCG starts again from its deterministic block
  (not from the Krylov pairs, whose copies of higher shells take block columns).
  Cost: 16 x 6 = 96 columns in 6 block solves (1.5 s at N = 16000). Recorded in
  ``settings["check"]`` (columns, steps, lowest Ritz value, bound, the count
  below it, ``missed``, ``fallback``) and after a fall-back
  ``settings["fallback"]`` (its iterations and work). On several ranks every
  rank factors the whole matrix, as ``sinvert-block`` does, and solves a share
  of each block's columns.
- ``chebyshev``: the same block Krylov-Schur (:mod:`granmpi.krylov`) on a
  Chebyshev polynomial filter of H, A = T_d((c - H) / e), which stays within
  [-1, 1] on [cut, upper] and grows as cosh(d arccosh x) below the cut: products
  with H only (d per filtered column), no factorisation and no preconditioner,
  so memory is the basis plus H and the work splits across ranks with the rows.
  A plain Lanczos on H needs thousands of columns here (2000 to 5000 at N = 16000,
  50 modes, against 175 solves for shift-and-invert) because lambda_nev /
  lambda_max is small, and its Gram-Schmidt against a basis of 160 columns costs
  more than the products; the filter widens the relative gaps of the lowest
  eigenvalues (lambda_50's to lambda_51 at N = 16000: 4e-5 of the spectrum's width
  for H, 3e-3 for a filter of degree 10 cut at lambda_80), so 200 to 500 filtered
  columns do, at about as many products in all (measured: docs/benchmarks/modes-methods-16000.md).
  The filter's ends: ``upper`` bounds lambda_max (the top Ritz value of
  ``CHEBYSHEV_UPPER_STEPS`` Lanczos steps plus its residual, times
  ``CHEBYSHEV_UPPER_SAFETY``); the cut is the ceil(1.6 nev)-th Ritz value of H
  on the plane waves of the lowest shells (an upper bound of lambda_ceil(1.6 nev)
  by Cauchy interlacing, so every wanted eigenvalue lies below it), at least 1.25
  times the nev-th; degree d = ceil(2 sqrt(upper / cut)), so cosh(d arccosh x(0))
  is about the same at any N and the products grow as sqrt(upper / cut), as the
  box side L. It needs ``positions`` and ``box``. Blocks, basis and restarts as
  for ``sinvert-checked``; its true residuals come from one block product of H with
  the wanted Ritz vectors at each test (``PREDICT``-screened), and the eigenvalues
  are their Rayleigh quotients. The missed-copy check and refinement are
  ``sinvert-checked``'s; they need block solves, so H - sigma I is factored only
  when the check has to run (a near-degenerate spectrum: a crystal), never on a
  jammed packing (``settings["factored"]``).
- ``lobpcg-amg``: the same block LOBPCG with one GAMG V-cycle on H - sigma I
  as preconditioner: memory linear in N.
- ``sinvert``: Krylov-Schur on (H - sigma I)^-1 with a small negative target
  sigma (so H - sigma I is positive definite despite the zero modes) and a
  sparse Cholesky factorisation (one solve at a time): CHOLMOD on one rank
  (1.7 times faster than MUMPS with PORD at N = 16000, 50 modes: 16.8
  against 29.3 s), MUMPS on several. The default from ``BLOCK_AUTO`` up to
  3N = 600000, unchecked (a crystal that large would need ``sinvert-checked``
  by name).
- ``sinvert-cg``: the same Krylov-Schur on (H - sigma I)^-1, each solve by
  CG preconditioned by algebraic multigrid (GAMG; its default near-null space
  for block size 3 is the three translations) to a relative residual of
  ``INNER_RTOL`` instead of a factorisation: memory linear in N; the default
  beyond 3N = 600000. At N = 8000 (100 modes, 2 ranks) 3 times slower than
  ``sinvert`` with MUMPS, at half its memory, and 6 times faster than
  ``lobpcg``.
- ``lobpcg``: LOBPCG preconditioned by GAMG; memory linear in N.
- ``davidson``: generalised Davidson with the same preconditioner.
- ``dense``: LAPACK on the gathered matrix (3N <= 30000): every mode, for
  Fig. 1 of the paper.

The block methods read ``-granmpi_st_pc_type``, ``-granmpi_st_pc_factor_mat_solver_type``
and the GAMG options under the same prefix. Every SLEPc object carries the options
prefix ``granmpi_`` so ``-granmpi_eps_type``,
``-granmpi_st_type``, ``-granmpi_st_ksp_type``, ``-granmpi_st_pc_type`` or
``-granmpi_eps_tol`` on the command line override the defaults set here
(``setFromOptions`` comes last). Residuals ``||H e - lambda e||`` are
recomputed for every returned pair. A Hessian with more zero modes than the
translations (rattlers left in, a floppy cluster) is an error, not a list of
soft modes.

With a ``logger``, each method logs an estimate of its wall time early, from
its own work count (timing only; the results are the same without it): the
factorisation or preconditioner set-up is timed, then the first iteration
(a block LOBPCG iteration, a (block) Krylov-Schur restart, a SLEPc LOBPCG or Davidson
iteration) times the iterations the method is expected to take after it,
each at ``LATER_FRACTION`` of the first's cost (``EXPECTED_ITERATIONS``,
measured in ``docs/benchmarks/modes-methods-*.md``;
for SLEPc's ``lobpcg`` and ``davidson``, with no measured count, their
iteration limit: an upper bound, logged as ``at most``); ``dense`` from n^3
at a measured rate.
"""

import time

from dataclasses import dataclass, field

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from ..errors import ConvergenceError, GranmpiError, InputError
from ..log import Estimate, seconds_text
from ..params import MODE_METHODS as METHODS
from ..params import config

__all__ = ["METHODS", "Modes", "ModesConfig", "FloppyError", "lowest_modes", "default_method"]

BLOCK_METHODS = ("sinvert-block", "lobpcg-amg")  # granmpi's own block LOBPCG (granmpi/lobpcg.py)
DENSE_AUTO = 3000       # dofs up to which 'auto' takes the dense path
BLOCK_AUTO = 200_000    # dofs up to which 'auto' takes sinvert-block (measured: docs/benchmarks)
SINVERT_AUTO = 600_000  # dofs up to which 'auto' takes shift-and-invert
SINVERT_METHODS = ("sinvert", "sinvert-checked", "sinvert-cg")  # (block) Krylov-Schur on (H - sigma I)^-1
CHECK_BLOCK = 16        # sinvert-checked: columns of the missed-copy check
CHECK_STEPS = 6         # sinvert-checked: LOBPCG iterations (block solves) of the check
# sinvert-checked's block Krylov-Schur (granmpi/krylov.py): blocks of KRYLOV_BLOCK columns (a
# block solve of 8 costs 2.6 single solves at N = 16000), a basis of max(KRYLOV_BASIS nev,
# nev + KRYLOV_BASIS_EXTRA) columns, max(KRYLOV_KEEP nev, nev + KRYLOV_KEEP_EXTRA) kept at a
# restart. N = 16000, solve columns to 1e-9: nev 50 296 in 37 block solves (basis 160, keep
# 80; Krylov-Schur: 175 single solves); nev 10 152 to 160 (basis 80 to 96; a basis of 34
# took 192), nev 20 240 to 256 (basis 96 to 128; 64 took 584), nev 30 240 (basis 128;
# docs/benchmarks/modes-methods-16000.md)
KRYLOV_BLOCK = 8
KRYLOV_BASIS, KRYLOV_BASIS_EXTRA = 3.2, 80
KRYLOV_KEEP, KRYLOV_KEEP_EXTRA = 1.6, 24
KRYLOV_MAX_RESTARTS = 200
# it stops on the true residual (from its Krylov decomposition) at tol / KRYLOV_TOL_DIVISOR;
# the pairs the final check still finds above tol are refined by block LOBPCG
KRYLOV_TOL_DIVISOR = 1.0
CHECK_MARGIN = 1e-6     # a Ritz value below lambda_nev (1 - this) is a missed copy
# the check runs when at least a block's worth (KRYLOV_BLOCK) of the returned eigenvalues lie
# within this relative distance of one another (a crystal's shell, or a near-degenerate one)
CHECK_CLUSTER = 1e-3
KRYLOV_METHODS = ("sinvert-checked", "chebyshev")  # granmpi's block Krylov-Schur (krylov.py)
# chebyshev: block Krylov-Schur on a Chebyshev filter T_d((c - H) / e) of H (products only).
# The cut (the filter's lower end) lies above lambda_nev: the Ritz values of H on the
# plane waves of the lowest shells with at least CHEBYSHEV_CUT_AT nev columns are upper
# bounds of the eigenvalues of the same rank (Cauchy interlacing), so their
# ceil(CHEBYSHEV_CUT_AT nev)-th bounds lambda_ceil(1.6 nev), and the cut is at least
# CHEBYSHEV_CUT_MIN times the nev-th (a crystal's plane waves are exact: a shell cut at
# nev would otherwise put lambda_nev at the cut). The upper end bounds lambda_max:
# the largest Ritz value of CHEBYSHEV_UPPER_STEPS Lanczos steps plus its residual norm
# (an eigenvalue lies within it; the top of the spectrum converges first: 7.276 to 4
# digits in 20 steps at N = 16000), times CHEBYSHEV_UPPER_SAFETY. An eigenvalue above
# `upper` would only come in if it beat the filter's growth below the cut, and any
# returned eigenvalue at or above the cut is an error.
# Degree d = ceil(CHEBYSHEV_DEGREE sqrt(upper / cut)): T_d(x(0)) ~ cosh(d sqrt(4 cut /
# upper)) ~ cosh(2 CHEBYSHEV_DEGREE) whatever N, so the Krylov columns needed stay about
# constant and the products grow as sqrt(upper / cut), about as L (measured:
# docs/benchmarks/modes-methods-16000.md)
CHEBYSHEV_CUT_AT, CHEBYSHEV_CUT_MIN = 1.6, 1.25
CHEBYSHEV_UPPER_STEPS, CHEBYSHEV_UPPER_SAFETY = 20, 1.01
CHEBYSHEV_DEGREE = 2.0
# blocks of 8 columns, as sinvert-checked (so its missed-copy check runs on clusters of 8):
# blocks of 4 took fewer products (50 modes: 4296 against 5346 at N = 16000, 6288 against
# 7962 at N = 64000; N = 512000 on 2 ranks 253 s against 343 s), but a cluster of 4 within
# 1e-3 would then set off the check, which factors H - sigma I. A product of 4 costs per
# column what one of 8 or 16 does (N = 16000: 0.63, 0.74, 0.75 ms; a single column 1.10 ms)
CHEBYSHEV_BLOCK = 8
# a smaller basis than sinvert-checked's: max(2.4 nev, nev + 56) columns, max(1.3 nev,
# nev + 16) kept (50 modes: 120 and 66 against 160 and 80), the basis being most of the
# memory at N = 512000 (2 ranks: 6.1 MB a column a rank); at N = 64000 on 2 ranks it
# took 23.3 s against 20.2 s with the larger one
CHEBYSHEV_SIZES = (2.4, 56, 1.3, 16)
# 'auto' takes chebyshev up to nev = 3N / CHEBYSHEV_AUTO_DOFS (with the positions). One
# rank, against sinvert-checked: N = 8000, 50 modes 2.9 against 3.3 s, 200 modes 22.9
# against 12.7 s; N = 16000, 50 modes 6.4 against 12.0 s, 100 modes 18.7 against 17.0 s,
# 200 modes 46.7 against 27.2 s; N = 2000, 200 modes (the demo) 6.7 against 3.4 s. The
# factorisation grows faster with N than the filter's work, so at N = 64000 the line
# lies further out
CHEBYSHEV_AUTO_DOFS = 600
# its block Krylov-Schur stops at this fraction of --tol: the final recomputation of the
# residuals (other BLAS blockings of the same sums) must not find a pair above --tol, or the
# refinement would factor H - sigma I, which at N = 512000 is out of reach
CHEBYSHEV_TOL_MARGIN = 0.9
PREFIX = "granmpi_"
BLOCK_TOL = 1e-9        # block methods: largest ||H e - lambda e|| / lambda
BLOCK_GUARD, BLOCK_GUARD_MIN = 0.2, 8  # block size: nev + max(8, 0.2 nev) columns
BLOCK_MAX_IT = 500
REDUNDANT_FACTOR = True  # block solves on several ranks: every rank factors the whole matrix
REDUNDANT_RECORD = ("redundant (every rank factors the whole matrix and solves a share of "
                    "the block's columns)")
INNER_RTOL = 1e-12      # CG tolerance of the sinvert-cg solves (residuals ~ 1e-11 at tol 1e-10)
# iterations each method takes, for the up-front estimate (nev 50, N = 16000 and 64000:
# sinvert-block 24 and 21, lobpcg-amg 61, sinvert 3 Krylov-Schur restarts; sinvert-checked's
# block Krylov-Schur 2 restarts at both, so 3 fills of its basis, the first the whole basis
# and the later ones half of it, as LATER_FRACTION says)
EXPECTED_ITERATIONS = {"sinvert-block": 25, "lobpcg-amg": 60, "sinvert": 3, "sinvert-checked": 3,
                       "sinvert-cg": 3, "chebyshev": 3}
# a later iteration costs about this fraction of the first: the block methods precondition
# only the columns not yet converged (N = 8000, nev 50: 0.96 s first, 0.09 s last, 8.3 s
# over 22), Krylov-Schur's later restarts extend a kept basis (4.5 s first, 3.8 s for two)
LATER_FRACTION = 0.5
DENSE_SECONDS_PER_N3 = 0.3e-9  # numpy eigh, one core here: 0.20 to 0.31 ns x n^3, n = 1500..4500


@config
class ModesConfig:
    """What ``granmpi modes`` computes: ``nev`` pairs (or 'all') by ``method`` to ``tol``
    (None: the method's default), the eigenvectors if ``store_vectors``, the elastic moduli
    if ``elastic``; fields and defaults from :data:`granmpi.params.SPEC`."""

    def check(self):
        if self.tol is not None and not (0 < self.tol < 1):
            raise InputError(f"--tol must lie between 0 and 1, got {self.tol!r}")
        return self


class FloppyError(GranmpiError):
    """The Hessian has zero modes beyond the three translations."""


@dataclass
class Modes:
    """Eigenpairs of H: this rank's rows of the eigenvectors, (K, 3 n_own)."""

    eigenvalues: np.ndarray
    residuals: np.ndarray
    vectors: np.ndarray
    method: str
    settings: dict = field(default_factory=dict)


def default_method(n_dofs, ranks=1, nev=None, positions=False, stressed=False):
    """The method ``auto`` takes for ``n_dofs`` = 3N on ``ranks`` ranks, for ``nev`` modes
    (``positions``: the particle positions and box are at hand): ``chebyshev`` for
    nev <= 3N / CHEBYSHEV_AUTO_DOFS (it needs the positions; for more modes its cut
    rises into the spectrum and the factorisation of sinvert-checked pays). For the
    stressed K (``stressed``) sinvert-checked wherever it is the fall-back: the plane
    waves bound K's dense soft band poorly, so chebyshev's cut lies far above the wanted
    eigenvalues (300 modes at N = 64000 on 2 ranks: 682.6 s against 212.2 s,
    docs/benchmarks/modes-stressed-64000.md)."""
    if n_dofs <= DENSE_AUTO:
        return "dense"
    if stressed and n_dofs <= BLOCK_AUTO:
        return "sinvert-checked"
    if positions and nev is not None and nev <= n_dofs / CHEBYSHEV_AUTO_DOFS:
        return "chebyshev"
    if n_dofs <= BLOCK_AUTO:
        return "sinvert-checked"
    return "sinvert" if n_dofs <= SINVERT_AUTO else "sinvert-cg"


# columns per block product when residuals are recomputed: a product of 16 columns runs
# near the rate of 64 and, at N = 512000 on 2 ranks, holds 3 x 98 MB instead of 3 x 393 MB
RESIDUAL_CHUNK = 16


def _residuals(H, values, vectors):
    """True residuals ||H e - lambda e|| of local eigenvector rows (collective): one
    block product with H per RESIDUAL_CHUNK pairs."""
    comm = H.getComm().tompi4py()
    return _block_residuals(comm, _h_products(comm, H), values, vectors)


def _zero_threshold(H, zero_tol):
    """Eigenvalues below this count as zero modes: zero_tol times the largest diagonal."""
    diag = H.getDiagonal()
    scale = diag.max()[1]
    diag.destroy()
    return zero_tol * scale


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
    threshold = _zero_threshold(H, zero_tol)
    if tol is None:
        tol = default_tol(method)
    try:
        if method == "dense":
            if logger:
                _dense_estimate(comm, logger, n_dofs)
            modes = _dense(comm, H, nev, threshold)
        elif method == "sinvert-checked":
            modes = _krylov(comm, H, nev, tol, max_it, threshold, logger)
        elif method == "chebyshev":
            modes = _chebyshev(comm, H, nev, tol, max_it, threshold, positions, box, logger)
        elif method in BLOCK_METHODS:
            modes = _block(comm, H, nev, method, tol, max_it, threshold, positions, box, logger)
        else:
            modes = _slepc(comm, H, nev, method, tol, max_it, threshold, logger)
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
    modes.residuals = _residuals(H, modes.eigenvalues, modes.vectors)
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


class _IterationEstimate:
    """The up-front estimate of an iterative method: set-up time, then its first iteration.

    ``setup()`` before and ``ready()`` after the factorisation or preconditioner
    set-up; ``iteration(it)`` at the end of iteration ``it`` (0: the start), on
    every rank: iteration 1's cost times the iterations expected after it is logged.
    """

    def __init__(self, comm, logger, method, limit):
        self.comm, self.logger, self.method = comm, logger, method
        self.expected = EXPECTED_ITERATIONS.get(method)
        self.bound = self.expected is None
        self.note = (f"as measured; a later one costs about {LATER_FRACTION:g} of the first"
                     if self.expected else "the limit: no measured count for this method")
        if self.bound:
            self.expected = int(limit)
        self.unit = ("block Krylov-Schur restarts" if method in KRYLOV_METHODS else
                     "Krylov-Schur restarts" if method in SINVERT_METHODS else "iterations")
        self.estimate = None

    def setup(self):
        self._t0 = time.perf_counter()

    def ready(self):
        what = "set-up" if self.method in ("sinvert-cg", "lobpcg-amg", "lobpcg", "davidson",
                                           "chebyshev") \
            else "factorisation"
        took = self.comm.allreduce(time.perf_counter() - self._t0, op=MPI.MAX)
        self.estimate = Estimate(self.comm, self.logger, f"modes ({self.method}, {what} "
                                 f"{took:.3g} s)", self.unit, self.note, self.bound)

    def iteration(self, it):
        if it == 0:
            self.estimate.start()
        elif it == 1:
            later = 1.0 if self.bound else LATER_FRACTION
            self.estimate.first_done(max(self.expected - 1, 0) * later, self.expected)


def _dense_estimate(comm, logger, n):
    """The dense path's estimate: n^3 at the measured eigh rate (nothing is timed)."""
    seconds = DENSE_SECONDS_PER_N3 * float(n) ** 3
    logger.info("modes (dense): 1 LAPACK eigh of order %d (an estimate from n^3 at %.2g ns, "
                "measured on one core), one takes about %s s", n, DENSE_SECONDS_PER_N3 * 1e9,
                seconds_text(seconds))


def default_tol(method):
    """The default relative tolerance of each method (``--tol``)."""
    return BLOCK_TOL if method in BLOCK_METHODS + KRYLOV_METHODS else 1e-10


# relative size of the perturbation of the plane-wave start (see _block)
PLANE_WAVE_NOISE = 1e-3


def _deterministic_block(lo, hi, count):
    """A start block that depends on the global row only (the same on any rank count)."""
    g = np.arange(lo, hi, dtype=np.float64)[:, None]
    j = np.arange(count, dtype=np.float64)[None, :]
    v = np.sin(g * 12.9898 + (j + 1.0) * 78.233) * 43758.5453
    return v - np.floor(v) - 0.5


def _dense_mat(comm, block, n_global):
    a = np.asfortranarray(block)
    return PETSc.Mat().createDense(((a.shape[0], n_global), (PETSc.DECIDE, a.shape[1])),
                                   array=a.ravel(order="F"), comm=comm)


def _from_dense(mat):
    return np.array(mat.getDenseArray(), order="C", copy=True)


def _block(comm, H, nev, method, tol, max_it, threshold, positions, box, logger=None):
    from .lobpcg import lobpcg
    from .planewaves import plane_wave_block

    n_global = H.getSize()[0]
    lo, hi = H.getOwnershipRange()
    block = _block_size(nev, n_global)
    if positions is not None and box is not None:
        start = plane_wave_block(positions, box, block)
        if comm.allreduce(start.shape[1], op=MPI.MIN) < block:
            start = None
        else:
            # On a crystal the plane waves are exact eigenvectors: unperturbed, the start is
            # an invariant subspace, every residual is zero at once, and the solver returns
            # the lowest of the start's waves, not the lowest modes (on FCC with 256 spheres,
            # nev 30: 17 % too high). A small perturbation that depends on the global row
            # only gives every mode a component, which the next iterations amplify.
            start = start + PLANE_WAVE_NOISE * _deterministic_block(lo, hi, start.shape[1])
    else:
        start = None
    origin = "plane waves"
    if start is None or start.shape[1] > n_global - 3:
        start, origin = _deterministic_block(lo, hi, block), "deterministic"
    constraints = _translation_columns(H)
    redundant = method == "sinvert-block" and comm.Get_size() > 1 and REDUNDANT_FACTOR
    max_it = max_it if max_it else BLOCK_MAX_IT
    timer = _IterationEstimate(comm, logger, method, max_it) if logger else None
    if timer:
        timer.setup()
    ksp, shifted, gathered = _shifted_ksp(comm, H, _target(threshold), redundant,
                                          factor=method == "sinvert-block")
    try:
        ksp.setUp()
        if timer:
            timer.ready()
        pc = ksp.getPC()
        apply_t, factored = _shifted_solves(comm, H, ksp, redundant, method)
        apply_h = _h_products(comm, H)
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
                        pc_applications=int(result.applications), options=_prefixed_options())
    finally:
        ksp.destroy()
        shifted.destroy()
        if gathered is not None:
            gathered.destroy()
    values = result.values
    n_zero = int(np.sum(values < threshold))
    if n_zero:
        raise _floppy(n_zero, threshold)
    n_conv = result.converged
    return Modes(values[:n_conv].copy(), None, np.ascontiguousarray(result.vectors[:, :n_conv].T),
                 method, settings)


def _krylov_sizes(nev, n_global, block=KRYLOV_BLOCK, sizes=None):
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


def _krylov(comm, H, nev, tol, max_it, threshold, logger=None):
    """sinvert-checked: granmpi's block Krylov-Schur on (H - sigma I)^-1 with a sparse
    Cholesky factor, then the missed-copy check with the same factor (``_checked``)."""
    from .krylov import ShiftInvert, block_krylov_schur

    n_global = H.getSize()[0]
    lo, hi = H.getOwnershipRange()
    constraints = _translation_columns(H)
    sigma = _target(threshold)
    redundant = comm.Get_size() > 1 and REDUNDANT_FACTOR
    block, basis, keep = _krylov_sizes(nev, n_global)
    max_restarts = max_it if max_it else KRYLOV_MAX_RESTARTS
    krylov_tol = float(tol) / KRYLOV_TOL_DIVISOR
    timer = _IterationEstimate(comm, logger, "sinvert-checked", max_restarts) if logger else None
    if timer:
        timer.setup()
    ksp, shifted, gathered = _shifted_ksp(comm, H, sigma, redundant)
    try:
        ksp.setUp()
        if timer:
            timer.ready()
            timer.iteration(0)
        pc = ksp.getPC()
        apply_t, factored = _shifted_solves(comm, H, ksp, redundant, "sinvert-checked")
        if not factored:
            raise InputError("sinvert-checked needs a factorisation "
                             f"(-{PREFIX}st_pc_type cholesky), got {pc.getType()}")
        apply_h = _h_products(comm, H)
        cycles = [0]

        def monitor(restarts, *_):
            if timer and restarts > cycles[-1]:  # once per restart
                cycles.append(restarts)
                timer.iteration(restarts)

        result = block_krylov_schur(comm, apply_t, ShiftInvert(sigma, apply_h),
                                    _deterministic_block(lo, hi, block), nev, krylov_tol,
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
                        options=_prefixed_options())
        values, vectors = _converged_pairs(result, nev, threshold)
        values, vectors = _checked(comm, H, apply_t, apply_h, nev, values, vectors,
                                   constraints, tol, threshold, settings, block, logger)
    finally:
        ksp.destroy()
        shifted.destroy()
        if gathered is not None:
            gathered.destroy()
    return Modes(values, None, vectors, "sinvert-checked", settings)


def _converged_pairs(result, nev, threshold):
    """The block Krylov-Schur's leading converged pairs, at most nev (the check needs
    nev of them: with fewer it is skipped), as (values, rows of vectors); extra zero
    modes are refused."""
    values = result.values
    n_zero = int(np.sum(values < threshold))
    if n_zero:
        raise _floppy(n_zero, threshold)
    n_conv = min(result.converged, nev)
    return values[:n_conv], np.ascontiguousarray(result.vectors[:, :n_conv].T)


def _spectrum_upper_bound(comm, apply_h, lo, hi, constraints, steps=None):
    """An upper bound of lambda_max(H): ``steps`` Lanczos steps (full reorthogonalisation,
    a start that depends on the global row only), the largest Ritz value plus its
    residual norm, times CHEBYSHEV_UPPER_SAFETY (collective)."""
    from .lobpcg import _gram, _norms

    steps = CHEBYSHEV_UPPER_STEPS if steps is None else steps
    v = _deterministic_block(lo, hi, 1)
    v = v - constraints @ _gram(comm, constraints, v)
    q = v / _norms(comm, v)[0]
    t = np.zeros((steps + 1, steps + 1))  # Q^T H Q from the Gram-Schmidt coefficients
    for k in range(steps):
        w = apply_h(q[:, k:k + 1])
        for _ in range(2):  # against the translations and the whole basis, twice
            w = w - constraints @ _gram(comm, constraints, w)
            c = _gram(comm, q, w)
            w = w - q @ c
            t[:k + 1, k] += c[:, 0]
        norm = float(_norms(comm, w)[0])
        t[k + 1, k] = norm
        if norm <= 1e-12 * np.abs(t[:k + 1, :k + 1]).max():  # an invariant space: exact
            break
        q = np.hstack([q, w / norm])
    k += 1
    ritz, s = np.linalg.eigh(_symmetric(t[:k, :k]))
    # the top Ritz pair's residual: ||H y - theta y|| = beta_k |s_k|
    return CHEBYSHEV_UPPER_SAFETY * (float(ritz[-1]) + t[k, k - 1] * abs(s[-1, -1]))


def _plane_wave_cut(comm, apply_h, positions, box, nev, constraints, room):
    """The filter's cut: from the Ritz values of H on the plane waves of the lowest shells
    (upper bounds of lambda_1, lambda_2, ...: Cauchy interlacing), the
    ceil(CHEBYSHEV_CUT_AT nev)-th, at least CHEBYSHEV_CUT_MIN times the nev-th
    (collective). Returns (cut, the plane-wave columns used)."""
    from .lobpcg import DROP, _gram
    from .planewaves import plane_wave_block

    want = min(int(np.ceil(CHEBYSHEV_CUT_AT * nev)), room)
    waves = plane_wave_block(positions, box, want)
    if comm.allreduce(waves.shape[1], op=MPI.MIN) < want:
        waves = waves[:, :0]
    # Rayleigh-Ritz on the waves without the translations, H applied RESIDUAL_CHUNK
    # columns at a time (at N = 512000 the waves alone are 0.6 GB a rank)
    hw = np.empty((waves.shape[1], waves.shape[1]))
    for at in range(0, waves.shape[1], RESIDUAL_CHUNK):
        part = slice(at, at + RESIDUAL_CHUNK)
        waves[:, part] -= constraints @ _gram(comm, constraints, waves[:, part])
    for at in range(0, waves.shape[1], RESIDUAL_CHUNK):
        part = slice(at, at + RESIDUAL_CHUNK)
        hw[:, part] = _gram(comm, waves, apply_h(np.ascontiguousarray(waves[:, part])))
    gram = _gram(comm, waves, waves)
    scale = np.sqrt(np.maximum(np.diag(gram), np.finfo(float).tiny))
    w, u = np.linalg.eigh(_symmetric(gram / scale[:, None] / scale[None, :]))
    keep = w > DROP * w.max() if len(w) else w > 0
    if int(keep.sum()) < want:
        raise InputError(f"chebyshev: the plane waves of the box give only {int(keep.sum())} "
                         f"independent columns, fewer than the {want} its cut needs for "
                         f"nev {nev}: use --method sinvert-checked")
    to_orthonormal = u[:, keep] / np.sqrt(w[keep]) / scale[:, None]
    ritz = np.linalg.eigvalsh(_symmetric(to_orthonormal.T @ hw @ to_orthonormal))
    return max(float(ritz[want - 1]), CHEBYSHEV_CUT_MIN * float(ritz[nev - 1])), int(keep.sum())


def _symmetric(a):
    return 0.5 * (a + a.T)


class _LazySolves:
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
            ksp, shifted, gathered = _shifted_ksp(self.comm, self.H, self.sigma, self.redundant)
            self.objects = (ksp, shifted, gathered)
            ksp.setUp()
            apply_t, factored = _shifted_solves(self.comm, self.H, ksp, self.redundant,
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


def _chebyshev(comm, H, nev, tol, max_it, threshold, positions, box, logger=None):
    """chebyshev: granmpi's block Krylov-Schur on a Chebyshev polynomial filter of H
    (products with H only, no factorisation), then the missed-copy check as for
    sinvert-checked, which factors H - sigma I only if it has to run (``_checked``)."""
    from .krylov import Chebyshev, block_krylov_schur

    if positions is None or box is None:
        raise InputError("chebyshev needs the particle positions and the box (its filter's "
                         "cut comes from plane waves): use --method sinvert-checked")
    n_global = H.getSize()[0]
    lo, hi = H.getOwnershipRange()
    constraints = _translation_columns(H)
    block, basis, keep = _krylov_sizes(nev, n_global, CHEBYSHEV_BLOCK, CHEBYSHEV_SIZES)
    max_restarts = max_it if max_it else KRYLOV_MAX_RESTARTS
    krylov_tol = float(tol) * CHEBYSHEV_TOL_MARGIN
    timer = _IterationEstimate(comm, logger, "chebyshev", max_restarts) if logger else None
    if timer:
        timer.setup()
    count = [0]
    apply_products = _h_products(comm, H)

    def apply_h(x):
        count[0] += x.shape[1]
        return apply_products(x)

    upper = _spectrum_upper_bound(comm, apply_h, lo, hi, constraints)
    cut, waves = _plane_wave_cut(comm, apply_h, positions, box, nev, constraints,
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

    solves = _LazySolves(comm, H, _target(threshold), logger)
    try:
        result = block_krylov_schur(comm, filt, filt, _deterministic_block(lo, hi, block), nev,
                                    krylov_tol, basis, keep, max_restarts,
                                    constraints=constraints, monitor=monitor)
        settings = dict(eps_type="granmpi-krylov-schur", st_type="chebyshev",
                        degree=degree, cut=cut, upper=upper, plane_waves=int(waves),
                        start="deterministic", block_size=int(block), basis=int(basis),
                        keep=int(keep), krylov_schur_tol=krylov_tol, tol=float(tol),
                        max_it=int(max_restarts), iterations=int(result.restarts),
                        filter_columns=int(result.applications),
                        setup_products=int(setup_products), options=_prefixed_options())
        values, vectors = _converged_pairs(result, nev, threshold)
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
            values, vectors = _checked(comm, H, solves, apply_h, nev, values, vectors,
                                       constraints, tol, threshold, settings, block, logger)
        settings.update(h_products=int(count[0]), factored=solves.apply is not None,
                        factor_seconds=solves.seconds)
    finally:
        solves.destroy()
    return Modes(values, None, vectors, "chebyshev", settings)


def _block_size(nev, n_global):
    """The block methods' block: nev + max(8, nev / 5) columns, so a shell is not cut in two."""
    return min(nev + max(BLOCK_GUARD_MIN, int(np.ceil(BLOCK_GUARD * nev))), n_global - 3)


def _shifted_ksp(comm, H, sigma, redundant, factor=True):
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
        gathered = _gather_matrix(comm, shifted)
        ksp.setOperators(gathered)
    else:
        ksp.setOperators(shifted)
    ksp.setType(PETSc.KSP.Type.PREONLY)
    pc = ksp.getPC()
    if factor:
        pc.setType(PETSc.PC.Type.CHOLESKY)
        pc.setFactorSolverType(_factor_package(PETSc.COMM_SELF if redundant else comm))
    else:
        pc.setType(PETSc.PC.Type.GAMG)
    ksp.setFromOptions()
    return ksp, shifted, gathered


def _shifted_solves(comm, H, ksp, redundant, method):
    """Block solves r -> (H - sigma I)^-1 r (or V-cycles) with a set-up ``_shifted_ksp``:
    (apply_t, factored)."""
    pc = ksp.getPC()
    n_global = H.getSize()[0]
    lo, hi = H.getOwnershipRange()
    factored = pc.getType() in ("cholesky", "lu")
    solve = pc.getFactorMatrix().matSolve if factored else pc.matApply
    if not redundant:
        return _block_solves(comm, solve, n_global), factored
    if not factored:
        raise InputError(f"{method} on several ranks needs a factorisation "
                         f"(-{PREFIX}st_pc_type cholesky), got {pc.getType()}")
    return _ColumnSplit(comm, lo, hi, n_global, solve), factored


def _target(threshold):
    """The shift sigma of every shift-and-invert method: small and negative, so that
    H - sigma I is positive definite despite the zero modes."""
    return -max(threshold, 1e-12) * 1e3


def _translation_columns(H):
    """This rank's rows of the three orthonormal translations, as the columns of an array."""
    from ..operators import translation_vectors

    translations = translation_vectors(H)
    constraints = _columns(translations)
    for v in translations:
        v.destroy()
    return constraints


def _columns(vecs):
    """This rank's rows of a list of PETSc Vecs, as the columns of an array."""
    return np.stack([v.getArray().copy() for v in vecs], axis=1)


def _h_products(comm, H):
    """Block products x -> H x of this rank's rows (one MatMatMult; collective)."""
    n_global = H.getSize()[0]

    def apply_h(x):
        b = _dense_mat(comm, x, n_global)
        c = H.matMult(b)
        out = _from_dense(c)
        b.destroy()
        c.destroy()
        return out

    return apply_h


def _block_solves(comm, solve, n_global):
    """Block solves r -> (H - sigma I)^-1 r with a distributed factor's ``matSolve``."""

    def apply_t(r):
        b = _dense_mat(comm, r, n_global)
        y = _dense_mat(comm, np.zeros_like(r), n_global)
        solve(b, y)
        out = _from_dense(y)
        b.destroy()
        y.destroy()
        return out

    return apply_t


def _gather_matrix(comm, mat):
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


class _ColumnSplit:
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


def _factor_package(comm):
    """CHOLMOD (SuiteSparse, nested-dissection/AMD orderings) on one rank, else MUMPS."""
    if comm.Get_size() == 1 and PETSc.Sys.hasExternalPackage("suitesparse"):
        return "cholmod"
    if PETSc.Sys.hasExternalPackage("mumps"):
        return "mumps"
    return "petsc"


def not_at_minimum(what, max_force):
    """The error for a stressed K that is not positive semi-definite, naming the largest force."""
    force = float("nan") if max_force is None else max_force
    return FloppyError(
        f"{what}: K is positive semi-definite only at a true minimum, and this packing's "
        f"largest force is {force:.3e} k sigma; minimise it again (granmpi pack --from ... "
        "--relax) or use the unstressed H")


def _floppy(count, threshold):
    return FloppyError(
        f"the Hessian has {count} zero modes (eigenvalues below {threshold:.2e}) beyond the "
        "three translations: rattlers left in, or a floppy cluster; remove rattlers "
        "(granmpi pack --min-contacts 4) or use another packing")


def _dense(comm, H, nev, threshold):
    from ..operators import to_dense

    dense = to_dense(H)
    values, vectors = np.linalg.eigh(dense)
    n_zero = int(np.sum(values < threshold))
    if n_zero > 3:
        raise _floppy(n_zero - 3, threshold)
    lo, hi = H.getOwnershipRange()
    return Modes(values[3:3 + nev].copy(), None, np.ascontiguousarray(vectors[lo:hi, 3:3 + nev].T),
                 "dense", dict(solver="LAPACK syevd (numpy.linalg.eigh)"))


def _configure(eps, method, nev, tol, max_it, threshold):
    from slepc4py import SLEPc

    st = eps.getST()
    ksp = st.getKSP()
    pc = ksp.getPC()
    if method in SINVERT_METHODS:
        eps.setType(SLEPc.EPS.Type.KRYLOVSCHUR)
        st.setType(SLEPc.ST.Type.SINVERT)
        eps.setTarget(_target(threshold))
        eps.setWhichEigenpairs(SLEPc.EPS.Which.TARGET_MAGNITUDE)
        if method != "sinvert-cg":
            ksp.setType(PETSc.KSP.Type.PREONLY)
            pc.setType(PETSc.PC.Type.CHOLESKY)
            # CHOLMOD on one rank: 1.7 times faster than MUMPS (PORD) at N = 16000
            pc.setFactorSolverType(_factor_package(eps.getComm().tompi4py()))
        else:
            ksp.setType(PETSc.KSP.Type.CG)
            pc.setType(PETSc.PC.Type.GAMG)
            ksp.setTolerances(rtol=INNER_RTOL, atol=0.0, max_it=20_000)
    else:
        eps.setType(SLEPc.EPS.Type.LOBPCG if method == "lobpcg" else SLEPc.EPS.Type.GD)
        eps.setWhichEigenpairs(SLEPc.EPS.Which.SMALLEST_REAL)
        st.setType(SLEPc.ST.Type.PRECOND)
        ksp.setType(PETSc.KSP.Type.PREONLY)
        pc.setType(PETSc.PC.Type.GAMG)
    if method == "lobpcg":
        # a few guard vectors beyond nev: the block's last pairs converge slowly
        eps.setDimensions(nev + max(4, nev // 5))
    else:
        eps.setDimensions(nev)
    default_it = 20_000 if method in ("lobpcg", "davidson") else PETSc.DEFAULT
    eps.setTolerances(tol, max_it if max_it else default_it)


def _slepc(comm, H, nev, method, tol, max_it, threshold, logger=None):
    from slepc4py import SLEPc

    from ..operators import translation_vectors

    translations = translation_vectors(H)
    eps = SLEPc.EPS().create(comm)
    try:
        eps.setOperators(H)
        eps.setProblemType(SLEPc.EPS.ProblemType.HEP)
        eps.setOptionsPrefix(PREFIX)
        _configure(eps, method, nev, tol, max_it, threshold)
        eps.setDeflationSpace(translations)
        eps.setFromOptions()
        if logger:  # the set-up (factorisation) timed apart; solve() would do it first
            timer = _IterationEstimate(comm, logger, method, eps.getTolerances()[1])
            timer.setup()
            eps.setUp()
            timer.ready()
            timer.iteration(0)
            eps.setMonitor(lambda eps, its, *_: timer.iteration(its))
        eps.solve()
        st = eps.getST()
        settings = dict(eps_type=eps.getType(), st_type=st.getType(),
                        ksp_type=st.getKSP().getType(), pc_type=st.getKSP().getPC().getType(),
                        tol=eps.getTolerances()[0], max_it=eps.getTolerances()[1],
                        iterations=eps.getIterationNumber(),
                        options=_prefixed_options())
        n_conv = eps.getConverged()
        vr = H.createVecRight()
        pairs = []
        for i in range(n_conv):
            lam = eps.getEigenpair(i, vr).real
            pairs.append((lam, vr.getArray().copy()))
        vr.destroy()
        pairs.sort(key=lambda p: p[0])
        values = np.array([p[0] for p in pairs])
        n_zero = int(np.sum(values < threshold))
        if n_zero:
            raise _floppy(n_zero, threshold)
        values = values[:nev]
        lo, hi = H.getOwnershipRange()
        vectors = np.array([p[1] for p in pairs[:nev]]).reshape(len(values), hi - lo)
    finally:
        eps.destroy()
        for v in translations:
            v.destroy()
    return Modes(values, None, vectors, method, settings)


def _checked(comm, H, apply_t, apply_h, nev, values, vectors, constraints, tol, threshold,
             settings, block, logger=None):
    """The block Krylov-Schur pairs after the missed-copy check, or sinvert-block's if it
    failed, both with the same block solves ``apply_t`` (and products ``apply_h``).

    Records ``settings["check"]`` (and ``settings["fallback"]`` after a fall-back).
    With fewer than nev converged pairs nothing is checked: sinvert-block follows.
    """
    from .lobpcg import lobpcg

    n_global = H.getSize()[0]
    if len(values) < nev:  # the Krylov solve stopped short of nev pairs
        check = dict(block=0, steps=0, solves=0, h_products=0, lowest_ritz=None,
                     lambda_nev=None, bound=None, below=None, missed=None,
                     converged=len(values), fallback=None, ran=False, largest_cluster=None)
        outcome = f"block Krylov-Schur converged only {len(values)} of {nev} pairs"
    else:
        residuals = _block_residuals(comm, apply_h, values, vectors)
        cluster = _largest_cluster(values, CHECK_CLUSTER)
        if cluster < block:
            # from a start block of b columns the block Krylov space holds min(b, m) copies
            # of an eigenvalue of multiplicity m: a miss needs m > b, and then at least b
            # copies are among the returned pairs, within CHECK_CLUSTER of one another
            check = dict(block=0, steps=0, solves=0, h_products=0, lowest_ritz=None,
                         lambda_nev=float(values[-1]), bound=None, below=None, missed=False,
                         fallback=None, ran=False, largest_cluster=int(cluster))
            guard = _deterministic_block(*H.getOwnershipRange(), CHECK_BLOCK)
            outcome = (f"not needed: at most {cluster} of the pairs within {CHECK_CLUSTER:g} "
                       f"relative of one another, fewer than the {block} columns of a block")
        else:
            check, guard = _missed_copy_check(comm, H, apply_h, apply_t, values, vectors,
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
        return _refined(comm, apply_h, apply_t, values, vectors, residuals, guard,
                        constraints, tol, settings, logger)
    # fall back to sinvert-block with the same factor, from its own deterministic block:
    # not from the Krylov pairs, whose converged copies of higher shells take block
    # columns that carry nothing of the shell they missed (on the FCC crystal such a start,
    # with the check's 8 columns added, returned wrong sets for 2 of 7 nev)
    lo, hi = H.getOwnershipRange()
    block = _block_size(nev, n_global)
    btol = float(tol)
    result = lobpcg(comm, apply_h, apply_t, _deterministic_block(lo, hi, block), nev, btol,
                    BLOCK_MAX_IT, constraints=constraints, block=block)
    check["fallback"] = "sinvert-block"
    settings["fallback"] = dict(method="sinvert-block", start="deterministic", block_size=block,
                                tol=btol, max_it=BLOCK_MAX_IT,
                                iterations=int(result.iterations),
                                h_products=int(result.products),
                                pc_applications=int(result.applications))
    n_zero = int(np.sum(result.values < threshold))
    if n_zero:
        raise _floppy(n_zero, threshold)
    n_conv = result.converged
    return (result.values[:n_conv].copy(),
            np.ascontiguousarray(result.vectors[:, :n_conv].T))


def _largest_cluster(values, rtol):
    """The most sorted ``values`` that lie within ``rtol`` (relative) of one another."""
    v = np.sort(np.asarray(values, dtype=float))
    if not len(v):
        return 0
    ends = np.searchsorted(v, v * (1.0 + rtol), side="right")
    return int(np.max(ends - np.arange(len(v))))


def _block_residuals(comm, apply_h, values, vectors):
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


def _refined(comm, apply_h, apply_t, values, vectors, residuals, guard, constraints, tol,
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
    from .lobpcg import lobpcg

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


def _missed_copy_check(comm, H, apply_h, apply_t, values, vectors, constraints,
                       columns=None, steps=None, residuals=None, return_vectors=False):
    """Whether an eigenvector orthogonal to the returned ones lies below lambda_nev.

    ``steps`` iterations of granmpi's block LOBPCG with ``columns`` columns from the
    deterministic block, preconditioned by the same (H - sigma I)^-1 and constrained
    to the complement of the translations and the returned eigenvectors; a Ritz
    value of that space below ``bound`` (just under lambda_nev) proves a missed
    eigenvector. Returns the record for ``settings["check"]`` (collective).
    """
    from .lobpcg import lobpcg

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
        residuals = _block_residuals(comm, apply_h, values, vectors)
    residual = float(np.sqrt(np.sum(np.asarray(residuals) ** 2)))
    top = float(values[-1])
    bound = top - max(CHECK_MARGIN * top, 2.0 * (len(values) + 1) * residual)
    # tol 0: no column converges, every one of the steps is taken
    result = lobpcg(comm, apply_h, apply_t, _deterministic_block(lo, hi, columns), columns,
                    0.0, steps, constraints=known)
    ritz = result.values
    below = int(np.sum(ritz < bound))
    record = dict(block=int(columns), steps=int(result.iterations),
                  solves=int(result.applications), h_products=int(result.products),
                  lowest_ritz=float(ritz[0]), lambda_nev=top, bound=float(bound), below=below,
                  missed=bool(below), fallback=None)
    return (record, result.vectors) if return_vectors else record


def _prefixed_options():
    opts = PETSc.Options().getAll()
    return {k: v for k, v in opts.items() if k.startswith(PREFIX)}

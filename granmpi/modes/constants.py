"""The tuned numbers of the eigensolvers: where ``auto`` switches, sizes, tolerances.

Each value is a measured choice; docs/methods.md ("The tuned numbers of
granmpi.modes") gives, for each, what was measured, the alternatives and the
benchmark record under docs/benchmarks/ that backs it. Tests change some of
them with ``monkeypatch`` in the module that uses them.
"""

# what 'auto' takes (default_method), by 3N = dofs: dense up to DENSE_AUTO, chebyshev for
# nev <= 3N / CHEBYSHEV_AUTO_DOFS (with the positions), sinvert-checked up to BLOCK_AUTO (the
# stressed K: for every nev), sinvert up to SINVERT_AUTO, sinvert-cg beyond. One source: the
# parameter spec, whose --method help states them.
from ..params import BLOCK_AUTO, CHEBYSHEV_AUTO_DOFS, DENSE_AUTO, SINVERT_AUTO  # noqa: F401 (re-exported)

# the methods, by the solver they run
BLOCK_METHODS = ("sinvert-block", "lobpcg-amg")  # granmpi's block LOBPCG (lobpcg.py)
# (block) Krylov-Schur on (H - sigma I)^-1
SINVERT_METHODS = ("sinvert", "sinvert-checked", "sinvert-cg")
KRYLOV_METHODS = ("sinvert-checked", "chebyshev")  # granmpi's block Krylov-Schur (krylov.py)

# the options prefix of every PETSc and SLEPc object made here
PREFIX = "granmpi_"

# block LOBPCG (sinvert-block, lobpcg-amg, and the check's fall-back and refinement)
BLOCK_TOL = 1e-9         # largest ||H e - lambda e|| / lambda
BLOCK_GUARD, BLOCK_GUARD_MIN = 0.2, 8  # block size: nev + max(8, 0.2 nev) columns
BLOCK_MAX_IT = 500
PLANE_WAVE_NOISE = 1e-3  # relative perturbation of the plane-wave start (a crystal's is exact)
# block solves on several ranks: every rank factors the whole matrix, solves a share of columns
REDUNDANT_FACTOR = True
REDUNDANT_RECORD = ("redundant (every rank factors the whole matrix and solves a share of "
                    "the block's columns)")

# sinvert-checked's block Krylov-Schur: blocks of KRYLOV_BLOCK columns, a basis of
# max(KRYLOV_BASIS nev, nev + KRYLOV_BASIS_EXTRA) columns, max(KRYLOV_KEEP nev,
# nev + KRYLOV_KEEP_EXTRA) kept at a restart
KRYLOV_BLOCK = 8
KRYLOV_BASIS, KRYLOV_BASIS_EXTRA = 3.2, 80
KRYLOV_KEEP, KRYLOV_KEEP_EXTRA = 1.6, 24
KRYLOV_MAX_RESTARTS = 200
# it stops on the true residual at tol / KRYLOV_TOL_DIVISOR; pairs the final
# recomputation finds above tol are refined by block LOBPCG
KRYLOV_TOL_DIVISOR = 1.0

# the missed-copy check (sinvert-checked and chebyshev)
CHECK_BLOCK = 16         # columns
CHECK_STEPS = 6          # LOBPCG iterations (block solves)
CHECK_MARGIN = 1e-6      # a Ritz value below lambda_nev (1 - this) is a missed copy
# it runs when at least a block's worth of the returned eigenvalues lie within this
# relative distance of one another (a crystal's shell, or a near-degenerate one)
CHECK_CLUSTER = 1e-3

# chebyshev: block Krylov-Schur on T_d((c - H) / e). The cut is the
# ceil(CHEBYSHEV_CUT_AT nev)-th Ritz value of H on the lowest plane waves, at least
# CHEBYSHEV_CUT_MIN times the nev-th; the upper end is the top Ritz value of
# CHEBYSHEV_UPPER_STEPS Lanczos steps plus its residual, times CHEBYSHEV_UPPER_SAFETY;
# degree ceil(CHEBYSHEV_DEGREE sqrt(upper / cut))
CHEBYSHEV_CUT_AT, CHEBYSHEV_CUT_MIN = 1.6, 1.25
CHEBYSHEV_UPPER_STEPS, CHEBYSHEV_UPPER_SAFETY = 20, 1.01
CHEBYSHEV_DEGREE = 2.0
CHEBYSHEV_BLOCK = 8      # as sinvert-checked, so that the check runs on clusters of 8
# (basis factor, basis extra, keep factor, keep extra): a smaller basis than
# sinvert-checked's, the basis being most of the memory at N = 512000
CHEBYSHEV_SIZES = (2.4, 56, 1.3, 16)
# its block Krylov-Schur stops at this fraction of --tol, so that the final recomputation
# of the residuals does not find a pair above --tol (its refinement would factor)
CHEBYSHEV_TOL_MARGIN = 0.9

# sinvert-cg: the CG tolerance of its inner solves
INNER_RTOL = 1e-12

# the wall-time estimate: iterations each method takes, a later iteration's cost as a
# fraction of the first's, and the dense eigh's rate
EXPECTED_ITERATIONS = {"sinvert-block": 25, "lobpcg-amg": 60, "sinvert": 3, "sinvert-checked": 3,
                       "sinvert-cg": 3, "chebyshev": 3}
LATER_FRACTION = 0.5
DENSE_SECONDS_PER_N3 = 0.3e-9  # seconds per n^3, numpy eigh on one core

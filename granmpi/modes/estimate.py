"""The early wall-time estimate of each eigensolver (with a logger; timing only).

An eigensolve at large N runs for minutes, so each method logs, as soon as it
can, how long it will take: the factorisation or preconditioner set-up is
timed, then the first iteration (a block LOBPCG iteration, a (block)
Krylov-Schur restart, a SLEPc LOBPCG or Davidson iteration), and the estimate
is that first iteration's cost times the iterations the method is expected to
take after it, each at ``LATER_FRACTION`` of the first's
(``EXPECTED_ITERATIONS``). SLEPc's ``lobpcg`` and ``davidson`` have no
measured count: their iteration limit is used, an upper bound logged as
"at most". ``dense`` is estimated from n^3 at a measured rate, nothing timed.
The results are the same with or without the estimate.

:func:`memory_floor` is the other estimate: the bytes a rank needs at least for
a method's basis and the returned vectors (a factorisation or preconditioner
not counted), so that a caller can refuse a size that cannot fit before it
starts.
"""

import time

from mpi4py import MPI

from ..log import Estimate, seconds_text
from .constants import (CHEBYSHEV_BLOCK, CHEBYSHEV_SIZES, DENSE_SECONDS_PER_N3,
                        EXPECTED_ITERATIONS, KRYLOV_METHODS, LATER_FRACTION, SINVERT_METHODS)

__all__ = ["IterationEstimate", "dense_estimate", "memory_floor"]

# columns a rank holds, per wanted mode, in the methods without a Krylov basis (block
# LOBPCG's X, W and P blocks and the returned vectors; SLEPc's bases are of this order)
OTHER_COLUMNS_PER_MODE = 4


class IterationEstimate:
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


def dense_estimate(comm, logger, n):
    """The dense path's estimate: n^3 at the measured eigh rate (nothing is timed)."""
    seconds = DENSE_SECONDS_PER_N3 * float(n) ** 3
    logger.info("modes (dense): 1 LAPACK eigh of order %d (an estimate from n^3 at %.2g ns, "
                "measured on one core), one takes about %s s", n, DENSE_SECONDS_PER_N3 * 1e9,
                seconds_text(seconds))


def memory_floor(method, nev, n_dofs, rows_own):
    """Bytes a rank holds at least to find ``nev`` modes by ``method`` (not ``auto``) with
    ``rows_own`` of the ``n_dofs`` rows: dense, the gathered matrix and its eigenvectors;
    the block Krylov-Schur methods, their basis (granmpi.modes.checked.krylov_sizes) and
    the returned vectors; the others OTHER_COLUMNS_PER_MODE columns a mode. A factor or a
    preconditioner comes on top: a floor, never an over-estimate."""
    from .checked import krylov_sizes

    if method == "dense":
        return 2 * 8 * float(n_dofs) ** 2
    if method in KRYLOV_METHODS:
        block, basis, _ = (krylov_sizes(nev, n_dofs, CHEBYSHEV_BLOCK, CHEBYSHEV_SIZES)
                           if method == "chebyshev" else krylov_sizes(nev, n_dofs))
        columns = basis + block + nev
    else:
        columns = OTHER_COLUMNS_PER_MODE * nev
    return 8 * float(rows_own) * columns

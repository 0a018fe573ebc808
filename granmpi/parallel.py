"""MPI helpers: rank-independent reductions and error handling.

Sums of floating-point numbers depend on the order of addition, so a plain
``Allreduce`` gives results that change with the number of ranks. granmpi's
minimiser must produce the same packing on 1, 2 or 3 ranks, so every global
sum it uses goes through :func:`exact_sum`: each term is rounded once to a
fixed-point integer (a step that depends only on the term itself), and the
integers are added exactly. The result is the same for any split of the terms.
"""

import math
import os
import sys
import traceback
from contextlib import contextmanager

import numpy as np
from mpi4py import MPI

from . import kernels

__all__ = ["exact_sum", "global_max", "row_means", "allreduce_sum_int", "exscan_int",
           "abort_on_error", "inject_fault", "available_bytes"]

# Bits of headroom kept free so that adding up to 2**_HEADROOM terms never
# overflows int64. 2**24 terms per reduction is 16 million per call.
_HEADROOM = 24
_MANTISSA = 62 - _HEADROOM


def global_max(comm, values):
    """Elementwise maximum over ranks of a 1-D float array (exact)."""
    values = np.ascontiguousarray(values, dtype=np.float64)
    out = np.empty_like(values)
    comm.Allreduce(values, out, op=MPI.MAX)
    return out


def exact_sum(comm, terms, return_max=False, local_max=None):
    """Rank-independent global sums of the columns of a (n_local, k) array.

    A 1-D array is one column. Returns an array of k floats. The result does
    not depend on how the terms are split among ranks or ordered within a
    rank; with ``return_max`` the global maxima of |term| per column come too
    (they are exact). Its absolute error is at most n * max|term| * 2**-38 (a relative
    error below 4e-12 for sums of positive terms). ``local_max``: this rank's
    :func:`~granmpi.kernels.column_absmax` of ``terms``, if the caller has it
    (:func:`~granmpi.kernels.fire_terms_max`).
    """
    terms = np.asarray(terms, dtype=np.float64)
    if terms.ndim == 1:
        terms = terms[:, None]
    if local_max is None:
        local_max = kernels.column_absmax(terms)
    gmax = np.empty(terms.shape[1])
    comm.Allreduce(np.ascontiguousarray(local_max, dtype=np.float64), gmax, op=MPI.MAX)
    # per column, in scalars (k is a few; numpy's per-call cost would dominate)
    usable = [math.isfinite(g) and g > 0 for g in gmax.tolist()]
    exps = np.array([_MANTISSA - math.frexp(g)[1] if u else 0
                     for g, u in zip(gmax.tolist(), usable)], dtype=np.int64)
    scale = np.ldexp(1.0, exps)  # multiplying by a power of two is exact
    all_usable = all(usable)
    if not all_usable:
        scale[~np.array(usable)] = 0.0
        terms = np.where(scale > 0.0, terms, 0.0)
    local = kernels.scaled_int_sum(terms, scale, gmax)  # rint rounds each term once
    total = np.empty_like(local)
    comm.Allreduce(local, total, op=MPI.SUM)
    result = np.ldexp(total.astype(np.float64), -exps)
    if not all_usable:
        result[~np.isfinite(gmax)] = np.nan
    return (result, gmax) if return_max else result


def row_means(comm, z, n_total):
    """Column means of the rows of z (n_local, k) over all ranks (the same on every rank;
    plain sums, so rounding depends on the split: the mean removal of the random force)."""
    local = np.array([z[:, a].sum() for a in range(z.shape[1])])  # strided pairwise sums
    total = np.empty_like(local)
    comm.Allreduce(local, total, op=MPI.SUM)
    return total / n_total


def allreduce_sum_int(comm, value):
    """Global sum of an integer."""
    return int(comm.allreduce(int(value), op=MPI.SUM))


def exscan_int(comm, value):
    """Exclusive prefix sum of an integer over ranks (0 on rank 0)."""
    offset = comm.exscan(int(value), op=MPI.SUM)
    return 0 if offset is None else int(offset)


def available_bytes(comm):
    """The memory a rank may still take: its node's MemAvailable (/proc/meminfo; where
    there is none, the free pages) shared equally by the node's ranks, the smallest
    over the nodes (collective)."""
    node = comm.Split_type(MPI.COMM_TYPE_SHARED)
    try:
        ranks = node.Get_size()
    finally:
        node.Free()
    free = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    free = 1024.0 * float(line.split()[1])
    except OSError:
        pass
    if free is None:
        free = float(os.sysconf("SC_AVPHYS_PAGES")) * os.sysconf("SC_PAGE_SIZE")
    return comm.allreduce(free / ranks, op=MPI.MIN)


@contextmanager
def abort_on_error(comm):
    """End every rank if one rank raises an unexpected exception.

    An exception raised on one rank only would leave the others waiting in a
    collective call for ever. Inside this context such an exception is printed
    with its rank and the whole job is aborted with exit code 1.
    """
    try:
        yield
    except SystemExit:
        raise
    except BaseException:
        if comm.Get_size() > 1:
            sys.stderr.write(f"granmpi: rank {comm.Get_rank()} of {comm.Get_size()} failed:\n")
            traceback.print_exc()
            sys.stderr.flush()
            comm.Abort(1)
        raise


def inject_fault(comm, point):
    """Raise on one rank where the environment asks for it (fault-injection tests).

    ``GRANMPI_INJECT_FAULT=POINT:RANK`` makes rank RANK raise RuntimeError at
    ``point`` (for example ``md-loop``), and only there: the other ranks go on
    into their next collective call, which is the situation
    :func:`abort_on_error` must end without a hang.
    """
    import os

    spec = os.environ.get("GRANMPI_INJECT_FAULT")
    if spec and spec == f"{point}:{comm.Get_rank()}":
        raise RuntimeError(f"fault injected at {point} on rank {comm.Get_rank()} "
                           "(GRANMPI_INJECT_FAULT)")

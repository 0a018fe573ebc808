"""exact_sum: accurate, and the same for any split of the terms over ranks."""

import math

import numpy as np
from mpi4py import MPI

from granmpi.parallel import exact_sum


def _my_share(comm, n):
    lo, hi = (n * comm.rank) // comm.size, (n * (comm.rank + 1)) // comm.size
    return lo, hi


def test_exact_sum_matches_fsum(comm):
    rng = np.random.default_rng(7)
    terms = rng.standard_normal((5000, 3)) * np.array([1.0, 1e-8, 1e5])
    lo, hi = _my_share(comm, len(terms))
    got = exact_sum(comm, terms[lo:hi])
    for c in range(3):
        ref = math.fsum(terms[:, c])
        scale = np.abs(terms[:, c]).max() * len(terms)
        assert abs(got[c] - ref) <= 2.0**-38 * scale


def test_exact_sum_is_bitwise_independent_of_split_and_order(comm):
    rng = np.random.default_rng(11)
    terms = rng.standard_normal(999) * 10.0 ** rng.uniform(-6, 6, 999)
    lo, hi = _my_share(comm, len(terms))
    distributed = exact_sum(comm, terms[lo:hi][::-1])
    serial = exact_sum(MPI.COMM_SELF, rng.permutation(terms))
    assert distributed.tobytes() == serial.tobytes()


def test_exact_sum_of_nothing_and_non_finite(comm):
    assert exact_sum(comm, np.zeros((0, 2))).tolist() == [0.0, 0.0]
    bad = np.array([1.0, np.inf]) if comm.rank == 0 else np.array([2.0])
    assert np.isnan(exact_sum(comm, bad)[0])

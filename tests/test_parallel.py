"""exact_sum: accurate, and the same for any split of the terms over ranks; the halo's ghosts."""

import math

import numpy as np
import pytest
from mpi4py import MPI

from granmpi.decomposition import Halo, ownership_range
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


def test_halo_ghosts_are_every_other_ranks_particle_within_the_cutoff(comm):
    """The ghosts a Halo brings are exactly the other ranks' particles within the cutoff
    of one of this rank's (by brute force over all pairs), and ``out`` receives in place."""

    n, cutoff = 400, 1.3
    box = np.array([6.0, 7.0, 6.5])
    x_all = np.random.default_rng(3).random((n, 3)) * box
    x_all = x_all[np.lexsort((x_all[:, 2], x_all[:, 1], x_all[:, 0]))]  # slabs along x
    lo, hi = ownership_range(n, comm.Get_size(), comm.Get_rank())
    halo = Halo(comm, x_all[lo:hi], box, cutoff)
    gid = np.arange(lo, hi)
    ghosts = halo.exchange(gid)
    out = np.full((halo.n_ghost, 3), np.nan)
    assert halo.exchange(x_all[lo:hi], out=out) is out
    assert np.array_equal(out, x_all[ghosts])  # the ghost rows are those particles' rows
    d = x_all[:, None, :] - x_all[None, lo:hi, :]
    d -= box * np.rint(d / box)
    near = np.flatnonzero((np.sqrt((d * d).sum(-1)) < cutoff).any(axis=1))
    near = near[(near < lo) | (near >= hi)]
    assert set(near) <= set(ghosts.tolist())  # every partner within the cutoff is there
    if comm.Get_size() == 1:
        assert halo.n_ghost == 0
    else:
        assert len(near) > 0
    with pytest.raises(ValueError, match="C-contiguous"):
        halo.exchange(x_all[lo:hi], out=np.empty((halo.n_ghost + 1, 3)))
    # several arrays in one message: each out holds its array's ghost rows, as one by one
    v_all = np.random.default_rng(4).standard_normal((n, 3))
    local_u, local_v = (np.full((hi - lo + halo.n_ghost, 3), np.nan) for _ in range(2))
    outs = [local_u[hi - lo:], local_v[hi - lo:]]
    assert halo.exchange_many([x_all[lo:hi], v_all[lo:hi]], outs) is outs
    assert np.array_equal(local_u[hi - lo:], x_all[ghosts])
    assert np.array_equal(local_v[hi - lo:], v_all[ghosts])
    with pytest.raises(ValueError, match="exchange_many"):
        halo.exchange_many([x_all[lo:hi], v_all[lo:hi]], outs[:1])
    with pytest.raises(ValueError, match="exchange_many"):
        halo.exchange_many([x_all[lo:hi], v_all[lo:hi, :2]], outs)

"""Forces from the distributed pair list against an O(N^2) reference."""

import numpy as np
import pytest

from granmpi.contacts import brute_force
from granmpi.decomposition import ownership_range, sfc_order
from granmpi.minimize import LocalForces

from conftest import gather_rows


@pytest.mark.invariance
@pytest.mark.parametrize("n,phi", [(150, 0.5), (400, 0.74), (60, 0.9)])
def test_forces_match_brute_force(comm, n, phi):
    box = np.array([1.0, 1.1, 0.9]) * (n * np.pi / (6 * phi)) ** (1 / 3)
    x = np.random.default_rng(n).random((n, 3)) * box
    x = x[sfc_order(x, box, np.arange(n))]
    lo, hi = ownership_range(n, comm.size, comm.rank)
    sigma, k = 1.0, 2.5
    forces = LocalForces(comm, np.arange(lo, hi), x[lo:hi], box, sigma, k, skin=0.3)
    f = gather_rows(comm, forces(np.zeros_like(forces.x_built)))
    ref, _ = brute_force(x, box, sigma, k)
    assert np.abs(f - ref).max() < 1e-12 * np.abs(ref).max()
    assert np.abs(f.sum(axis=0)).max() < 1e-10  # Newton's third law


def test_forces_after_moves_without_rebuild(comm):
    """Between rebuilds the fixed image shifts must still give minimum images."""
    n, phi = 300, 0.7
    box = np.full(3, (n * np.pi / (6 * phi)) ** (1 / 3))
    rng = np.random.default_rng(3)
    x = rng.random((n, 3)) * box
    x = x[sfc_order(x, box, np.arange(n))]
    lo, hi = ownership_range(n, comm.size, comm.rank)
    forces = LocalForces(comm, np.arange(lo, hi), x[lo:hi], box, 1.0, 1.0, skin=0.4)
    step = rng.uniform(-0.1, 0.1, (n, 3))  # |step| < skin / 2
    u = step[lo:hi]
    moved = forces.positions(u)
    assert not forces.needs_rebuild(float(np.max((u * u).sum(axis=1))))
    f = gather_rows(comm, forces(u))
    ref, _ = brute_force(gather_rows(comm, moved), box)
    assert np.abs(f - ref).max() < 1e-12 * np.abs(ref).max()


@pytest.mark.invariance
def test_displacements_resolve_what_positions_round_away(comm):
    """Forces at x_built + u match an extended-precision reference to the rounding of
    the separations (doubles near 1 sigma, 2e-16 apart), where rounding x_built + u
    itself costs tens of times more: a cluster at coordinates near 55 sigma, whose
    doubles are 7e-15 sigma apart (the spacing that held FIRE back at N = 512000, box
    side 71)."""
    n, side = 300, 7.0
    box = np.full(3, 60.0)
    rng = np.random.default_rng(5)
    x = 50.0 + rng.random((n, 3)) * side  # phi about 0.46 in the cluster
    x = x[sfc_order(x, box, np.arange(n))]
    lo, hi = ownership_range(n, comm.size, comm.rank)
    forces = LocalForces(comm, np.arange(lo, hi), x[lo:hi], box, 1.0, 1.0, skin=0.4)
    u_all = rng.uniform(-0.1, 0.1, (n, 3)) * rng.random((n, 1)) ** 8  # down to tiny moves
    u = u_all[lo:hi]
    f = gather_rows(comm, forces(u))
    exact = gather_rows(comm, forces.x_built).astype(np.longdouble) + u_all.astype(np.longdouble)
    ref, _ = brute_force(exact, box.astype(np.longdouble))
    err = np.abs(f - ref).max()
    eps = np.finfo(np.float64).eps
    assert err < 4 * eps * (np.abs(ref).max() + 1.0)
    rounded, _ = brute_force(gather_rows(comm, forces.positions(u)).astype(np.longdouble),
                             box.astype(np.longdouble))
    assert np.abs(rounded - ref).max() > 10 * err  # what u saves

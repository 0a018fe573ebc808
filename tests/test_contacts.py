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
    f = gather_rows(comm, forces(forces.x_built))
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
    moved = forces.x_built + step[lo:hi]
    d = moved - forces.x_built
    assert not forces.needs_rebuild(float(np.max((d * d).sum(axis=1))))
    f = gather_rows(comm, forces(moved))
    ref, _ = brute_force(gather_rows(comm, moved), box)
    assert np.abs(f - ref).max() < 1e-12 * np.abs(ref).max()

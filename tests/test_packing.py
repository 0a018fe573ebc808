"""Jammed packings against independent references.

Forces, energy, pressure and contacts of the finished packing are recomputed
by brute force on the gathered positions; the structure is checked against
the physics of jammed harmonic spheres at phi = 0.74.
"""

import numpy as np
import pytest
from mpi4py import MPI

from granmpi.contacts import brute_force
from granmpi.packing import make_packing
from granmpi.structure import q6_global

from conftest import gather_rows

FTOL = 1e-13


@pytest.fixture(scope="module")
def small():
    return make_packing(MPI.COMM_WORLD, 400, 0.74, seed=5, ftol=FTOL)


@pytest.fixture(scope="module")
def n2000():
    return make_packing(MPI.COMM_WORLD, 2000, 0.74, seed=0, ftol=FTOL)


def _all_contacts(p):
    c = gather_rows(p.comm, p.contacts)
    return c[np.lexsort((c[:, 1], c[:, 0]))]


def _brute_contacts(x, box, sigma):
    d = x[:, None, :] - x[None, :, :]
    d -= box * np.rint(d / box)
    r = np.sqrt((d * d).sum(-1))
    i, j = np.nonzero(np.triu(r < sigma, 1))
    return np.stack([i, j], axis=1), r[i, j]


def test_force_balance_against_brute_force(small):
    x = gather_rows(small.comm, small.positions)
    f, energy = brute_force(x, small.box)
    fmax = np.sqrt((f * f).sum(axis=1)).max()
    assert fmax < FTOL * 1.05
    assert small.attrs["max_force"] < FTOL
    assert abs(energy / small.n - small.attrs["energy_per_particle"]) < 1e-12 * energy / small.n


def test_contacts_pressure_and_z_against_brute_force(small):
    x = gather_rows(small.comm, small.positions)
    pairs, r = _brute_contacts(x, small.box, 1.0)
    assert np.array_equal(_all_contacts(small), pairs)
    assert small.n_contacts == len(pairs)
    pressure = ((1.0 - r) * r).sum() / (3.0 * np.prod(small.box))
    assert abs(small.attrs["pressure"] - pressure) < 1e-12 * pressure
    assert small.attrs["z"] == pytest.approx(2.0 * len(pairs) / small.n, rel=1e-15)


def test_no_particle_left_with_fewer_than_four_contacts(small):
    c = _all_contacts(small)
    counts = np.bincount(c.ravel(), minlength=small.n)
    assert counts.min() >= 4
    assert small.attrs["n_initial"] == small.n + small.attrs["n_rattlers"]


def test_indices_follow_one_compact_order(small, comm):
    """Own rows are a contiguous range; the file order is the Morton curve."""
    from granmpi.decomposition import morton_keys

    x = gather_rows(comm, small.positions)
    keys = morton_keys(x, small.box, 1.0)
    assert np.all(np.diff(keys.astype(np.int64)) >= 0)
    offsets = comm.allgather(small.offset)
    sizes = comm.allgather(len(small.positions))
    assert offsets == list(np.cumsum([0] + sizes[:-1]))


def test_morton_grid_halves_the_box_at_every_level():
    """The curve's grid is a power of two a side, so the first half of the keys is x < L/2.

    With floor(L / cell) cells a side (71 at N = 512000) the first octant of
    the curve held 73 % of the particles and the second of 2 ranks got a
    fragmented domain spanning the box (docs/benchmarks/packing.md).
    """
    from granmpi.decomposition import morton_cells, morton_keys

    for side, cells in ((2.5, 2), (3.0, 4), (17.8, 32), (71.3, 128), (64.0, 64)):
        assert list(morton_cells(np.full(3, side), 1.0)) == [cells] * 3
    side = 71.3
    box = np.full(3, side)
    x = np.random.default_rng(5).random((20000, 3)) * box
    keys = morton_keys(x, box, 1.0).astype(np.int64)
    levels = 7  # 128 cells a side
    top = keys >> (3 * levels - 1)
    assert np.array_equal(top == 1, x[:, 0] >= side / 2)
    # the next two levels split y and then z in halves too
    assert np.array_equal((keys >> (3 * levels - 2)) & 1 == 1, x[:, 1] >= side / 2)
    assert np.array_equal((keys >> (3 * levels - 3)) & 1 == 1, x[:, 2] >= side / 2)


def test_jammed_structure_at_phi_074(n2000):
    a = n2000.attrs
    assert a["n_rattlers"] == 0
    assert 8.8 <= a["z"] <= 9.0
    assert a["q6"] < 0.1  # amorphous
    assert a["pressure"] > 0.01


def test_q6_of_fcc_crystal(comm):
    """Reference: every bond of FCC is a nearest-neighbour vector, Q6 = 0.5745."""
    vecs = np.array([(a, b, 0) for a in (-1, 1) for b in (-1, 1)]
                    + [(a, 0, b) for a in (-1, 1) for b in (-1, 1)]
                    + [(0, a, b) for a in (-1, 1) for b in (-1, 1)], dtype=float)
    bonds = np.tile(vecs, (10, 1))
    lo, hi = (len(bonds) * comm.rank) // comm.size, (len(bonds) * (comm.rank + 1)) // comm.size
    assert q6_global(comm, bonds[lo:hi]) == pytest.approx(0.57452, abs=1e-4)
    rng = np.random.default_rng(1)
    iso = rng.standard_normal((20000, 3))
    lo, hi = (len(iso) * comm.rank) // comm.size, (len(iso) * (comm.rank + 1)) // comm.size
    assert q6_global(comm, iso[lo:hi]) < 0.05


@pytest.mark.invariance
def test_same_packing_on_any_rank_count(comm):
    """The packing made on all ranks equals the one made on a single rank."""
    dist = make_packing(comm, 500, 0.74, seed=9, ftol=FTOL)
    serial = make_packing(MPI.COMM_SELF, 500, 0.74, seed=9, ftol=FTOL)
    x = gather_rows(comm, dist.positions)
    assert x.shape == serial.positions.shape
    assert np.abs(x - serial.positions).max() <= 1e-9
    assert np.array_equal(_all_contacts(dist), _all_contacts(serial))
    for key in ("z", "pressure", "energy_per_particle", "q6", "minimization_iterations"):
        assert dist.attrs[key] == pytest.approx(serial.attrs[key], rel=1e-12)


def test_rattlers_removed_near_jamming(comm):
    """At phi = 0.66 rattlers appear; the remaining network is rigid."""
    p = make_packing(comm, 300, 0.66, seed=2, ftol=FTOL)
    c = _all_contacts(p)
    assert np.bincount(c.ravel(), minlength=p.n).min() >= 4
    x = gather_rows(comm, p.positions)
    f, _ = brute_force(x, p.box)
    assert np.sqrt((f * f).sum(axis=1)).max() < FTOL * 1.05


def test_fire_estimates_its_wall_time_up_front_and_the_packing_is_unchanged(comm, small):
    """The estimate (FIRE's expected iterations times the measured cost of iterations
    TIMED) is logged once, before the minimisation ends, and changes nothing: the packing
    is bitwise the one made without a logger (the ``small`` fixture)."""
    from granmpi.log import get_logger
    from granmpi.minimize import TIMED, expected_iterations

    from loglines import LogLines

    logger = get_logger(comm)
    with LogLines(logger) as lines:
        again = make_packing(comm, 400, 0.74, seed=5, ftol=FTOL, logger=logger)
    assert np.array_equal(gather_rows(comm, again.positions), gather_rows(comm, small.positions))
    assert np.array_equal(_all_contacts(again), _all_contacts(small))
    # q6 is a float reduction whose last bits follow numpy's memory alignment (SIMD
    # peeling), not the positions: equal to rounding; every other attribute exactly
    assert again.attrs["q6"] == pytest.approx(small.attrs["q6"], rel=1e-12)
    skip = ("minimization_seconds", "q6")
    assert {k: v for k, v in again.attrs.items() if k not in skip} == \
        {k: v for k, v in small.attrs.items() if k not in skip}
    iterations = small.attrs["minimization_iterations"]
    assert iterations > TIMED[1]  # so the estimate is due
    # the law against this packing's own count (measured at N = 8000 to 512000)
    assert 0.5 < iterations / expected_iterations(400) < 2.0, iterations
    if comm.rank == 0:
        import re

        said = [i for i, m in enumerate(lines.lines) if m.startswith(
            f"FIRE: {expected_iterations(400)} iterations (an estimate")]
        assert len(said) == 1, lines.lines
        done = [i for i, m in enumerate(lines.lines) if m.startswith("FIRE: 400 particles")]
        assert said[0] < done[0]  # up front
        took, more = re.search(r"one took (\S+) s: about (\S+) s more",
                               lines.lines[said[0]]).groups()
        assert float(took) > 0 and float(more) >= 0

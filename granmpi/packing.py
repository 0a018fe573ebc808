"""Jammed packings of frictionless harmonic spheres, made and held distributed.

A packing is N monodisperse spheres of diameter sigma, mass m and contact
stiffness k in a periodic orthorhombic box. :func:`make_packing` draws uniform
random positions from a seed, minimises the energy with FIRE to a force
tolerance, removes rattlers (particles with fewer than ``min_contacts``
contacts, repeated until none is left, re-minimising after each removal) and
numbers the rest along a space-filling curve. :func:`prepare_packing` does the
same for imported positions. The result on every rank is a :class:`Packing`:
this rank's contiguous range of particles, its contacts and the quality
report, identical for any rank count.
"""

import math
from dataclasses import dataclass, field

import numpy as np

from .contacts import PairList
from .decomposition import Halo, max_ranks, ownership_range, reorder, sfc_order, wrap
from .errors import InputError
from .minimize import FireParameters, expected_iterations, fire
from .parallel import allreduce_sum_int, exact_sum, exscan_int, global_max
from .config import PackConfig
from .params import check_fields, default
from .structure import q6_global

__all__ = ["Packing", "PackConfig", "make_packing", "prepare_packing", "box_for",
           "validate_common"]

# Overlaps deeper than this fraction of the diameter make the harmonic
# contact model meaningless; imported configurations with them are refused.
MAX_IMPORT_OVERLAP = 0.5


@dataclass
class Packing:
    """This rank's part of a packing: particles [offset, offset + len(positions))."""

    comm: object
    box: np.ndarray
    positions: np.ndarray
    offset: int
    n: int
    contacts: np.ndarray  # (m_local, 2) global indices i < j, i owned here
    n_contacts: int
    attrs: dict = field(default_factory=dict)

    @property
    def gid(self):
        return np.arange(self.offset, self.offset + len(self.positions))


def box_for(n, phi, diameter):
    """Side of the periodic cube holding n spheres at volume fraction phi."""
    return (n * math.pi * diameter**3 / (6.0 * phi)) ** (1.0 / 3.0)


def validate_common(ftol, min_contacts, diameter, spring_constant, mass, max_iter):
    """Checks shared by made and imported packings (the spec's, as for a PackConfig);
    raises InputError."""
    check_fields("pack", dict(ftol=ftol, min_contacts=min_contacts, diameter=diameter,
                              spring_constant=spring_constant, mass=mass, max_iter=max_iter))


def _check_box(comm, n, box, diameter, skin):
    cutoff = diameter + skin
    if np.any(box <= 2.0 * cutoff):
        raise InputError(
            f"N={n} is too small for the box: its side {box.min():.4g} sigma must exceed "
            f"{2 * cutoff:.4g} sigma (twice the contact cutoff {cutoff:.4g} sigma) for the "
            "minimum-image convention")
    limit = max_ranks(box, cutoff)
    if comm.Get_size() > min(limit, n):
        raise InputError(
            f"{comm.Get_size()} ranks are more than this domain can be split into: a box of "
            f"{n} particles has {limit} cells of side {cutoff:.3g} sigma, at most "
            f"{min(limit, n)} ranks")


def random_start(comm, n, box, seed, diameter=1.0):
    """This rank's global indices and positions of ``make_packing``'s random start.

    Every rank draws the same N positions (O(N) memory, once) and keeps its
    own range of the space-filling-curve order, so the random numbers belong
    to particles, never to ranks.
    """
    x_all = np.random.default_rng(seed).random((n, 3)) * box
    order = sfc_order(x_all, box, np.arange(n), cell=diameter)
    lo, hi = ownership_range(n, comm.Get_size(), comm.Get_rank())
    return np.arange(lo, hi), x_all[order[lo:hi]].copy()


def make_packing(comm, n, phi, seed, ftol=default("ftol"), min_contacts=default("min_contacts"),
                 diameter=default("diameter"), spring_constant=default("spring_constant"),
                 mass=default("mass"), max_iter=default("max_iter"), logger=None,
                 fire_params=FireParameters()):
    """Make a jammed packing from uniformly random positions (collective)."""
    if n is None:
        raise InputError("give -n N (the number of spheres)")
    check_fields("pack", dict(n=n, phi=phi, seed=seed))
    validate_common(ftol, min_contacts, diameter, spring_constant, mass, max_iter)
    box = np.full(3, box_for(n, phi, diameter))
    _check_box(comm, n, box, diameter, fire_params.skin)
    gid, x = random_start(comm, n, box, seed, diameter)
    packing = _minimise_and_prune(comm, gid, x, box, n, ftol, min_contacts,
                                  diameter, spring_constant, mass, max_iter, True,
                                  logger, fire_params)
    packing.attrs.update(phi=float(phi), seed=int(seed))
    return packing


def prepare_packing(comm, positions, box, relax=False, ftol=default("ftol"),
                    min_contacts=default("min_contacts"), diameter=default("diameter"),
                    spring_constant=default("spring_constant"), mass=default("mass"),
                    max_iter=default("max_iter"), logger=None, fire_params=FireParameters()):
    """Turn imported positions (the same full array on every rank) into a packing."""
    validate_common(ftol, min_contacts, diameter, spring_constant, mass, max_iter)
    positions = np.asarray(positions, dtype=np.float64)
    box = np.asarray(box, dtype=np.float64)
    n = len(positions)
    _check_box(comm, n, box, diameter, fire_params.skin)
    order = sfc_order(positions, box, np.arange(n), cell=diameter)
    lo, hi = ownership_range(n, comm.Get_size(), comm.Get_rank())
    x = wrap(positions[order[lo:hi]], box)
    gid = np.arange(lo, hi)
    deepest = _deepest_overlap(comm, gid, x, box, diameter)
    if deepest > MAX_IMPORT_OVERLAP * diameter:
        raise InputError(
            f"the imported configuration has an overlap of {deepest:.3g} sigma, deeper than "
            f"{MAX_IMPORT_OVERLAP} sigma: the harmonic contact model is meaningless there")
    packing = _minimise_and_prune(comm, gid, x, box, n, ftol, min_contacts, diameter,
                                  spring_constant, mass, max_iter, relax, logger, fire_params)
    phi = n * math.pi * diameter**3 / (6.0 * float(np.prod(box)))
    packing.attrs.update(phi=phi, seed=-1)
    return packing


def _deepest_overlap(comm, gid, x, box, diameter):
    _, pairs, xl = _contact_pairs(comm, gid, x, box, diameter)
    _, r = pairs.separations(xl)
    local = diameter - r.min() if len(r) else 0.0
    return global_max(comm, [local])[0]


def _minimise_and_prune(comm, gid, x, box, n_initial, ftol, min_contacts, diameter,
                        spring_constant, mass, max_iter, relax, logger, fire_params):
    iterations, seconds, n = 0, 0.0, n_initial
    while True:
        if relax:
            # the first minimisation starts far from a minimum: its cost is estimated up
            # front; the re-minimisations after rattler removal start next to one
            expected = expected_iterations(n) if iterations == 0 else None
            result = fire(comm, gid, x, box, ftol, diameter, spring_constant, mass,
                          max_iter, fire_params, logger, expected)
            x, iterations, seconds = (result.x, iterations + result.iterations,
                                      seconds + result.seconds)
            if logger:
                logger.info("FIRE: %d particles, %d iterations, largest force %.3e, %.1f s",
                            n, result.iterations, result.max_force, result.seconds)
        keep = _non_rattlers(comm, gid, x, box, diameter, min_contacts)
        gid, (x,), n_new = reorder(comm, gid, [x], x, box, keep, cell=diameter)
        removed, n = n - n_new, n_new
        if logger and removed:
            logger.info("removed %d rattlers (fewer than %d contacts)", removed, min_contacts)
        if n == 0:
            raise InputError(
                "no rigid packing: every particle is a rattler, so the minimum has zero "
                "energy (phi is below jamming)")
        if removed == 0 or not relax:
            break
        _check_box(comm, n, box, diameter, fire_params.skin)
    packing = _measure(comm, gid, x, box, n, diameter, spring_constant)
    packing.attrs.update(
        diameter=float(diameter), spring_constant=float(spring_constant), mass=float(mass),
        n_initial=int(n_initial), n_rattlers=int(n_initial - n), ftol=float(ftol),
        min_contacts=int(min_contacts), minimization_iterations=int(iterations),
        minimization_seconds=float(seconds), relaxed=bool(relax))
    if relax and packing.attrs["pressure"] * diameter**2 < 10.0 * ftol:
        raise InputError(
            f"no rigid packing: the pressure {packing.attrs['pressure']:.3g} is at the force "
            "tolerance, so the minimum has (nearly) zero energy (phi is below jamming)")
    return packing


def _contact_pairs(comm, gid, x, box, diameter):
    halo = Halo(comm, x, box, diameter)
    xl = np.concatenate([x, halo.exchange(x)])
    pairs = PairList(xl, np.concatenate([gid, halo.exchange(gid)]), len(x), box, diameter)
    return halo, pairs, xl


def _non_rattlers(comm, gid, x, box, diameter, min_contacts):
    """Mask of own particles left after iterative rattler removal."""
    halo, pairs, xl = _contact_pairs(comm, gid, x, box, diameter)
    in_contact, _, _ = pairs.contacts(xl, diameter)
    incidence = abs(pairs.incidence_rows)
    alive = np.ones(len(x), dtype=np.float64)
    while True:
        alive_local = np.concatenate([alive, halo.exchange(alive)])
        live_pair = in_contact & (alive_local[pairs.a] > 0) & (alive_local[pairs.b] > 0)
        count = incidence @ live_pair.astype(np.float64)
        drop = (alive > 0) & (count < min_contacts)
        if allreduce_sum_int(comm, int(drop.sum())) == 0:
            return alive > 0
        alive[drop] = 0.0


def _measure(comm, gid, x, box, n, diameter, k):
    """Contacts and the quality report of a finished packing (collective)."""
    halo, pairs, xl = _contact_pairs(comm, gid, x, box, diameter)
    in_contact, d, r = pairs.contacts(xl, diameter)
    mine = in_contact & (pairs.a < len(x))  # each contact reported by one rank
    overlap = diameter - r[mine]
    f = pairs.forces(xl, diameter, k)
    fmax2 = (f * f).sum(axis=1)
    sums, gmax = exact_sum(comm, np.stack([
        np.r_[0.5 * k * overlap**2, np.zeros(len(fmax2))],
        np.r_[k * overlap * r[mine], np.zeros(len(fmax2))],
        np.r_[np.zeros(len(overlap)), fmax2]], axis=1), return_max=True)
    volume = float(np.prod(box))
    contacts = np.stack([pairs.gid_a[mine], pairs.gid_b[mine]], axis=1).astype(np.int64)
    m = allreduce_sum_int(comm, len(contacts))
    attrs = dict(
        z=2.0 * m / n,
        energy_per_particle=float(sums[0] / n),
        pressure=float(sums[1] / (3.0 * volume)),
        max_force=float(np.sqrt(gmax[2])),
        q6=q6_global(comm, d[mine]),
        n_contacts=int(m),
        phi_final=float(n * math.pi * diameter**3 / (6.0 * volume)),
    )
    offset = exscan_int(comm, len(x))
    return Packing(comm, box, x, offset, n, contacts, m, attrs)

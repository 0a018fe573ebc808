"""The kinetic energy of each stored mode, K_l: the paper's first observable.

``K_l = (m/2) (e_l . v)^2`` for K orthonormal eigenvectors e_l of H and the
velocities v (laid out like H: particle i's x, y, z at rows 3i .. 3i+2 of the
rank that owns it). Its average is the mode's kinetic energy, the paper's
K_l (equipartition under Stokes drag: ``B / (2 eta_s)`` for every mode).

- :class:`ModeKineticEnergyCalculator`: K_l of one velocity (collective);
- :class:`ModeKineticEnergyObservable`: the protocol observable 'modes',
  datasets ``kinetic_energy*``.

The per-rank projections are summed with one Allreduce, not an exact sum:
an exact sum needs one fixed-point rounding per term, i.e. all K x 3 n_own
products e_li v_i formed and stored. K_l therefore differs between rank
counts at the rounding level, and is the same on every rank because the MPI
library hands every rank one result (docs/methods.md, Observables).
"""

import numpy as np
from mpi4py import MPI

from ..errors import InputError, check_number
from .protocol import Observable, local_entries, series_datasets
from .statistics import BlockAverage

__all__ = ["ModeKineticEnergyCalculator", "ModeKineticEnergyObservable"]


class ModeKineticEnergyCalculator:
    """Kinetic energies ``(m/2) (e_l . v)^2`` of K modes (collective).

    ``vectors`` (K, 3 n_own): this rank's rows of K orthonormal eigenvectors
    (kept, as float64). One (K x 3 n_own) matrix-vector product and one
    Allreduce of K numbers per sample (see the module doc).
    """

    def __init__(self, comm, vectors, mass):
        self.comm = comm
        self.vectors = np.ascontiguousarray(vectors, dtype=np.float64)
        self.mass = check_number("mass", mass)
        shapes = comm.allgather(self.vectors.shape)
        if any(len(s) != 2 for s in shapes) or len({s[0] for s in shapes}) != 1:
            raise InputError("vectors must be (K, 3 n_own) with the same K on every rank, got "
                             f"{shapes}")

    def sample(self, v):
        """(K,) kinetic energies, the same on every rank; v this rank's 3 n_own entries."""
        local = self.vectors @ local_entries(v)
        total = np.empty_like(local)
        self.comm.Allreduce(local, total, op=MPI.SUM)
        return 0.5 * self.mass * total * total


class ModeKineticEnergyObservable(Observable):
    """K_l of the stored modes (:class:`ModeKineticEnergyCalculator`): datasets
    ``kinetic_energy*``."""

    name = "modes"

    def __init__(self, setup):
        self.every = setup.every[0]
        self.projection = ModeKineticEnergyCalculator(setup.comm, setup.vectors,
                                                      setup.packing.attrs["mass"])
        self.blocks = {"kinetic_energy": BlockAverage((setup.vectors.shape[0],))}

    def sample(self, now):
        self.blocks["kinetic_energy"].add(self.projection.sample(now.va))

    def result(self):
        return series_datasets("kinetic_energy", self.blocks["kinetic_energy"]), {}, {}

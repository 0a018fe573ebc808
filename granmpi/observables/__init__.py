"""Observables of a run, measured on the fly, and their error bars.

Physics (units sigma, m, k; time sqrt(m/k)). u and v are the displacements
and velocities of ``m u'' + Gamma u' + H u = F^R`` (:mod:`granmpi.dynamics`),
laid out like H: particle i's x, y, z at rows 3i, 3i+1, 3i+2, rank r owning
particles [offset, offset + n_own). Nothing is stored per step: each quantity
is accumulated in a :class:`BlockAverage` as the run goes, and checkpointed.

One module per quantity, each with the per-sample calculator (``...Calculator``,
usable alone on any velocity or displacement) and the protocol observable
(``...Observable``) that a run samples on its cadence:

- :mod:`~granmpi.observables.mode_kinetic_energy`: K_l of the stored modes ('modes');
- :mod:`~granmpi.observables.energy`: kinetic and potential energy per particle ('energy');
- :mod:`~granmpi.observables.structure_factor`: wave vectors and S_v(q) ('sv');
- :mod:`~granmpi.observables.psi`: the alignment Psi_i ('psi');
- :mod:`~granmpi.observables.contact_strain`: the check that the
  linearisation holds, run whatever is asked;
- :mod:`~granmpi.observables.nonlinear`: what only the nonlinear run measures.

:mod:`~granmpi.observables.statistics` holds :class:`BlockAverage`,
:mod:`~granmpi.observables.protocol` what an observable is (:class:`Observable`,
:class:`Setup`, :class:`Tick`), :mod:`~granmpi.observables.observers` the
set a run asks for (:class:`Observers`, :data:`BUILTIN`). How each quantity
is computed, what it costs and how it differs between rank counts:
docs/methods.md (Observables).
"""

from .contact_strain import ContactStrainCalculator, ContactStrainObservable
from .energy import Energy
from .mode_kinetic_energy import ModeKineticEnergyCalculator, ModeKineticEnergyObservable
from .nonlinear import CurrentPsi, NonlinearContacts, NonlinearEnergy, current_psi
from .observers import BUILTIN, OBSERVABLES, Observers
from .protocol import Observable, Setup, Tick
from .psi import PSI_HISTOGRAM_EDGES, PsiCalculator, PsiObservable
from .statistics import BlockAverage
from .structure_factor import (MAX_ENUMERATED, MAX_WAVE_VECTORS, StructureFactorCalculator,
                               StructureFactorObservable, WaveVectors)

__all__ = ["BlockAverage",
           "ModeKineticEnergyCalculator", "ModeKineticEnergyObservable",
           "WaveVectors", "StructureFactorCalculator", "StructureFactorObservable",
           "PsiCalculator", "PsiObservable", "PSI_HISTOGRAM_EDGES",
           "ContactStrainCalculator", "ContactStrainObservable", "Energy",
           "NonlinearContacts", "NonlinearEnergy", "CurrentPsi", "current_psi",
           "Observable", "Setup", "Tick", "Observers", "BUILTIN", "OBSERVABLES",
           "MAX_WAVE_VECTORS", "MAX_ENUMERATED"]

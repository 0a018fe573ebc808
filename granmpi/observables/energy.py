"""Kinetic and potential energy per particle: the 'energy' observable.

The kinetic energy ``m |v|^2 / 2N`` and the potential energy of the
linearised dynamics per particle, each an exact sum, so the same on any
number of ranks. Unstressed, the potential energy is the contact check's
``k |A u|^2 / 2N`` (no product of its own); with a stressed K it is
``u.K u / 2N``, one product per sample. :func:`energy_attrs` names the
results, for the nonlinear run's energies too.
"""

import numpy as np

from ..parallel import exact_sum
from .protocol import Observable
from .statistics import BlockAverage

__all__ = ["Energy", "energy_attrs"]


class Energy(Observable):
    """Kinetic and potential energy per particle (attributes ``*_energy_per_particle``).

    The potential energy is the check's ``k |A u|^2 / 2N`` (so
    :class:`~granmpi.observables.contact_strain.ContactStrainObservable` samples first),
    or ``u.K u / 2N`` with ``setup.potential`` K (one product)."""

    name = "energy"

    def __init__(self, setup):
        self.every, self.comm = setup.every[0], setup.comm
        self.n, self.mass = setup.packing.n, setup.packing.attrs["mass"]
        self.potential_op = setup.potential
        self._ku = setup.potential.createVecLeft() if setup.potential is not None else None
        self.blocks = {"energy": BlockAverage((2,))}

    def sample(self, now):
        va, u = now.va, now.u
        kinetic = 0.5 * self.mass * float(exact_sum(self.comm, va * va)[0]) / self.n
        potential = now.strain["potential"]
        if self.potential_op is not None:
            self.potential_op.mult(u, self._ku)
            terms = u.getArray(readonly=True) * self._ku.getArray(readonly=True)
            potential = 0.5 * float(exact_sum(self.comm, terms)[0]) / self.n
        self.blocks["energy"].add(np.array([kinetic, potential]))

    def result(self):
        return {}, energy_attrs(self.blocks["energy"].result()), {}

    def destroy(self):
        if self._ku is not None:
            self._ku.destroy()
            self._ku = None


def energy_attrs(r):
    """The attributes ``{kinetic,potential}_energy_per_particle[_err]`` of a
    :meth:`BlockAverage.result` of (kinetic, potential) samples."""
    attrs = {}
    for i, what in enumerate(("kinetic", "potential")):
        attrs[f"{what}_energy_per_particle"] = float(r["mean"][i])
        attrs[f"{what}_energy_per_particle_err"] = float(r["err"][i])
    return attrs

"""The check that the linearisation holds: the stretch of every contact against its overlap.

``(A u)_c = n_c . (u_i - u_j)`` is the first-order stretch of contact c
(A the compatibility matrix), which opens (and H stops describing it) once
it exceeds the overlap ``h_c = sigma - r_c``. Every linear run checks this
at every sample, whatever it observes, so that a run whose contacts open is
flagged; the same product gives the potential energy per particle
``u.H u / (2N) = k |A u|^2 / (2N)`` of the unstressed model.

- :class:`ContactStrainCalculator`: one sample (collective, one product with A);
- :class:`ContactStrainObservable`: the protocol observable 'contacts' that
  runs it first at every tick and keeps the contacts opened and the largest
  stretch.
"""

import math

import numpy as np
from mpi4py import MPI

from ..errors import InputError
from ..operators import Destroyable, compatibility_matrix, contact_geometry
from ..parallel import allreduce_sum_int, exact_sum, global_max
from .protocol import Observable

__all__ = ["ContactStrainCalculator", "ContactStrainObservable"]


class ContactStrainCalculator(Destroyable):
    """Stretch of every contact against its overlap, and the potential energy (collective).

    ``sample(u)``: with ``s = A u`` (this rank's contacts), dict(potential =
    ``(k/2) |s|^2 / N`` (exact_sum, rank-independent), max_ratio = ``max_c s_c
    / h_c`` (-inf without contacts), n_open = contacts with ``s_c > h_c``).
    It also marks the contacts that have opened (``ever_opened``) and keeps
    ``max_ratio_seen`` (-inf before the first sample). Destroy it (or use ``with``).
    """

    OWNED = ("_s", "matrix")

    def __init__(self, packing):
        if packing.n_contacts >= 2**24:  # exact_sum's limit of terms
            raise InputError("ContactStrainCalculator handles fewer than 2**24 contacts, not "
                             f"{packing.n_contacts}")
        self.comm, self.n, self.n_contacts = packing.comm, packing.n, packing.n_contacts
        self.k = packing.attrs["spring_constant"]
        _, _, _, r = contact_geometry(packing)
        self.overlap = packing.attrs["diameter"] - r
        self.matrix = compatibility_matrix(packing)
        self._s = self.matrix.createVecLeft()
        self.ever_opened = np.zeros(len(r), dtype=bool)
        self.max_ratio_seen = -math.inf

    def sample(self, u):
        """dict(potential, max_ratio, n_open), the same on every rank; u a Vec like H's."""
        self.matrix.mult(u, self._s)
        s = self._s.getArray(readonly=True)
        ratio = s / self.overlap
        max_ratio = float(global_max(self.comm, [ratio.max(initial=-math.inf)])[0])
        open_now = s > self.overlap
        self.ever_opened |= open_now
        self.max_ratio_seen = max(self.max_ratio_seen, max_ratio)
        return dict(potential=0.5 * self.k * float(exact_sum(self.comm, s * s)[0]) / self.n,
                    max_ratio=max_ratio, n_open=allreduce_sum_int(self.comm, open_now.sum()))

    def opened_fraction(self):
        """Fraction of all contacts opened in at least one sampled state (collective)."""
        return allreduce_sum_int(self.comm, self.ever_opened.sum()) / max(self.n_contacts, 1)

    def state(self):
        """This rank's ``ever_opened`` (uint8) and the running ``max_ratio_seen``."""
        return dict(ever_opened=self.ever_opened.astype(np.uint8),
                    max_ratio_seen=np.float64(self.max_ratio_seen))

    def restore(self, state):
        """Continue from :meth:`state` (collective: InputError everywhere on a mismatch)."""
        opened = np.asarray(state["ever_opened"]).ravel()
        ok = len(opened) == len(self.ever_opened) and bool(np.all((opened == 0) | (opened == 1)))
        if not self.comm.allreduce(int(ok), op=MPI.MIN):
            raise InputError("the contact strain state does not match this rank's contacts")
        self.ever_opened = opened.astype(bool)
        self.max_ratio_seen = float(np.asarray(state["max_ratio_seen"]))


class ContactStrainObservable(Observable):
    """The linearisation check, at every sample whatever is asked
    (:class:`ContactStrainCalculator`): contacts opened at least once, the mean fraction
    open, the largest stretch."""

    name = "contacts"
    ROWS = {"ever_opened": "contacts"}

    def __init__(self, setup):
        self.every, self.packing = setup.every[0], setup.packing
        self.strain = ContactStrainCalculator(setup.packing)
        self.checks, self.opened = 0, 0  # contact checks, open contacts summed over them

    def sample(self, now):
        now.strain = self.strain.sample(now.u)
        self.checks += 1
        self.opened += now.strain["n_open"]

    def state(self):
        s = self.strain.state()
        data = dict(max_ratio_seen=s["max_ratio_seen"],
                    contact_counts=np.array([self.checks, self.opened], dtype=np.int64))
        return data, dict(ever_opened=s["ever_opened"])

    def restore(self, data, rows):
        self.strain.restore(dict(ever_opened=rows["ever_opened"],
                                 max_ratio_seen=data["max_ratio_seen"]))
        if "contact_counts" in data:
            self.checks, self.opened = (int(c) for c in np.asarray(data["contact_counts"]))
        else:  # written before observables were classes: (checks, Psi samples, open)
            counts = np.asarray(data["counts"])
            self.checks, self.opened = int(counts[0]), int(counts[2])

    def result(self):
        checks = max(self.checks * self.packing.n_contacts, 1)
        return {}, dict(contacts_opened_fraction=self.strain.opened_fraction(),
                        contacts_open_fraction_mean=self.opened / checks,
                        max_normal_displacement_over_overlap=self.strain.max_ratio_seen,
                        n_samples=self.checks), {}

    def destroy(self):
        self.strain.destroy()

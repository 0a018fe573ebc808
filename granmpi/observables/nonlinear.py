"""What only the nonlinear run observes: the state of the contacts at the current positions.

The full equation of motion (:mod:`granmpi.dynamics.nonlinear`) lets contacts open
and form, so besides md's observables on its state (K_l, S_v and Psi_i over
the reference contacts) the nonlinear run measures what the linear model
leaves out:

- :class:`NonlinearContacts`: reference contacts open, new contacts, the
  rms displacement from the packing R (always);
- :class:`NonlinearEnergy`: md's energies per particle, with the harmonic
  energy at the current positions less that of R ('energy');
- :class:`CurrentPsi`: Psi_i over the contacts at the current positions
  (:func:`current_psi`; with 'psi').

Each reads the run's :class:`~granmpi.dynamics.nonlinear.NonlinearIntegrator`
(``setup.integ``); the final quench and the set of the run's observables
are in :mod:`granmpi.dynamics.nonlinear`.
"""

import math

import numpy as np

from ..parallel import allreduce_sum_int, exact_sum
from .energy import energy_attrs
from .protocol import Observable
from .statistics import BlockAverage

__all__ = ["NonlinearContacts", "NonlinearEnergy", "CurrentPsi", "current_psi"]


class NonlinearContacts(Observable):
    """Reference contacts open (``r >= sigma``), new contacts per reference contact, the
    rms displacement from R; ``contacts_opened_fraction`` and
    ``contacts_open_fraction_mean`` keep md's names but count real openings (md's
    linear check is kept as ``linear_contacts_opened_fraction``)."""

    name = "nl_contacts"
    ROWS = {"ref_ever_opened": "contacts"}

    def __init__(self, setup):
        self.integ, self.comm, self.packing = setup.integ, setup.comm, setup.packing
        self.every, self.n = setup.every[0], setup.packing.n
        self.linear = setup.contacts
        self.blocks = {name: BlockAverage(()) for name in ("nl_open", "nl_new", "nl_rms")}
        self.ref_ever_opened = np.zeros(len(self.integ.ref_pair), dtype=bool)
        self.max_new = 0

    def sample(self, now):
        it = self.integ
        r, _ = it.pair_geometry()
        now.pair_r = r
        touching = r < it.sigma
        closed = np.zeros(len(it.ref_pair), dtype=bool)
        listed = it.ref_pair >= 0
        closed[listed] = touching[it.ref_pair[listed]]
        self.ref_ever_opened |= ~closed
        n_ref = max(self.packing.n_contacts, 1)
        n_open = allreduce_sum_int(self.comm, int((~closed).sum()))
        n_new = allreduce_sum_int(self.comm, int((touching & it.counted
                                                  & ~it.is_reference).sum()))
        self.max_new = max(self.max_new, n_new)
        self.blocks["nl_open"].add(np.array(n_open / n_ref))
        self.blocks["nl_new"].add(np.array(n_new / n_ref))
        ua = it.u_a
        self.blocks["nl_rms"].add(np.array(math.sqrt(
            float(exact_sum(self.comm, (ua * ua).ravel())[0]) / self.n)))

    def state(self):
        data, rows = super().state()
        data["nl_max_new"] = np.int64(self.max_new)
        rows["ref_ever_opened"] = self.ref_ever_opened.astype(np.uint8)
        return data, rows

    def restore(self, data, rows):
        super().restore(data, rows)
        self.max_new = int(data["nl_max_new"])
        self.ref_ever_opened = np.asarray(rows["ref_ever_opened"]).astype(bool)

    def result(self):
        attrs = _scalar_attrs(self.blocks, (("nl_open", "contacts_open_fraction_mean"),
                                            ("nl_new", "new_contacts_per_contact"),
                                            ("nl_rms", "rms_displacement")))
        attrs["contacts_opened_fraction"] = allreduce_sum_int(
            self.comm, int(self.ref_ever_opened.sum())) / max(self.packing.n_contacts, 1)
        attrs["linear_contacts_opened_fraction"] = self.linear.strain.opened_fraction()
        attrs["max_new_contacts"] = int(self.max_new)
        attrs["pair_list_rebuilds"] = int(self.integ.rebuilds)
        return {}, attrs, {}


def _scalar_attrs(blocks, names):
    """attrs ``key`` and ``key_err`` of scalar series (nan before the first sample)."""
    attrs = {}
    for name, key in names:
        res = blocks[name].result() if blocks[name].count else None
        attrs[key] = float(res["mean"]) if res else float("nan")
        attrs[f"{key}_err"] = float(res["err"]) if res else float("nan")
    return attrs


class NonlinearEnergy(Observable):
    """Kinetic energy, and the harmonic energy at the current positions less that of R,
    per particle: md's ``*_energy_per_particle`` attributes (after
    :class:`NonlinearContacts` in a tick, whose pair distances it reuses)."""

    name = "nl_energy"

    def __init__(self, setup):
        self.integ, self.comm, self.every = setup.integ, setup.comm, setup.every[0]
        self.n, self.mass = setup.packing.n, setup.packing.attrs["mass"]
        self.blocks = {"nl_energy": BlockAverage((2,))}

    def sample(self, now):
        it = self.integ
        r = getattr(now, "pair_r", None)
        if r is None:
            r, _ = it.pair_geometry()
        va = it.v_a
        kinetic = 0.5 * self.mass * float(exact_sum(self.comm, va.ravel() ** 2)[0]) / self.n
        potential = it.potential_change(r) / self.n
        self.blocks["nl_energy"].add(np.array([kinetic, potential]))

    def result(self):
        block = self.blocks["nl_energy"]
        if not block.count:
            return {}, {}, {}
        return {}, energy_attrs(block.result()), {}


class CurrentPsi(Observable):
    """Psi_i over the contacts at the current positions (``psi_current``, its mean over
    particles ``psi_current_mean``), on Psi's cadence."""

    name = "nl_psi_current"
    ROWS = {"psi_current_sum": "particles"}

    def __init__(self, setup):
        self.integ, self.comm, self.every = setup.integ, setup.comm, setup.every[2]
        self.n = setup.packing.n
        self.psi_current_sum = np.zeros(len(setup.packing.positions))
        self.blocks = {"nl_psi_current": BlockAverage(())}

    def sample(self, now):
        psi = current_psi(self.integ)
        self.psi_current_sum += psi
        self.blocks["nl_psi_current"].add(np.array(float(exact_sum(self.comm, psi)[0]) / self.n))

    def state(self):
        data, rows = super().state()
        rows["psi_current_sum"] = self.psi_current_sum
        return data, rows

    def restore(self, data, rows):
        super().restore(data, rows)
        self.psi_current_sum = np.asarray(rows["psi_current_sum"], dtype=np.float64).copy()

    def result(self):
        attrs = _scalar_attrs(self.blocks, (("nl_psi_current", "psi_current_mean"),))
        count = max(self.blocks["nl_psi_current"].count, 1)
        return {}, attrs, dict(psi_current=(self.psi_current_sum / count, self.n))


def current_psi(it):
    """Psi_i over the contacts at the current positions of a
    :class:`~granmpi.dynamics.nonlinear.NonlinearIntegrator` (n_own,)."""
    r, _ = it.pair_geometry()
    vl = it.ghost_velocities()
    norm = np.sqrt((vl * vl).sum(axis=1))
    vhat = np.zeros_like(vl)
    moving = norm > 0
    vhat[moving] = vl[moving] / norm[moving, None]
    on = np.flatnonzero(r < it.sigma)
    a, b = it.a[on], it.b[on]
    dots = (vhat[a] * vhat[b]).sum(axis=1)
    total = np.zeros(it.n_own)
    count = np.zeros(it.n_own)
    for ends in (a, b):
        own = ends < it.n_own
        np.add.at(total, ends[own], dots[own])
        np.add.at(count, ends[own], 1.0)
    return np.divide(total, count, out=np.zeros_like(total), where=count > 0)

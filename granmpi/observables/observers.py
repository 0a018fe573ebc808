"""The set of observables a run asks for, sampled on their own cadences: :class:`Observers`.

``granmpi md`` and ``granmpi sample`` (and the nonlinear run, through its
subclass) hand their states to one :class:`Observers`, so they write the
same datasets from the same code. It builds the contact check first, then
the built-in observables a run names with ``--observe`` (:data:`BUILTIN`,
in the order they are sampled), then any extra ones, and gathers their
checkpoints and results.
"""

from .. import params
from ..errors import InputError
from ..operators import Destroyable
from .contact_strain import ContactStrainObservable
from .energy import Energy
from .mode_kinetic_energy import ModeKineticEnergyObservable
from .protocol import Setup, Tick
from .psi import PsiObservable
from .structure_factor import StructureFactorObservable

__all__ = ["Observers", "BUILTIN", "OBSERVABLES"]

# the --observe names and their classes, in the order they are sampled
BUILTIN = {"modes": ModeKineticEnergyObservable, "energy": Energy, "sv": StructureFactorObservable,
           "psi": PsiObservable}
OBSERVABLES = params.OBSERVABLES  # the spec's names; every one has its class here
assert tuple(BUILTIN) == OBSERVABLES, "granmpi.params.OBSERVABLES and observables.BUILTIN differ"


class Observers(Destroyable):
    """The observables a run asks for, looped over on their own cadences (collective).

    ``observe`` is a subset of :data:`OBSERVABLES`; ``vectors`` this rank's
    columns of the stored eigenvectors (needed for 'modes'); ``every`` the
    intervals (in ticks: steps for md, samples for exact sampling) of
    (modes/energy/contact check, S_v, Psi). The contact check
    (:class:`ContactStrainObservable`) runs first whatever is asked; then
    the built-in observables in the order of :data:`BUILTIN`, then
    ``extra``: callables of a :class:`~granmpi.observables.protocol.Setup`
    returning an :class:`~granmpi.observables.protocol.Observable` (a class
    will do).
    The same code path serves ``granmpi md`` and ``granmpi sample``, so both
    write the same datasets (:meth:`summary`). ``potential``: None (the
    potential energy is the unstressed ``k |A u|^2 / 2``), or the Mat of the
    dynamics (the stressed K), whose ``u . K u / 2`` it then is (one product
    per sample).
    """

    def __init__(self, comm, packing, vectors, observe, q_max, shells, per_bin, every,
                 potential=None, extra=(), integ=None):
        self.comm, self.packing, self.n = comm, packing, packing.n
        self.setup = Setup(comm, packing, vectors, q_max, shells, per_bin, every, potential,
                           integ)
        self.every = self.setup.every
        want = set(observe)
        self.items = []
        try:
            self.setup.contacts = self._add(ContactStrainObservable(self.setup))
            for name, cls in BUILTIN.items():
                if name in want:
                    self._add(cls(self.setup))
            for make in extra:
                self._add(make(self.setup))
        except BaseException:
            self.destroy()
            raise

    def _add(self, item):
        if not item.name or any(other.name == item.name for other in self.items):
            raise InputError(f"an observable needs a name of its own, not {item.name!r}")
        self.items.append(item)
        return item

    def get(self, name):
        """The observable called ``name``, or None."""
        return next((item for item in self.items if item.name == name), None)

    def part(self, name, attr):
        """Attribute ``attr`` of the observable ``name``, or None when it is not observed."""
        item = self.get(name)
        return getattr(item, attr) if item is not None else None

    # what the runs and benchmarks read: the primitives, or None when not observed
    strain = property(lambda self: self.setup.contacts.strain, doc="ContactStrainCalculator")
    modes = property(lambda self: self.part("modes", "projection"),
                     doc="ModeKineticEnergyCalculator")
    sv = property(lambda self: self.part("sv", "structure"), doc="StructureFactorCalculator")
    waves = property(lambda self: self.part("sv", "waves"), doc="WaveVectors")
    align = property(lambda self: self.part("psi", "align"), doc="PsiCalculator")

    def sample(self, u, v, tick):
        """Accumulate what is due at ``tick`` (>= 1); u, v PETSc Vecs (collective)."""
        now = Tick(u, v, tick)
        for item in self.items:
            if item.due(tick):
                item.sample(now)

    # -- checkpoints

    def _totals(self):
        return dict(particles=self.packing.n, contacts=self.packing.n_contacts)

    def state(self):
        """(replicated datasets ``observers/<key>``, rows ``<key>``: (local, total))."""
        data, rows, totals = {}, {}, self._totals()
        for item in self.items:
            d, r = item.state()
            for out, new in ((data, {f"observers/{k}": v for k, v in d.items()}),
                             (rows, {k: (v, totals[item.ROWS[k]]) for k, v in r.items()})):
                clash = set(out) & set(new)
                if clash:
                    raise InputError(f"observable {item.name!r} writes {sorted(clash)}, "
                                     "which another observable writes too")
                out.update(new)
        return data, rows

    def read_rows(self, group):
        """This rank's rows of :meth:`state` from an open HDF5 group (collective open)."""
        p = self.packing
        c0 = self.comm.exscan(len(p.contacts)) or 0
        where = dict(particles=slice(p.offset, p.offset + len(p.positions)),
                     contacts=slice(c0, c0 + len(p.contacts)))
        out = {}
        for item in self.items:
            for key, kind in item.ROWS.items():
                if key not in group:
                    raise InputError(f"the checkpoint has no {key} (observable {item.name!r}): "
                                     "it was written for other observables")
                out[key] = group[key][where[kind]]
        return out

    def restore(self, data, rows):
        """Continue exactly from :meth:`state` (``data`` and ``rows`` keys as written)."""
        prefix = "observers/"
        mine = {k[len(prefix):]: v for k, v in data.items() if k.startswith(prefix)}
        for item in self.items:
            try:
                item.restore(mine, {key: rows[key] for key in item.ROWS})
            except (KeyError, InputError) as err:
                raise InputError(f"the checkpoint has no usable state of observable "
                                 f"{item.name!r} ({err}): it was written for other "
                                 "observables") from None

    # -- results

    def summary(self):
        """(datasets, attributes, rows) of the results (collective), merged in order."""
        data, attrs, rows = {}, dict(n_psi_samples=0, n_sv_samples=0), {}
        for item in self.items:
            d, a, r = item.result()
            data.update(d)
            attrs.update(a)
            rows.update(r)
        return data, attrs, rows

    def destroy(self):
        for item in reversed(self.items):
            item.destroy()
        self.items = []

    @staticmethod
    def warn_if_open(logger, attrs, threshold, B):
        if attrs["contacts_open_fraction_mean"] > threshold:
            logger.warning(
                "warning: on average %.3g of the contacts are open at a sample (%.3g opened at "
                "least once; largest normal displacement %.3g times the overlap): above %g, "
                "the linear model is invalid for B = %g", attrs["contacts_open_fraction_mean"],
                attrs["contacts_opened_fraction"],
                attrs["max_normal_displacement_over_overlap"], threshold, B)

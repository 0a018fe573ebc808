"""The observable protocol: what a run hands its observables, and what they give back.

A run samples a list of :class:`Observable` objects (name, cadence,
``sample``, ``state``/``restore`` for checkpoints, ``result``) through
:class:`~granmpi.observables.observers.Observers`; each one builds itself
from a :class:`Setup` and samples a :class:`Tick`. Keeping the protocol
apart from the quantities lets a new observable be one class, passed to
``run_md`` or ``run_exact`` as ``extra_observables``, with checkpoints and
results handled like those of the built-in ones.

Collective: every rank builds every observable and calls ``sample`` in the
same order; ``sample`` leaves the same values on every rank.
"""

import numpy as np

from .statistics import BlockAverage

__all__ = ["Tick", "Setup", "Observable", "local_entries", "series_datasets"]


def local_entries(v):
    """This rank's entries of a PETSc Vec or an array, as a flat float64 array."""
    if hasattr(v, "getArray"):
        v = v.getArray(readonly=True)
    return np.asarray(v, dtype=np.float64).ravel()


class Tick:
    """What one tick hands its observables: ``u``, ``v`` (PETSc Vecs), ``va`` (v's local
    entries, read-only), ``tick`` (>= 1); observables may leave results for later ones
    (the contact check leaves ``strain``,
    :meth:`~granmpi.observables.contact_strain.ContactStrainCalculator.sample`'s dict)."""

    def __init__(self, u, v, tick):
        self.u, self.v, self.tick = u, v, tick
        self.va = v.getArray(readonly=True)
        self.strain = None


class Setup:
    """What an observable may need to build itself: the communicator, the packing, this
    rank's stored eigenvector columns (``vectors``, or None), the S_v grid (``q_max``,
    ``shells``, ``per_bin``), the cadences ``every`` = (contact check / modes / energy,
    S_v, Psi) in ticks, ``potential`` (the Mat of u.K u / 2, or None), ``integ`` (the
    integrator, for observables of the nonlinear state) and ``contacts`` (the run's
    :class:`~granmpi.observables.contact_strain.ContactStrainObservable`, built first)."""

    def __init__(self, comm, packing, vectors, q_max, shells, per_bin, every, potential=None,
                 integ=None):
        self.comm, self.packing, self.vectors = comm, packing, vectors
        self.q_max, self.shells, self.per_bin = q_max, shells, per_bin
        self.every = tuple(int(e) for e in every)
        self.potential, self.integ, self.contacts = potential, integ, None


class Observable:
    """One observable of a run: the protocol that
    :class:`~granmpi.observables.observers.Observers` loops over.

    - ``name``: unique in a run;
    - ``every``: the cadence in ticks (md steps, exact samples); 0: never
      sampled, only :meth:`result` (e.g. a final quench);
    - :meth:`sample` (collective) accumulates one sample from a :class:`Tick`;
    - :meth:`state` / :meth:`restore`: ``(data, rows)``, data a dict of
      arrays every rank holds whole (the checkpoint's ``observers/<key>``),
      rows a dict of this rank's rows (the checkpoint's ``<key>``), each
      declared in ``ROWS`` as indexing 'particles' or 'contacts'; keys are
      the observable's own (its name or its blocks' names as a prefix: a
      key written twice is an error), so that the layout of the checkpoints
      is the same as before observables were classes; ``restore`` gets every
      observer's data and picks its own; a restored observable continues
      bitwise;
    - :meth:`result` (collective): ``(datasets, attributes, rows)`` of the
      results group, rows as (this rank's rows, total rows).

    ``blocks`` (name -> :class:`BlockAverage`, names unique in a run) are
    checkpointed by the base class, as ``<block name>/...``. Adding an
    observable is one class::

        class MaxSpeed(Observable):
            '''The largest |v_i| at each sample, averaged.'''
            name = "max_speed"

            def __init__(self, setup):
                self.comm, self.every = setup.comm, setup.every[0]
                self.blocks = {"max_speed": BlockAverage(())}  # checkpointed

            def sample(self, now):
                v2 = (now.va.reshape(-1, 3) ** 2).sum(axis=1).max(initial=0.0)
                top = self.comm.allreduce(float(v2), op=MPI.MAX)
                self.blocks["max_speed"].add(np.array(math.sqrt(top)))

            def result(self):
                r = self.blocks["max_speed"].result()
                return {}, dict(max_speed=float(r["mean"])), {}

    and passed to a run as ``extra_observables=[MaxSpeed]`` (any callable of a
    :class:`Setup`); the built-in ones are in
    :data:`~granmpi.observables.observers.BUILTIN`, keyed by their ``--observe`` names.
    """

    name = None
    every = 1
    ROWS = {}

    def due(self, tick):
        return bool(self.every) and tick % self.every == 0

    def sample(self, now):
        pass

    def state(self):
        blocks = getattr(self, "blocks", {})
        data = {f"{name}/{key}": value for name, block in blocks.items()
                for key, value in block.state().items()}
        return data, {}

    def restore(self, data, rows):
        for name in getattr(self, "blocks", {}):
            prefix = f"{name}/"
            self.blocks[name] = BlockAverage.from_state(
                {k[len(prefix):]: v for k, v in data.items() if k.startswith(prefix)})

    def result(self):
        return {}, {}, {}

    def destroy(self):
        pass


def series_datasets(name, block):
    """The datasets of a vector-valued series: mean, err, tau, reliable."""
    r = block.result()
    return {name: r["mean"], f"{name}_err": r["err"], f"{name}_tau": r["tau"],
            f"{name}_reliable": r["reliable"]}

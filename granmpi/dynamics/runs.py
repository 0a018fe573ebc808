"""The run skeleton that ``granmpi md``, ``granmpi sample`` and the nonlinear run share.

A run is a sequence of *ticks* (time steps for md, samples for exact
sampling) driven by :class:`Run`:

- :meth:`Run.drive` calls ``prepare()``, the production :meth:`Run.loop`,
  then ``results()``, records the warnings, and destroys what ``OWNED``
  names, whatever happens;
- :meth:`Run.loop` calls ``advance()`` once per tick until ``position()``
  reaches ``total``; every ``CHECK_EVERY`` ticks every rank votes
  (:meth:`Run.vote`, one Allreduce) on whether a signal was caught on some
  rank or a checkpoint is due (``checkpoint_every`` seconds of wall time, as
  seen by rank 0); either writes a checkpoint (``write_checkpoint(wall)``),
  and a signal then ends the loop (the run returns None: the command exits
  with status 3, ``EXIT_INTERRUPTED``). ``stop_at`` behaves as a SIGTERM at
  that tick (tests); ``FAULT_POINT`` names an
  :func:`~granmpi.parallel.inject_fault` point checked at every vote;
- :class:`Signals` turns SIGTERM and SIGUSR1 into a flag for the next vote;
- early in the loop it logs an estimate of the loop's wall time from its
  own work count: the ticks left times the measured cost of the second tick
  (the first may hold one-off costs: compilation, preconditioner set-up),
  through :class:`~granmpi.log.Estimate`, which other long stages use too
  (the expected S_v solves of ``granmpi sample``, FIRE, the eigensolvers);
- :func:`datasets`, :func:`read_data` and :func:`put_rows` are the
  checkpoint helpers (every dataset name under a group; the replicated
  datasets under a prefix; a collective write of this rank's slab).

A subclass sets ``OWNED``, ``LABEL`` (the log prefix: "md", "sample") and
``TICKS`` (the progress label) and defines ``prepare``, ``advance``,
``position``, ``write_checkpoint(wall)`` and ``results``; the attributes
``comm``, ``logger``, ``ckpt`` (the checkpoint path), ``total`` and ``wall``
(seconds of earlier loop segments, restored on resume) are read here.
Resuming is the subclass's ``prepare``: it restores the tick and the state
from ``ckpt``; the loop then continues from ``position()``.
"""

import os
import signal
import time

import numpy as np
from mpi4py import MPI

from ..log import LONG_SECONDS, Estimate, Progress, WarningRecorder  # noqa: F401 (re-exported)
from ..operators import Destroyable
from ..parallel import inject_fault
from ..params import default

__all__ = ["Signals", "Run", "Estimate", "datasets", "read_data",
           "put_rows", "remove_checkpoint", "LONG_SECONDS"]

class Signals:
    """Remember SIGTERM/SIGUSR1 instead of dying; restore the old handlers on exit."""

    NAMES = ("SIGTERM", "SIGUSR1")

    def __init__(self):
        self.caught = None

    def __enter__(self):
        self._old = {}
        for name in self.NAMES:
            sig = getattr(signal, name)
            self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        self.caught = signal.Signals(signum).name

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)


def remove_checkpoint(comm, path):
    """The results are written: the checkpoint has served (collective)."""
    comm.Barrier()
    if comm.Get_rank() == 0 and os.path.exists(path):
        os.remove(path)
    comm.Barrier()


class Run(Destroyable):
    """The production loop with checkpoints, signals and resume (see the module doc)."""

    OWNED = ()
    LABEL = "run"
    TICKS = "ticks"
    CHECK_EVERY = 1       # ticks between collective votes on signals and checkpoints
    FAULT_POINT = None    # a granmpi.parallel.inject_fault point at every vote
    PROGRESS = None       # the progress label (default "LABEL TICKS")
    checkpoint_every = default("checkpoint_every")

    # -- what a subclass defines

    def prepare(self):
        raise NotImplementedError

    def advance(self):
        """One tick (collective)."""
        raise NotImplementedError

    def position(self):
        """Ticks done."""
        raise NotImplementedError

    def write_checkpoint(self, wall):
        raise NotImplementedError

    def results(self):
        raise NotImplementedError

    def progress_note(self, position):
        return ""

    def stopped_message(self, why):
        return (f"{self.LABEL}: stopped by {why} after {self.position()} of {self.total} "
                f"{self.TICKS}; checkpoint {self.ckpt} written; continue with --resume")

    # -- the skeleton

    def vote(self, signals, last_checkpoint, now):
        """(a signal was caught on some rank, a checkpoint is due) -- the same on all ranks."""
        due = self.comm.Get_rank() == 0 and now - last_checkpoint > self.checkpoint_every
        flags = np.zeros(2, dtype=np.int64)
        self.comm.Allreduce(np.array([bool(signals.caught), due], np.int64), flags, op=MPI.MAX)
        return bool(flags[0]), bool(flags[1])

    def remove_checkpoint(self):
        remove_checkpoint(self.comm, self.ckpt)

    def loop(self, stop_at=None):
        """Advance to ``total``; the reason it stopped early, or None (collective)."""
        start = time.perf_counter()
        last_ckpt = start
        first = self.position()
        progress = Progress(self.logger, self.PROGRESS or f"{self.LABEL} {self.TICKS}",
                            total=self.total - first, interval=10.0)
        estimate = Estimate(self.comm, self.logger, self.LABEL, self.TICKS)
        interrupted = None
        with Signals() as signals:
            while self.position() < self.total:
                timed = self.position() == first + 1 and self.total - first > 2
                if timed:
                    estimate.start()
                self.advance()
                s = self.position()
                if timed:
                    estimate.first_done(self.total - s, self.total - first)
                if stop_at is not None and s == stop_at:
                    signals.caught = signals.caught or "stop_at"
                if s % self.CHECK_EVERY == 0 or s == stop_at:
                    if self.FAULT_POINT:
                        inject_fault(self.comm, self.FAULT_POINT)
                    now = time.perf_counter()
                    caught, due = self.vote(signals, last_ckpt, now)
                    if (caught or due) and s < self.total:
                        self.write_checkpoint(self.wall + now - start)
                        last_ckpt = time.perf_counter()
                        if caught:
                            interrupted = signals.caught or "a signal on another rank"
                            break
                progress.update(s - first, self.progress_note(s))
        self.wall += time.perf_counter() - start
        if interrupted:
            self.logger.warning("%s", self.stopped_message(interrupted))
        return interrupted

    def drive(self, checkpoint_every, stop_at):
        """prepare, loop, results; None if stopped early (collective)."""
        self.checkpoint_every = float(checkpoint_every)
        try:
            with WarningRecorder(self.logger) as self.warnings:
                self.prepare()
                if self.loop(stop_at):
                    return None
                return self.results()
        finally:
            self.destroy()


def datasets(group, prefix=""):
    """Every dataset name under an open HDF5 group, as paths relative to it."""
    out = []
    for key, item in group.items():
        name = f"{prefix}{key}"
        if hasattr(item, "items"):
            out += datasets(item, name + "/")
        else:
            out.append(name)
    return out


def read_data(group, prefix):
    """The replicated datasets of ``group`` whose names start with ``prefix``: name -> array."""
    return {k: group[k][()] for k in datasets(group) if k.startswith(prefix)}


def put_rows(comm, dset, where, values):
    """Collective write of this rank's slab (every rank takes part)."""
    if comm.Get_size() == 1:
        dset[where] = values
        return
    with dset.collective:
        dset[where] = values

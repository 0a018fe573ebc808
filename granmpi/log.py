"""One rank-aware logger, progress lines and up-front estimates of a stage's wall time from
its work count.

Rank 0 prints INFO and above. A warning is taken to be computed from global
values (the same on every rank: an opened-contact fraction, a stability
limit), so the other ranks do not print it again: they print errors, and the
warnings marked rank-local (``extra=RANK_LOCAL``: a problem of this rank's
own data), whose line names the rank (``[r] ``, on more than one rank). Every
rank still records its warnings (:class:`WarningRecorder`).
"""

import logging
import sys
import time

__all__ = ["get_logger", "Progress", "Estimate", "WarningRecorder", "LONG_SECONDS", "RANK_LOCAL"]

LONG_SECONDS = 30.0  # an estimate above this is logged as a long stage
RANK_LOCAL = {"rank_local": True}  # logger.warning(..., extra=RANK_LOCAL): this rank's problem


def _printed_here(rank):
    """The stderr filter of rank ``rank``: rank 0 prints what its level lets through, the
    others errors and rank-local warnings only (a global warning is rank 0's to print)."""
    def keep(record):
        return rank == 0 or record.levelno >= logging.ERROR or getattr(record, "rank_local",
                                                                       False)
    return keep


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time of each record."""

    def __init__(self):
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):
        pass


def get_logger(comm, name="granmpi"):
    """The granmpi logger, set up for this rank of ``comm``."""
    logger = logging.getLogger(name)
    if not getattr(logger, "_granmpi_configured", False):
        handler = _StderrHandler()
        rank = comm.Get_rank()
        prefix = "" if comm.Get_size() == 1 else f"[{rank}] "
        handler.setFormatter(logging.Formatter(f"{prefix}%(message)s"))
        handler.addFilter(_printed_here(rank))
        logger.addHandler(handler)
        logger.propagate = False
        logger._granmpi_configured = True
        logger.setLevel(logging.INFO if rank == 0 else logging.WARNING)
    return logger


class Progress:
    """Progress lines with rate, at most one every ``interval`` seconds."""

    def __init__(self, logger, label, total=None, interval=5.0):
        self.logger, self.label, self.total, self.interval = logger, label, total, interval
        self.start = self.last = time.perf_counter()

    def update(self, done, message=""):
        now = time.perf_counter()
        if now - self.last < self.interval:
            return
        self.last = now
        rate = done / max(now - self.start, 1e-12)
        eta = ""
        if self.total:
            eta = f", {max(self.total - done, 0) / max(rate, 1e-12):.0f} s left"
        self.logger.info("%s: %d (%.0f/s%s) %s", self.label, done, rate, eta, message)

    @property
    def elapsed(self):
        return time.perf_counter() - self.start


def seconds_text(seconds):
    """A duration for a log line: whole seconds from 10 s, two digits below."""
    return f"{seconds:.0f}" if seconds >= 10 else f"{seconds:.2g}"


class Estimate:
    """The wall time of a stage from its work count: units left times one unit's cost.

    ``start()`` before a unit, ``first_done(left)`` after it: logs (on rank 0,
    through ``logger``) ``LABEL: N units, one took T s: about E s more`` as an
    INFO line, marked as a long stage above ``LONG_SECONDS``; ``seconds``
    holds E. The unit's cost is the maximum over ranks (one allreduce, so
    every rank calls ``first_done``); with ``timed`` units between ``start``
    and ``first_done``, their mean. A ``note`` (where the count N comes from,
    when it is itself an estimate) follows the units in parentheses; with
    ``bound`` N is an upper limit, and the line says ``at most E s more``.
    """

    def __init__(self, comm, logger, label, unit, note=None, bound=False):
        self.comm, self.logger, self.label, self.unit = comm, logger, label, unit
        self.note, self.bound = note, bound
        self.seconds = None
        self._t0 = None

    def start(self):
        self._t0 = time.perf_counter()

    def first_done(self, left, total=None, timed=1):
        from mpi4py import MPI

        first = self.comm.allreduce(time.perf_counter() - self._t0, op=MPI.MAX) / timed
        self.seconds = first * max(float(left), 0.0)
        if self.logger is not None:
            long = " (a long stage)" if self.seconds > LONG_SECONDS and not self.bound else ""
            note = f" ({self.note})" if self.note else ""
            self.logger.info("%s: %d %s%s, one took %.3g s: %s %s s more%s",
                             self.label, total if total is not None else int(left) + 1, self.unit,
                             note, first, "at most" if self.bound else "about",
                             seconds_text(self.seconds), long)
        return self.seconds


class WarningRecorder(logging.Handler):
    """Collects the warnings a logger emits while attached (``with``), for the results."""

    def __init__(self, logger):
        super().__init__(logging.WARNING)
        self.logger, self.messages = logger, []

    def emit(self, record):
        message = record.getMessage()
        if message not in self.messages:
            self.messages.append(message)

    def __enter__(self):
        self.logger.addHandler(self)
        return self

    def __exit__(self, *exc):
        self.logger.removeHandler(self)

    def text(self):
        return "\n".join(self.messages)

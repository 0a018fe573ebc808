"""The dynamics of a packing: the integrators, and the runs of ``granmpi md`` that drive them.

- :mod:`~granmpi.dynamics.integrator`: DPD-VV for the linearised equation
  ``m u'' + Gamma u' + H u = F^R`` (:class:`Integrator`) and its stability limits;
- :mod:`~granmpi.dynamics.nonlinear`: DPD-VV for the full equation of motion
  (eq. 1, :class:`NonlinearIntegrator`) and its run (:class:`NonlinearRun`);
- :mod:`~granmpi.dynamics.md`: ``granmpi md``'s run (:class:`MDRun`: set-up,
  loop, checkpoints, snapshots, results), linear by default, with the
  integrator and observers as hooks that :class:`NonlinearRun` replaces;
- :mod:`~granmpi.dynamics.runs`: the run skeleton under every run, ``granmpi
  sample``'s too (the loop, the checkpoint vote, signals, resume).

The layers import downwards only: runs <- md <- nonlinear, and :func:`run_md`
here picks the run for ``config.dynamics``.
"""

from .integrator import (Integrator, largest_eigenvalue, limit_from_spectrum, mode_stability_limit,
                         mode_stable, stability_limit)
from .md import EXIT_INTERRUPTED, MDConfig, MDRun, checkpoint_path, snapshot_path
from .nonlinear import NonlinearIntegrator, NonlinearRun
from ..params import default

__all__ = ["Integrator", "stability_limit", "limit_from_spectrum", "mode_stable",
           "mode_stability_limit", "largest_eigenvalue", "MDConfig", "MDRun",
           "NonlinearIntegrator", "NonlinearRun", "run_md", "EXIT_INTERRUPTED",
           "checkpoint_path", "snapshot_path"]


def run_md(comm, path, config, logger, resume=False, force=False, checkpoint=None,
           snapshots=None, checkpoint_every=default("checkpoint_every"), command=None,
           stop_at=None, extra_observables=()):
    """Run (or resume) md on ``path``; returns the results, or None if interrupted.

    ``config.dynamics`` picks :class:`MDRun` (linear) or :class:`NonlinearRun`;
    ``stop_at``: behave as if SIGTERM arrived at that step (for tests);
    ``extra_observables``: see :class:`MDRun`.
    """
    run_class = NonlinearRun if config.dynamics == "nonlinear" else MDRun
    run = run_class(comm, path, config, logger, resume, force, checkpoint, snapshots, command,
                    extra_observables)
    return run.drive(checkpoint_every, stop_at)

"""Post-processing of granmpi result files: read, reduce over packings, summarise.

The library behind the analysis scripts (``analysis/aggregate.py`` is its
command line; ``paper_figures.py`` and ``campaign_report.py`` draw and report
its summaries). h5py and numpy only: no MPI, no PETSc.

- ``read``: the runs of result files (one per ``/results/<model>/<method>``
  group, nonlinear results too), checked and grouped by (model, method, N);
- ``reduce``: per file, then mean and standard error over the packings of a
  group; the theory on the same grids (``granmpi.theory``); the fits;
- ``summary``: the summary file, written and read back.
"""

from .read import LINEAR, PHYSICS, AggregateError, collect, expand, hessian_model, read_runs
from .reduce import (collapse, fit_power_law, group_summary, lowest_shell_ratio, mean_sem,
                     psi_finite_size_fit, psi_fits, reduce_modes, reduce_sv, summarise, sv_exponent,
                     sv_keys, theory_curves)
from .summary import (SUMMARY_SCHEMA, SUMMARY_VERSION, collapse_lines, is_summary, read_summary,
                      write_summary)

__all__ = ["LINEAR", "PHYSICS", "AggregateError", "collect", "expand", "hessian_model",
           "read_runs", "collapse", "fit_power_law", "group_summary", "lowest_shell_ratio",
           "mean_sem", "psi_finite_size_fit", "psi_fits", "reduce_modes", "reduce_sv",
           "summarise", "sv_exponent", "sv_keys", "theory_curves", "SUMMARY_SCHEMA",
           "SUMMARY_VERSION", "collapse_lines", "is_summary", "read_summary", "write_summary"]

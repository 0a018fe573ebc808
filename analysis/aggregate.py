#!/usr/bin/env python3
"""Average granmpi result files over packings, per size, into one summary file.

    python analysis/aggregate.py results/*.h5 -o summary.h5 [--bins 30] [--fit-shells 4]

Files of any mix of sizes, damping models and methods are grouped by (N,
model, method), N being the packing's nominal size (``n_initial``, before
rattler removal), model one of ``/results/<model>/`` and method ``md``,
``exact`` or ``nonlinear``. Within a group every file is one independent
packing; every quantity is first reduced per file, then averaged over the
files with its standard error (std / sqrt(packings)): S_v(q) matched by exact
shell and bin, K_l in logarithmic frequency bins, the mean instantaneous Psi
and the histogram of Psi_i, energies, moduli and sound speeds, the theory on
the same grids, the collapse check of the normal model at the lowest shell
(printed, and stored in ``/collapse/<model>/<method>``), the low-q exponent
of S_v per packing over its lowest ``--fit-shells`` exact shells, and the fit
Psi(N) = Psi_inf + a N^(-1/3) over the sizes (printed).

The Hessian model (``hessian_model`` of the linear runs, ``md`` and
``exact``: ``unstressed``, the paper's H, or ``stressed``, K with the
prestress kept) is one per summary, stored as the root attribute
``hessian_model``: files of both are refused, naming one of each; aggregate
them apart and overlay the two summaries (``paper_figures.py --overlay``,
``campaign_report.py --overlay``). Nonlinear runs (eq. 1, no Hessian model)
join either summary.

Files that do not belong together are refused, by name (exit status 1):
another schema or schema version, a checkpoint, a file without results, a
truncated file, and files of one damping model whose physics (B, eta_s,
eta_n, eta_t, phi, m, k) differ; a copy without its generation files exits
with status 2. A file that lacks a group the others have is named on stderr
and left out of that group only.

The reading, the reduction and the summary file are ``granmpi.post``; the
summary's layout is ``docs/schema.md`` ("Summary files"). Needs h5py and numpy
only (no MPI).
"""

import argparse
import sys

from granmpi.io.schema import MissingGenerationError
# fit_power_law, psi_finite_size_fit, read_summary, sv_exponent: tests/test_stressed_campaign.py
# reaches them through this script
from granmpi.post import (AggregateError, collapse_lines, expand, fit_power_law,  # noqa: F401
                          psi_finite_size_fit, psi_fits, read_summary, summarise, sv_exponent,
                          write_summary)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", help="result files (globs allowed)")
    parser.add_argument("-o", "--output", required=True, help="summary file to write")
    parser.add_argument("--bins", type=int, default=30, help="frequency bins for K_l")
    parser.add_argument("--fit-shells", type=int, default=4,
                        help="exact shells of S_v's low-q power-law fit, per packing (default 4)")
    args = parser.parse_args(argv)
    if args.bins < 1:
        parser.error("--bins must be at least 1")
    if args.fit_shells < 2:
        parser.error("--fit-shells must be at least 2")
    paths = expand(args.files)
    try:
        summary = summarise(paths, args.bins, args.fit_shells)
    except MissingGenerationError as exc:
        print(f"aggregate: {exc}", file=sys.stderr)
        return 2
    except AggregateError as exc:
        print(f"aggregate: {exc}", file=sys.stderr)
        return 1
    write_summary(summary, args.output, command=" ".join(sys.argv if argv is None else
                                                         ["aggregate.py", *argv]))
    for (model, method, n), (_, attrs) in summary["groups"].items():
        psi = f", Psi = {attrs['psi_mean']:.4f}" if "psi_mean" in attrs else ""
        if "sv_exponent_mean" in attrs:
            psi += (f", S_v ~ q^({attrs['sv_exponent_mean']:.3f} +- "
                    f"{attrs['sv_exponent_sem']:.3f}) over {attrs['sv_exponent_packings']} "
                    "packings")
        print(f"N = {n:7d} {model:10s} {method:5s}: {attrs['n_packings']} packings, "
              f"{attrs['n_samples']} samples{psi}")
    for (model, method), fit in psi_fits(summary).items():
        print(f"Psi(N) = Psi_inf + a N^(-1/3), {model} {method}: Psi_inf = "
              f"{fit['psi_inf']:.4f} +- {fit['psi_inf_err']:.4f}, a = {fit['a']:.4f} +- "
              f"{fit['a_err']:.4f} over {fit['n_sizes']} sizes")
    print(f"Hessian model: {summary['hessian_model']}")
    for line in collapse_lines(summary):
        print(line)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

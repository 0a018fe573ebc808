#!/usr/bin/env python3
"""The fold at the end of a command against the command: ``granmpi sample`` on a packing
with stored eigenvectors, the fold's own time read from the command's log.

    .venv/bin/python benchmarks/bench_fold.py P.h5 [--ranks 2] [--samples 10] [--q-max 0.3] \\
        [--json docs/benchmarks/fold.jsonl]

``P.h5`` holds a packing and ``/modes/eigenvectors`` (``granmpi modes --nev 50
--store-vectors``). The script runs, in one process each, under ``mpirun -n
RANKS``::

    granmpi sample P.h5 --model normal --samples S --observe modes,energy,sv,psi \\
        --q-max 0.3 --expected-sv none --force

(the command of ``docs/benchmarks/scale-512000.md``), times the whole command
from the outside (start-up, reading, sampling, the write of ``/results`` as a
new generation without a copy, then the fold), and reads from its log the
fold's wall time and the size of the file it wrote (the line ``FILE:
self-contained (... MiB in T s)`` of :func:`granmpi.stages.fold`). It prints
one JSON line (appended to ``--json``): N, the stored modes, the file size,
the fold's time, the command's wall time, their ratio, the sampling loop's
own time (the run's ``wall_seconds``), the load average before and after, and
what is left beside the file (nothing: no generation file, no checkpoint).
Fewer samples are the harder test: the fold costs the same, the command less.
``--smoke``: one rank, 2 samples, S_v up to |q| = 2 (the lowest shell of a small box).
"""

import os
import re
import sys
import time

import h5py

import harness  # benchmarks/ is the script's folder

FOLD = re.compile(r"self-contained \((\d+) generation files? folded in, (\d+) removed; "
                  r"([\d.]+) MiB in ([\d.eE+-]+) s\)")


def main(argv=None):
    parser = harness.parser(__doc__.splitlines()[0])
    parser.add_argument("file", help="a packing with /modes/eigenvectors")
    parser.add_argument("--ranks", type=int, default=2)
    parser.add_argument("--samples", type=int, default=10)
    parser.add_argument("--q-max", default="0.3", help="S_v up to this |q| (default 0.3)")
    parser.add_argument("--json", help="append the result line to this file")
    args = parser.parse_args(argv)
    if args.smoke:
        args.ranks, args.samples, args.q_max = 1, 2, "2.0"  # a tiny box: |q| >= 1.4
    with h5py.File(args.file, "r") as f:
        n = f["packing/positions"].shape[0]
        modes = f["modes/eigenvectors"].shape[0]
    command = harness.mpirun(args.ranks) + [sys.executable, "-m", "granmpi", "sample", args.file,
                                             "--model", "normal", "--samples", str(args.samples),
                                             "--observe", "modes,energy,sv,psi",
                                             "--q-max", args.q_max, "--expected-sv", "none",
                                             "--force"]
    run = harness.run(command)
    wall, (load_before, load_after) = run["wall"], run["load"]
    log = run["stdout"] + run["stderr"]
    if run["rc"] != 0:
        sys.exit(f"bench_fold: the command failed ({run['rc']}):\n{log}")
    found = FOLD.search(log)
    if not found:
        sys.exit(f"bench_fold: no fold line in the log:\n{log}")
    folded, removed, mib, fold = (int(found[1]), int(found[2]), float(found[3]),
                                  float(found[4]))
    with h5py.File(args.file, "r") as f:
        sampling = float(f["results/normal/exact"].attrs["wall_seconds"])
    folder, base = os.path.split(os.path.abspath(args.file))
    left = sorted(name for name in os.listdir(folder) if name.startswith(base + "."))
    row = dict(n=n, modes=modes, ranks=args.ranks, samples=args.samples, file_mib=mib,
               fold_seconds=fold, command_seconds=round(wall, 3),
               fold_fraction=round(fold / wall, 5), sampling_seconds=round(sampling, 3),
               generations_folded=folded, generations_removed=removed, left_beside=left,
               load_before=[round(x, 2) for x in load_before],
               load_after=[round(x, 2) for x in load_after],
               command=" ".join(["granmpi", "sample", os.path.basename(args.file)]
                                + command[command.index("sample") + 2:]),
               date=time.strftime("%Y-%m-%d"), revision=harness.revision())
    print(harness.append_record(args.json, row, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())

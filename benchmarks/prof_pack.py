#!/usr/bin/env python3
"""Per-rank cProfile of a granmpi command: one table of the costliest functions per rank.

    mpirun -n 2 .venv/bin/python benchmarks/prof_pack.py OUT_PREFIX pack -n 512000 --seed 1 --max-iter 4000 -o p.h5 --force

Runs ``granmpi.cli.main`` with the remaining arguments under cProfile on every
rank and writes ``OUT_PREFIX.RANK.txt`` (sorted by own time, 30 rows). A run
stopped by ``--max-iter`` still writes its profile.
"""
import cProfile, io, pstats, sys
from mpi4py import MPI
from granmpi.cli import main

prefix, args = sys.argv[1], sys.argv[2:]
profile = cProfile.Profile()
profile.enable()
try:
    main(args)
except SystemExit:
    pass
profile.disable()
text = io.StringIO()
pstats.Stats(profile, stream=text).sort_stats("tottime").print_stats(30)
with open(f"{prefix}.{MPI.COMM_WORLD.Get_rank()}.txt", "w") as f:
    f.write(text.getvalue())

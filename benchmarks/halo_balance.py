#!/usr/bin/env python3
"""Each rank's ghosts and pair-list rebuild time for `granmpi pack`'s random start.

    mpirun -n 2 .venv/bin/python benchmarks/halo_balance.py N [CUTOFF]

Distributes N random positions at phi = 0.74 (seed 1) as ``granmpi pack``
does, builds each rank's ghost layer at CUTOFF (default 1.3 sigma) and times
three pair-list builds per rank. Ranks whose domains are equally compact have
about as many ghosts and take about as long.
"""
import sys, time
import numpy as np
from mpi4py import MPI
from granmpi import kernels
from granmpi.decomposition import Halo
from granmpi.packing import box_for, random_start

comm = MPI.COMM_WORLD
n = int(sys.argv[1])
cutoff = float(sys.argv[2]) if len(sys.argv) > 2 else 1.3
box = np.full(3, box_for(n, 0.74, 1.0))
gid, x = random_start(comm, n, box, 1)
halo = Halo(comm, x, box, cutoff)
xl = np.concatenate([x, halo.exchange(x)])
gl = np.concatenate([gid, halo.exchange(gid)])
kernels.pair_list(xl[:100], gl[:100], 50, box, cutoff)  # compile or load outside the timing
times = []
for _ in range(3):
    t0 = time.perf_counter()
    a, _ = kernels.pair_list(xl, gl, len(x), box, cutoff)
    times.append(time.perf_counter() - t0)
lines = comm.gather(f"rank {comm.Get_rank()}: own {len(x)}, ghosts {halo.n_ghost}, pairs {len(a)}, "
                    f"rebuilds {' '.join(f'{t:.3f}' for t in times)} s, own x from "
                    f"{x[:, 0].min():.1f} to {x[:, 0].max():.1f}")
if comm.Get_rank() == 0:
    print("\n".join(lines))

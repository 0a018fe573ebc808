#!/usr/bin/env python3
"""The random-force draw, side by side in one process: granmpi.noise at a git revision and now.

    .venv/bin/python benchmarks/bench_noise.py REV [N]

Loads ``granmpi/noise.py`` as it was at ``REV`` (``git show``) beside the
installed one, and times ``normal_forces`` for N particles (default 64000) in 7
rounds of 20 draws, alternating which goes first; prints both medians, their
ratio and the largest difference between the two draws (the numbers agree to
the accuracy of ln, sqrt, cos and sin). Run it from the repository root.
"""
import importlib.util, subprocess, sys, time, types
import numpy as np
import granmpi
from granmpi import noise as new
src = subprocess.run(["git", "show", f"{sys.argv[1]}:granmpi/noise.py"], capture_output=True,
                     text=True, check=True).stdout
old = types.ModuleType("granmpi.noise_old"); old.__package__ = "granmpi"
exec(compile(src, "noise_old.py", "exec"), old.__dict__)
gid = np.arange(int(sys.argv[2]) if len(sys.argv) > 2 else 64000)
for m in (old, new):
    m.normal_forces(1, 0, gid)
res = {"old": [], "new": []}
for rnd in range(7):
    for name, m in (("old", old), ("new", new)) if rnd % 2 == 0 else (("new", new), ("old", old)):
        t = time.perf_counter()
        for s in range(20):
            m.normal_forces(1, s, gid)
        res[name].append((time.perf_counter() - t) / 20 * 1e3)
a, b = old.normal_forces(1, 3, gid), new.normal_forces(1, 3, gid)
print("N", len(gid), "old ms", [round(x, 2) for x in res["old"]], "median", round(np.median(res["old"]), 2))
print("N", len(gid), "new ms", [round(x, 2) for x in res["new"]], "median", round(np.median(res["new"]), 2))
print("ratio", round(np.median(res["old"]) / np.median(res["new"]), 2), "max |old - new|", np.abs(a - b).max())

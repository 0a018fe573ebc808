#!/usr/bin/env python3
"""Lowest eigenmodes of a packing's Hessian: granmpi (SLEPc) against scipy, side by side.

    .venv/bin/python benchmarks/bench_modes.py PACKING.h5 --nev 100 --ranks 1 2 \\
        --out docs/benchmarks/modes.md

For each rank count, runs ``mpirun -n P granmpi modes COPY --nev K --method M``
on a private copy of the packing, with ``/usr/bin/time`` for the peak memory of
every rank; then, in the same run, ``scipy.sparse.linalg.eigsh`` in
shift-and-invert mode (sigma slightly below zero, k = K + 3 to step over the
three translations) on the same Hessian, built with scipy from the stored
contacts, in a child process measured the same way. Reports wall time, peak
memory and the largest true residual ||H e - lambda e|| of each, and the
largest eigenvalue difference between the two.
"""

import argparse
import datetime
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


from harness import shown  # noqa: E402 (benchmarks/ is the script's folder)


ENV = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
           OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", H5PY_ALWAYS_USE_MPI="1")

SCIPY_CHILD = r"""
import sys, time, json
import numpy as np, h5py, scipy.sparse as sp
from scipy.sparse.linalg import eigsh
path, nev = sys.argv[1], int(sys.argv[2])
with h5py.File(path, "r") as f:
    x, box, c = f["packing/positions"][...], f["packing/box"][...], f["packing/contacts"][...]
    k = float(f["packing"].attrs["spring_constant"])
t0 = time.perf_counter()
d = x[c[:, 0]] - x[c[:, 1]]
d -= box * np.rint(d / box)
n = d / np.linalg.norm(d, axis=1)[:, None]
blocks = -k * n[:, :, None] * n[:, None, :]
N = len(x)
a3 = np.arange(3)
rows, cols, vals = [], [], []
for p, q, s in ((0, 1, 1.0), (1, 0, 1.0), (0, 0, -1.0), (1, 1, -1.0)):
    r_idx = 3 * c[:, p, None, None] + a3[None, :, None]
    c_idx = 3 * c[:, q, None, None] + a3[None, None, :]
    r_idx, c_idx = np.broadcast_arrays(r_idx, c_idx)
    rows.append(r_idx.ravel()); cols.append(c_idx.ravel()); vals.append((s * blocks).ravel())
H = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                  shape=(3 * N, 3 * N))
t1 = time.perf_counter()
sigma = -1e-6 * abs(H.diagonal()).max()
w, v = eigsh(H, k=nev + 3, sigma=sigma, which="LM", tol=1e-10)
order = np.argsort(w)
w, v = w[order][3:], v[:, order][:, 3:]
res = np.linalg.norm(H @ v - v * w, axis=0)
t2 = time.perf_counter()
print(json.dumps(dict(assembly=t1 - t0, solve=t2 - t1, eigenvalues=w.tolist(), residual=float(res.max()))))
"""


def peak_mib(rss_file):
    if not os.path.exists(rss_file):
        return float("nan")
    vals = [int(line.split()[1]) for line in open(rss_file) if line.startswith("MAXRSS")]
    return max(vals) / 1024.0 if vals else float("nan")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("packing")
    ap.add_argument("--nev", type=int, default=100)
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--method", default="sinvert")
    ap.add_argument("--skip-scipy", action="store_true")
    ap.add_argument("--scipy-timeout-factor", type=float, default=None,
                    help="stop scipy after this many times granmpi's wall time on the most ranks; "
                         "a stopped run shows a speed-up of at least this factor there")
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "benchmarks", "modes.md"))
    args = ap.parse_args()
    import h5py

    with h5py.File(args.packing, "r") as f:
        n = f["packing/positions"].shape[0]
    work = tempfile.mkdtemp(prefix="granmpi-bench-modes-")
    rows, granmpi_values = [], {}
    py = os.path.join(ROOT, ".venv", "bin", "python")
    for p in args.ranks:
        copy = os.path.join(work, f"p{p}.h5")
        shutil.copyfile(args.packing, copy)
        rss = os.path.join(work, f"g{p}.rss")
        cmd = ["mpirun", "--oversubscribe", "-n", str(p), "/usr/bin/time", "-a", "-o", rss,
               "-f", "MAXRSS %M", py, "-m", "granmpi", "modes", copy, "--nev", str(args.nev),
               "--method", args.method, "--no-elastic", "--force"]
        print("[bench_modes]", " ".join(cmd), flush=True)
        start = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, env=ENV)
        wall = time.perf_counter() - start
        if proc.returncode != 0:
            rows.append((f"granmpi {args.method}", p, "failed", wall, peak_mib(rss), float("nan")))
            print(proc.stderr[-2000:], file=sys.stderr)
            continue
        with h5py.File(copy, "r") as f:
            granmpi_values[p] = f["modes/eigenvalues"][...]
            res = float(f["modes/residuals"][...].max())
        rows.append((f"granmpi {args.method}", p, "ok", wall, peak_mib(rss), res))
        print(f"[bench_modes]   -> {wall:.1f} s, residual {res:.2e}", flush=True)
    scipy_values, scipy_stopped = None, None
    if not args.skip_scipy:
        rss = os.path.join(work, "scipy.rss")
        child = os.path.join(work, "scipy_child.py")
        with open(child, "w") as f:
            f.write(SCIPY_CHILD)
        cmd = ["/usr/bin/time", "-a", "-o", rss, "-f", "MAXRSS %M", py, child, args.packing,
               str(args.nev)]
        timeout = None
        # the reference is granmpi on the most ranks, the run the goal is about
        widest = max((r for r in rows if r[2] == "ok"), key=lambda r: r[1], default=None)
        if args.scipy_timeout_factor and widest:
            timeout = args.scipy_timeout_factor * widest[3]
        print("[bench_modes]", " ".join(cmd), f"(timeout {timeout:.0f} s)" if timeout else "", flush=True)
        start = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
        try:
            stdout, stderr = proc.communicate(timeout=timeout)
            stopped = False
        except subprocess.TimeoutExpired:
            # kill the child of /usr/bin/time, so that time still reports its peak memory
            subprocess.run(["pkill", "-KILL", "-P", str(proc.pid)])
            stdout, stderr = proc.communicate()
            stopped = True
        wall = time.perf_counter() - start
        name = "scipy eigsh shift-invert (SuperLU)"
        if stopped:
            rows.append((name, 1, f"stopped unfinished at {wall:.0f} s", wall, peak_mib(rss), float("nan")))
            scipy_stopped = wall
            print(f"[bench_modes]   -> stopped after {wall:.1f} s", flush=True)
        elif proc.returncode == 0:
            import json

            out = json.loads(stdout.strip().splitlines()[-1])
            scipy_values = np.array(out["eigenvalues"])
            rows.append((name, 1, "ok", wall, peak_mib(rss), out["residual"]))
            print(f"[bench_modes]   -> {wall:.1f} s", flush=True)
        else:
            rows.append((name, 1, "failed", wall, peak_mib(rss), float("nan")))
            print(stderr[-2000:], file=sys.stderr)
    base = next((r[3] for r in rows if r[0].startswith("scipy") and r[2] == "ok"), None)
    lines = [
        "# Eigenmode benchmark: granmpi (SLEPc) against scipy",
        "",
        "Reproduce with:",
        "",
        "```sh",
        shlex.join([".venv/bin/python", "benchmarks/bench_modes.py"]
                   + [shown(a) for a in sys.argv[1:]]),
        "```",
        "",
        f"- date: {datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')}",
        f"- `nproc`: {os.cpu_count()}; N = {n} (3N = {3 * n}); K = {args.nev} lowest non-zero modes",
        "- wall time: the whole command (start-up, reading, assembly, solve, residuals, output)",
        "- all runs one after the other in this one run of the script; OMP_NUM_THREADS=1",
        "",
        "| solver | ranks | status | wall time [s] | peak RSS per rank [MiB] | largest residual | speed-up over scipy |",
        "|---|---:|---|---:|---:|---:|---:|",
    ]
    if scipy_stopped:
        lines[-2:-2] = [f"scipy was stopped unfinished after {scipy_stopped:.0f} s "
                        f"({args.scipy_timeout_factor:g} times granmpi's wall time on the most ranks): "
                        "its speed-up column is a lower bound.", ""]
    for name, p, status, wall, mem, res in rows:
        speed = f"{base / wall:.2f}" if base and status == "ok" else "—"
        if scipy_stopped and status == "ok" and name.startswith("granmpi"):
            speed = f">= {scipy_stopped / wall:.2f}"
        lines.append(f"| {name} | {p} | {status} | {wall:.2f} | {mem:.0f} | {res:.2e} | {speed} |")
    if scipy_values is not None:
        for p, vals in granmpi_values.items():
            diff = np.abs(vals / scipy_values[: len(vals)] - 1).max()
            lines.append("")
            lines.append(f"Largest relative eigenvalue difference, granmpi on {p} ranks vs scipy: {diff:.2e}")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    shutil.rmtree(work, ignore_errors=True)
    return 1 if any(r[2] not in ("ok",) and not r[2].startswith("stopped") for r in rows) else 0


if __name__ == "__main__":
    raise SystemExit(main())

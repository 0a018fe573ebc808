#!/usr/bin/env python3
"""One step of the full equation of motion: granmpi against LAMMPS, side by side.

    .venv/bin/python benchmarks/bench_nonlinear_lammps.py P.h5 --ranks 1 2 --rounds 3 \\
        --json docs/benchmarks/nonlinear-lammps.jsonl

For each round and each rank count, runs back to back on the same packing
(monodisperse harmonic spheres, diameter sigma = 1, k = 1, m = 1):

- ``benchmarks/bench_nonlinear.py`` under ``mpirun -n P``: medians per step of
  granmpi's linear and nonlinear DPD-VV steps (normal and Stokes models, the
  paper's eta = 0.158, B = 1e-4, dt = 0.005, pair-list skin 0.2 sigma);
- ``lmp`` under ``mpirun -n P``, two systems read from the same positions:
  ``table``: NVE (``fix nve``, no thermostat) with the harmonic pair
  E = (1 - r)^2 / 2 tabulated (this LAMMPS, 29 Sep 2021, predates
  ``pair_style harmonic/cut``), the comparison; and ``gran/hooke``:
  eq. 1's normal model without noise (``pair_style gran/hooke 1 0 2*eta 0 0 0``,
  ``fix nve/sphere``; LAMMPS damps with m_eff gamma_n, m_eff = m / 2), the
  same contact force and normal dashpot granmpi's nonlinear normal step
  computes. Both with ``neighbor 0.2 bin`` (granmpi's skin), checking every
  step, velocities drawn at T = B / eta (the Stokes steady state), timestep
  0.005; the time per step is LAMMPS's "Loop time" of a measured ``run``
  after a warm-up run, divided by its steps.

Prints the ratios per rank count (medians over the rounds): the same systems,
granmpi's noiseless NVE step / LAMMPS table NVE and granmpi's noiseless normal
step / LAMMPS gran/hooke, and granmpi's full nonlinear normal step (with the
noise draw) / both and appends one JSON line per (round, ranks) to ``--json``.
``--smoke``: one round on one rank, a few steps each (needs ``lmp``).
"""

import json
import math
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

import harness  # benchmarks/ is the script's folder
from harness import child_env

HERE = Path(__file__).resolve().parent
B, ETA, DT = 1e-4, 0.158, 0.005


def write_data(path, pos, box, sphere):
    """A LAMMPS data file of the packing (atomic, or sphere with diameter 1 and m = 1)."""
    n = len(pos)
    pos = np.mod(pos, box)
    lines = [f"granmpi packing, N = {n}", "", f"{n} atoms", "1 atom types", ""]
    lines += [f"0 {box[d]!r} {'xyz'[d]}lo {'xyz'[d]}hi" for d in range(3)]
    lines += ["", "Atoms # " + ("sphere" if sphere else "atomic"), ""]
    rho = 6.0 / math.pi  # mass 1 for diameter 1
    if sphere:
        lines += [f"{i + 1} 1 1.0 {rho!r} {x!r} {y!r} {z!r}" for i, (x, y, z) in enumerate(pos)]
    else:
        lines += [f"{i + 1} 1 {x!r} {y!r} {z!r}" for i, (x, y, z) in enumerate(pos)]
    if not sphere:
        lines += ["", "Masses", "", "1 1.0"]
    path.write_text("\n".join(lines) + "\n")


def write_table(path, npoints=2000, rlo=0.5):
    lines = ["# E(r) = (1 - r)^2 / 2, F = 1 - r on [rlo, 1]", "", "HARM",
             f"N {npoints} R {rlo!r} 1.0", ""]
    for i in range(npoints):
        r = rlo + (1.0 - rlo) * i / (npoints - 1)
        lines.append(f"{i + 1} {r!r} {0.5 * (1 - r) ** 2!r} {1 - r!r}")
    path.write_text("\n".join(lines) + "\n")


def lammps_input(kind, steps, warm, seed):
    temp = B / ETA
    if kind == "table":
        head = """atom_style atomic
read_data packing_atomic.data
pair_style table linear 2000
pair_coeff 1 1 harm.table HARM 1.0
fix integ all nve
"""
    else:
        head = f"""atom_style sphere
read_data packing_sphere.data
pair_style gran/hooke 1.0 0.0 {2 * ETA!r} 0.0 0.0 0
pair_coeff * *
comm_modify vel yes
fix integ all nve/sphere
"""
    return f"""units lj
dimension 3
boundary p p p
{head}neighbor 0.2 bin
neigh_modify every 1 delay 0 check yes
velocity all create {temp!r} {seed} dist gaussian mom yes
timestep {DT!r}
thermo {max(steps, warm)}
run {warm}
run {steps}
"""


def run_lammps(args, work, kind, p):
    inp = work / f"in.{kind}"
    inp.write_text(lammps_input(kind, args.lammps_steps, args.lammps_warm, args.seed))
    cmd = harness.mpirun(p) + [args.lmp, "-nocite", "-in", inp.name,
           "-log", "none", "-screen", f"log.{kind}"]
    subprocess.run(cmd, cwd=work, env=child_env(), check=True, stdout=subprocess.DEVNULL)
    text = (work / f"log.{kind}").read_text()
    loops = re.findall(r"Loop time of ([-+.\deE]+) on (\d+) procs for (\d+) steps", text)
    t, _, steps = loops[-1]
    builds = re.findall(r"Neighbor list builds = (\d+)", text)
    return float(t) / int(steps), int(builds[-1]) if builds else None


def run_granmpi(args, work, p):
    out = work / "granmpi.jsonl"
    out.unlink(missing_ok=True)
    cmd = harness.mpirun(p) + [sys.executable, str(HERE / "bench_nonlinear.py"), args.packing,
                               "--rounds", str(args.reps), "--batch", str(args.batch),
                               "--json", str(out)]
    subprocess.run(cmd, env=child_env(), check=True, stdout=subprocess.DEVNULL)
    return json.loads(out.read_text().splitlines()[-1])


def main():
    ap = harness.parser(__doc__.splitlines()[0], rounds=3)
    ap.add_argument("packing")
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--reps", type=int, default=7, help="bench_nonlinear.py's rounds")
    ap.add_argument("--batch", type=int, default=20)
    ap.add_argument("--lammps-steps", type=int, default=400)
    ap.add_argument("--lammps-warm", type=int, default=50)
    ap.add_argument("--seed", type=int, default=4928)
    ap.add_argument("--lmp", default=shutil.which("lmp") or "lmp")
    ap.add_argument("--json", help="append the records (JSON lines) to this file")
    args = ap.parse_args()
    if args.smoke:
        args.ranks, args.rounds, args.reps, args.batch = [1], 1, 1, 2
        args.lammps_steps, args.lammps_warm = 10, 5
    if not shutil.which(args.lmp):
        sys.exit(f"error: LAMMPS executable {args.lmp!r} not found (apt-get install lammps)")
    with h5py.File(args.packing, "r") as f:
        pos, box = f["packing/positions"][...], f["packing/box"][...]
        diameter = float(f["packing"].attrs.get("diameter", 1.0))
    if abs(diameter - 1.0) > 1e-12:
        sys.exit("error: this benchmark writes LAMMPS input for diameter 1 only")
    version = subprocess.run([args.lmp, "-h"], capture_output=True, text=True).stdout
    version = next((line.strip() for line in version.splitlines()
                    if "LAMMPS" in line or "Sep" in line), "")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        write_data(work / "packing_atomic.data", pos, box, sphere=False)
        write_data(work / "packing_sphere.data", pos, box, sphere=True)
        write_table(work / "harm.table")
        for rnd in range(args.rounds):
            for p in args.ranks:
                g = run_granmpi(args, work, p)
                lt, lt_builds = run_lammps(args, work, "table", p)
                lh, lh_builds = run_lammps(args, work, "hooke", p)
                rec = dict(N=len(pos), ranks=p, round=rnd, granmpi=g["seconds"],
                           lammps_table=lt, lammps_gran_hooke=lh,
                           lammps_builds=dict(table=lt_builds, hooke=lh_builds),
                           lammps_steps=args.lammps_steps, lammps=version,
                           ratio_nonlinear_normal_vs_table=g["seconds"]["nonlinear_normal"] / lt,
                           ratio_nonlinear_normal_vs_hooke=g["seconds"]["nonlinear_normal"] / lh,
                           ratio_nve_vs_table=g["seconds"]["nonlinear_nve"] / lt,
                           ratio_noiseless_normal_vs_hooke=(
                               g["seconds"]["nonlinear_normal_noiseless"] / lh),
                           ratio_nonlinear_vs_linear_normal=g["ratio_normal"],
                           loadavg=harness.loadavg()[0], date=time.strftime("%Y-%m-%d %H:%M"),
                           revision=harness.revision())
                rows.append(rec)
                print(f"round {rnd} P={p}: granmpi linear normal "
                      f"{1e3 * g['seconds']['linear_normal']:.2f} ms, nonlinear normal "
                      f"{1e3 * g['seconds']['nonlinear_normal']:.2f} ms, nonlinear stokes "
                      f"{1e3 * g['seconds']['nonlinear_stokes']:.2f} ms, NVE "
                      f"{1e3 * g['seconds']['nonlinear_nve']:.2f} ms, noiseless normal "
                      f"{1e3 * g['seconds']['nonlinear_normal_noiseless']:.2f} ms; LAMMPS table "
                      f"{1e3 * lt:.2f} ms, gran/hooke {1e3 * lh:.2f} ms; load "
                      f"{rec['loadavg']:.2f}", flush=True)
                harness.append_record(args.json, rec)
    for p in args.ranks:
        sel = [r for r in rows if r["ranks"] == p]
        med = lambda k: float(np.median([r[k] for r in sel]))  # noqa: E731
        print(f"P={p}: median over {len(sel)} rounds: the same systems: granmpi NVE / LAMMPS "
              f"table NVE {med('ratio_nve_vs_table'):.2f}, granmpi noiseless normal / LAMMPS "
              f"gran/hooke {med('ratio_noiseless_normal_vs_hooke'):.2f}")
        print(f"P={p}: median over {len(sel)} rounds: nonlinear normal / LAMMPS table "
              f"{med('ratio_nonlinear_normal_vs_table'):.2f}, / LAMMPS gran/hooke "
              f"{med('ratio_nonlinear_normal_vs_hooke'):.2f}; nonlinear / linear normal "
              f"{med('ratio_nonlinear_vs_linear_normal'):.2f}")


if __name__ == "__main__":
    main()

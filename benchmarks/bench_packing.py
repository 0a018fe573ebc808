#!/usr/bin/env python3
"""Packing benchmark: granmpi against LAMMPS, side by side in one run.

For every system size N and MPI rank count P this script

1. runs ``mpirun -n P python -m granmpi pack ...`` (jammed packing of
   frictionless harmonic spheres, FIRE down to ``--ftol``) and reads the
   result attributes of ``/packing`` from the HDF5 output;
2. runs LAMMPS (``lmp``) on the same problem: N spheres of diameter 1 placed
   at random in a periodic cube of side L = (N*pi/(6*phi))**(1/3), harmonic
   repulsion E(r) = (1-r)**2/2 for r < 1 (tabulated), minimised with FIRE
   until the largest per-atom force is below ``--ftol``;
3. writes a markdown table (``--out``) and prints it.

Wall times are measured with ``time.perf_counter`` around the whole
``mpirun`` command (start-up and I/O included) and peak memory per rank with
GNU ``/usr/bin/time`` wrapped around each rank.  The two codes start from
different random configurations (their random number generators differ), so
only statistical quantities (energy per particle, pressure) are comparable,
not individual packings.

Example (from the repository root)::

    .venv/bin/python benchmarks/bench_packing.py --sizes 8000 64000 --ranks 1 2

``--json FILE`` also appends the rows as one JSON line. ``--smoke``: N = 64 on
one rank to a force of 1e-10 (LAMMPS only if ``lmp`` is found), a tiny run
that only checks the script.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import math
import os
import platform
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import harness  # benchmarks/ is the script's folder
from harness import GNU_TIME, child_env

REPO = Path(harness.ROOT)
DEFAULT_PYTHON = REPO / ".venv" / "bin" / "python"
DEFAULT_OUT = REPO / "docs" / "benchmarks" / "packing.md"
# granmpi's FIRE starts at dt = 0.05 sqrt(m/k) and caps dt at 10x that;
# LAMMPS's FIRE caps dt at tmax = 10x its timestep, so this timestep makes
# the two FIRE schedules match (LAMMPS's own lj default would be 0.005)
GRANMPI_FIRE_DT = 0.05
TABLE_FILE = "harmonic.table"
TABLE_KEYWORD = "HARMONIC"
STDERR_TAIL_LINES = 15


# --------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------


def log(msg: str) -> None:
    print(f"[bench_packing] {msg}", file=sys.stderr, flush=True)


def box_side(n: int, phi: float) -> float:
    """Side of the cube holding n spheres of diameter 1 at packing fraction phi."""
    return (n * math.pi / (6.0 * phi)) ** (1.0 / 3.0)


def shown(path) -> str:
    """A path as the results file shows it: repository-relative, WORK for the
    work directory, a bare command name for an executable found on PATH, so
    that no machine's absolute paths are written."""
    text = str(path)
    work = SHOWN.get("workdir")
    if work and (text == work or text.startswith(work + os.sep)):
        return "WORK" + text[len(work):]
    if not os.path.isabs(text):
        return text
    absolute = os.path.abspath(text)  # not resolved: .venv/bin/python is a link
    if absolute.startswith(str(REPO) + os.sep):
        return os.path.relpath(absolute, REPO)
    name = os.path.basename(text)
    found = shutil.which(name)
    if found and os.path.realpath(found) == os.path.realpath(text):
        return name
    if Path(text).resolve() == Path(sys.executable).resolve():
        return "python"
    return text


def shown_command(cmd: list[str]) -> str:
    """shlex.join of cmd with every argument through shown()."""
    return shlex.join(shown(a) if os.path.isabs(a) else a for a in cmd)


# the work directory, once chosen (for shown())
SHOWN: dict = {}


def mpirun_prefix(args, nranks: int, rss_file: Path | None) -> list[str]:
    """mpirun -n P, with /usr/bin/time around every rank when rss_file is given."""
    return harness.mpirun(nranks, args.mpirun) + harness.time_prefix(rss_file)


def run_timed(cmd: list[str], cwd: Path, stdout_path: Path,
              stderr_path: Path, timeout: float | None) -> dict:
    """Run cmd (output to the two files): rc, wall time [s], timed out, load before / after."""
    with open(stdout_path, "w") as out, open(stderr_path, "w") as err:
        res = harness.run(cmd, timeout=timeout, stdout=out, stderr=err, cwd=cwd)
    if res["rc"] is None and not res["timed_out"]:  # could not start
        stderr_path.write_text(res["stderr"] + "\n")
    res["load"] = " / ".join(f"{x[0]:.2f}" for x in res["load"])
    return res


def read_rss_mib(rss_file: Path) -> tuple[float | None, int]:
    """Largest 'MAXRSS <kB>' value in rss_file, in MiB, and the line count."""
    mib = harness.peak_mib(rss_file)
    return (None, 0) if math.isnan(mib) else (mib, harness.rss_lines(rss_file))


def tail(path: Path, n: int = STDERR_TAIL_LINES) -> str:
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return "\n".join(lines[-n:])


def first_line_of(cmd: list[str]) -> str:
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=60,
                             env=child_env(), stdin=subprocess.DEVNULL)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    for line in (res.stdout + res.stderr).splitlines():
        if line.strip():
            return line.strip()
    return "unknown"


# --------------------------------------------------------------------------
# granmpi
# --------------------------------------------------------------------------


def granmpi_command(args, n: int, p: int, h5: Path, rss_file: Path | None):
    return mpirun_prefix(args, p, rss_file) + [
        args.python, "-m", "granmpi", "pack", "-n", str(n),
        "--phi", repr(args.phi), "--seed", str(args.seed),
        "--ftol", repr(args.ftol), "-o", str(h5), "--force"]


def read_granmpi_h5(h5: Path) -> dict:
    os.environ.setdefault("H5PY_ALWAYS_USE_MPI", "1")
    import h5py  # noqa: E402  (imported late on purpose)

    def num(value):
        if value is None:
            return None
        try:
            return value.item()  # numpy scalar -> python
        except AttributeError:
            return value

    with h5py.File(h5, "r") as f:
        attrs = f["packing"].attrs
        return {key: num(attrs.get(key)) for key in (
            "max_force", "z", "n_rattlers", "energy_per_particle", "pressure",
            "minimization_iterations")}


def run_granmpi(args, workdir: Path, n: int, p: int) -> dict:
    tag = f"g_{n}_{p}"
    h5 = workdir / f"{tag}.h5"
    rss_file = workdir / f"{tag}.rss" if args.rss else None
    for path in (h5, rss_file):
        if path is not None and path.exists():
            path.unlink()
    cmd = granmpi_command(args, n, p, h5, rss_file)
    stderr_path = workdir / f"{tag}.stderr"
    log(f"granmpi N={n} P={p}: {shlex.join(cmd)}")
    res = run_timed(cmd, REPO, workdir / f"{tag}.stdout", stderr_path,
                    args.timeout)
    row = {"code": "granmpi", "n": n, "p": p,
           "cmd": shown_command(cmd),
           "wall": res["wall"], "load": res["load"], "status": "ok",
           "detail": ""}
    row["rss_mib"], row["rss_ranks"] = (read_rss_mib(rss_file)
                                        if rss_file else (None, 0))
    if res["timed_out"]:
        row.update(status="failed", detail=f"timed out after {args.timeout} s\n"
                   + tail(stderr_path))
        return row
    if res["rc"] != 0:
        row.update(status="failed",
                   detail=f"exit status {res['rc']}\n" + tail(stderr_path))
        return row
    try:
        row.update(read_granmpi_h5(h5))
    except Exception as exc:  # noqa: BLE001 - any failure is reported
        row.update(status="failed",
                   detail=f"cannot read {h5}: {type(exc).__name__}: {exc}\n"
                   + tail(stderr_path))
        return row
    row["iterations"] = row.pop("minimization_iterations", None)
    mf = row.get("max_force")
    if mf is not None and not mf < args.ftol:
        row["status"] = f"max_force {mf:.3g} >= ftol"
    return row


# --------------------------------------------------------------------------
# LAMMPS
# --------------------------------------------------------------------------


def write_lammps_table(workdir: Path, rlo: float, npoints: int) -> Path:
    """Table of E(r) = (1-r)^2/2, F(r) = -dE/dr = 1-r on [rlo, 1]."""
    path = workdir / TABLE_FILE
    lines = [
        "# harmonic repulsion E(r) = 0.5*(1-r)^2, F(r) = 1-r, r in [rlo, 1]",
        "# written by benchmarks/bench_packing.py",
        "",
        TABLE_KEYWORD,
        f"N {npoints} R {rlo!r} 1.0",
        "",
    ]
    for i in range(npoints):
        r = rlo + (1.0 - rlo) * i / (npoints - 1)
        lines.append(f"{i + 1} {r!r} {0.5 * (1.0 - r) ** 2!r} {1.0 - r!r}")
    path.write_text("\n".join(lines) + "\n")
    return path


def lammps_input(args, n: int) -> str:
    side = box_side(n, args.phi)
    timestep = ("" if args.lammps_timestep is None
                else f"timestep {args.lammps_timestep!r}\n")
    return f"""\
# packing benchmark: N={n} harmonic spheres (diameter 1) at phi={args.phi!r}
units lj
atom_style atomic
dimension 3
boundary p p p
region box block 0 {side!r} 0 {side!r} 0 {side!r}
create_box 1 box
create_atoms 1 random {n} {args.seed} NULL
mass 1 1.0
pair_style table linear {args.table_points}
pair_coeff 1 1 {TABLE_FILE} {TABLE_KEYWORD} 1.0
neighbor 0.3 bin
neigh_modify every 1 delay 0 check yes
{timestep}min_style fire
min_modify norm max integrator eulerimplicit
# largest per-atom force magnitude (what "norm max" tests) and virial pressure
variable fmag atom sqrt(fx*fx+fy*fy+fz*fz)
compute fmaxatom all reduce max v_fmag
compute pvirial all pressure NULL virial
thermo_style custom step pe fnorm fmax c_fmaxatom c_pvirial
thermo_modify norm yes format float %.16g
thermo {args.lammps_thermo}
minimize 0.0 {args.ftol!r} {args.lammps_maxiter} {args.lammps_maxeval}
"""


_FLOAT = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


def parse_lammps_log(text: str) -> dict:
    out: dict = {}
    m = re.search(rf"Loop time of ({_FLOAT}) on (\d+) procs for (\d+) steps",
                  text)
    if m:
        out["loop_time"] = float(m.group(1))
        out["steps"] = int(m.group(3))
    m = re.search(r"Stopping criterion = (.+)", text)
    if m:
        out["criterion"] = m.group(1).strip()
    m = re.search(r"Iterations, force evaluations = (\d+) (\d+)", text)
    if m:
        out["iterations"] = int(m.group(1))
        out["force_evals"] = int(m.group(2))
    m = re.search(rf"Force max component initial, final = ({_FLOAT}) ({_FLOAT})",
                  text)
    if m:
        out["fmax_component"] = float(m.group(2))
    m = re.search(rf"Energy initial, next-to-last, final =\s*\n\s*({_FLOAT})\s+"
                  rf"({_FLOAT})\s+({_FLOAT})", text)
    if m:
        out["energy_per_particle"] = float(m.group(3))
    m = re.search(r"Total wall time: (\d+):(\d+):(\d+)", text)
    if m:
        h, mi, s = (int(g) for g in m.groups())
        out["lammps_total_wall"] = 3600 * h + 60 * mi + s
    m = re.search(r"^ERROR.*$", text, re.M)
    if m:
        out["error"] = m.group(0)
    # last thermo row of the minimisation: the line before "Loop time"
    header, last = None, None
    for line in text.splitlines():
        words = line.split()
        if words[:1] == ["Step"]:
            header, last = words, None
        elif header and len(words) == len(header):
            try:
                last = [float(w) for w in words]
            except ValueError:
                pass
        elif line.startswith("Loop time"):
            if header and last:
                thermo = dict(zip(header, last))
                # thermo is printed with 16 digits: prefer it to the stats
                if "PotEng" in thermo:
                    out["energy_per_particle"] = thermo["PotEng"]
                out["max_force"] = thermo.get("c_fmaxatom")
                out["pressure"] = thermo.get("c_pvirial")
                out.setdefault("fmax_component", thermo.get("Fmax"))
            header = None
    return out


def run_lammps(args, workdir: Path, n: int, p: int) -> dict:
    tag = f"l_{n}_{p}"
    inp = workdir / f"in.pack_{n}"
    inp.write_text(lammps_input(args, n))
    logfile = workdir / f"{tag}.log"
    rss_file = workdir / f"{tag}.rss" if args.rss else None
    for path in (logfile, rss_file):
        if path is not None and path.exists():
            path.unlink()
    cmd = mpirun_prefix(args, p, rss_file) + [
        args.lmp, "-nocite", "-in", inp.name, "-log", logfile.name]
    stdout_path = workdir / f"{tag}.stdout"
    stderr_path = workdir / f"{tag}.stderr"
    log(f"LAMMPS  N={n} P={p}: (cd {workdir} && {shlex.join(cmd)})")
    res = run_timed(cmd, workdir, stdout_path, stderr_path, args.timeout)
    row = {"code": "LAMMPS", "n": n, "p": p,
           "cmd": f"cd WORK && {shown_command(cmd)}",
           "wall": res["wall"], "load": res["load"], "status": "ok",
           "detail": ""}
    row["rss_mib"], row["rss_ranks"] = (read_rss_mib(rss_file)
                                        if rss_file else (None, 0))
    try:
        text = logfile.read_text(errors="replace")
    except OSError:
        text = stdout_path.read_text(errors="replace") if stdout_path.exists() else ""
    parsed = parse_lammps_log(text)
    row.update(parsed)
    if res["timed_out"]:
        row.update(status="failed", detail=f"timed out after {args.timeout} s\n"
                   + tail(stdout_path) + "\n" + tail(stderr_path))
    elif res["rc"] != 0 or "error" in parsed or "criterion" not in parsed:
        row.update(status="failed",
                   detail=f"exit status {res['rc']}; {parsed.get('error', '')}\n"
                   + tail(stdout_path) + "\n" + tail(stderr_path))
    elif parsed["criterion"] != "force tolerance":
        # stopped before the tolerance: max iterations, linesearch, ...
        row["status"] = f"stopped: {parsed['criterion']}"
    return row


# --------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------


def fmt(value, spec: str) -> str:
    if value is None:
        return "—"
    if isinstance(value, str):
        return value
    try:
        return format(value, spec)
    except (TypeError, ValueError):  # e.g. a float where "d" was expected
        return str(value)


def markdown_table(rows: list[dict]) -> str:
    lammps_wall = {(r["n"], r["p"]): r["wall"] for r in rows
                   if r["code"] == "LAMMPS" and r["status"] == "ok"}
    head = ["code", "N", "P", "status", "wall time [s]",
            "LAMMPS loop time [s]", "iterations", "final max force",
            "peak RSS per rank [MiB]", "energy per particle",
            "pressure", "z", "rattlers", "time granmpi / LAMMPS"]
    lines = ["| " + " | ".join(head) + " |",
             "|" + "|".join(["---"] * 3 + [":---"] + ["---:"] * 10) + "|"]
    for r in rows:
        failed = r["status"] == "failed"
        ratio = None
        if r["code"] == "granmpi" and not failed and r.get("wall"):
            ref = lammps_wall.get((r["n"], r["p"]))
            if ref:
                ratio = r["wall"] / ref
        cells = [
            r["code"], str(r["n"]), str(r["p"]), r["status"],
            fmt(r.get("wall"), ".2f"),
            fmt(r.get("loop_time"), ".2f"),
            fmt(r.get("iterations"), "d") if not failed else "—",
            fmt(r.get("max_force"), ".3g") if not failed else "—",
            fmt(r.get("rss_mib"), ".1f") if not failed else "—",
            fmt(r.get("energy_per_particle"), ".10g") if not failed else "—",
            fmt(r.get("pressure"), ".6g") if not failed else "—",
            fmt(r.get("z"), ".4f") if not failed else "—",
            fmt(r.get("n_rattlers"), "d") if not failed else "—",
            fmt(ratio, ".2f"),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def reproduce_command(args) -> str:
    try:
        out = Path(args.out).resolve().relative_to(REPO)
    except ValueError:
        out = Path(args.out).name
    parts = [shown(args.python), "benchmarks/bench_packing.py",
             "--sizes", *map(str, args.sizes),
             "--ranks", *map(str, args.ranks),
             "--phi", repr(args.phi), "--seed", str(args.seed),
             "--ftol", repr(args.ftol), "--out", str(out)]
    if args.skip_lammps:
        parts.append("--skip-lammps")
    if args.skip_granmpi:
        parts.append("--skip-granmpi")
    parts += ["--lammps-timestep", "none" if args.lammps_timestep is None
              else repr(args.lammps_timestep)]
    defaults = build_parser().parse_args([])
    for opt in ("table_points", "table_rlo", "lammps_maxiter",
                "lammps_maxeval", "lammps_thermo", "timeout"):
        if getattr(args, opt) != getattr(defaults, opt):
            parts += ["--" + opt.replace("_", "-"), str(getattr(args, opt))]
    if not args.rss:
        parts.append("--no-rss")
    return shlex.join(parts)


def markdown_report(args, rows, meta) -> str:
    md = ["# Packing benchmark: granmpi vs LAMMPS", ""]
    md += ["Reproduce with:", "", "```sh", reproduce_command(args), "```", ""]
    md += [f"- date: {meta['date']}",
           f"- `nproc --all`: {meta['nproc']} ({meta['cpu']})",
           f"- host: {meta['host']}, {meta['os']}",
           f"- LAMMPS: `{shown(args.lmp)}`, {meta['lammps_version']}",
           f"- MPI: {meta['mpi_version']}",
           f"- Python for granmpi: `{shown(args.python)}`",
           f"- problem: N harmonic spheres of diameter 1, phi = {args.phi}, "
           f"periodic cube, seed {args.seed}, "
           f"force tolerance {args.ftol:g}",
           "- all processes ran with OMP_NUM_THREADS=1 (and BLAS threads 1); "
           "`mpirun --oversubscribe -n P`, also for P = 1",
           ""]
    md += ["Ratios were measured side by side in one run of this script: for "
           "each N and P, granmpi and then LAMMPS ran back to back on the same "
           "machine. The ratio is granmpi wall time / LAMMPS wall time at the "
           "same N and P.", ""]
    md += [markdown_table(rows), ""]
    md += ["Columns:", "",
           "- *wall time*: `time.perf_counter()` around the whole `mpirun` "
           "command (process start-up, set-up and output included).",
           "- *LAMMPS loop time*: LAMMPS's own \"Loop time\" of the "
           "`minimize` command (minimisation only).",
           "- *iterations*: LAMMPS FIRE iterations; granmpi: the "
           "`minimization_iterations` attribute of `/packing` if present.",
           "- *final max force*: granmpi: attribute `max_force`; LAMMPS: "
           "largest per-atom force magnitude max_i |F_i| at the last step "
           "(the quantity `min_modify norm max` compares with the tolerance; "
           "LAMMPS's largest single force component is listed below).",
           "- *peak RSS per rank*: largest maximum resident set size "
           "(GNU `/usr/bin/time` `%M`) over the ranks.",
           "- *energy per particle*, *pressure*: granmpi: attributes of "
           "`/packing`; LAMMPS: final `pe` (normalised by N) and the virial "
           "pressure `compute pressure NULL virial`.",
           "- *z*, *rattlers*: granmpi only.",
           "- The two codes start from different random configurations, so "
           "energies and pressures agree only statistically.",
           ""]
    lam = [r for r in rows if r["code"] == "LAMMPS"]
    if lam:
        md += ["## LAMMPS details", ""]
        md += ["| N | P | stopping criterion | iterations | force evaluations "
               "| max force component | LAMMPS total wall [s] |",
               "|---:|---:|:---|---:|---:|---:|---:|"]
        for r in lam:
            md.append("| " + " | ".join([
                str(r["n"]), str(r["p"]), r.get("criterion", r["status"]),
                fmt(r.get("iterations"), "d"), fmt(r.get("force_evals"), "d"),
                fmt(r.get("fmax_component"), ".3g"),
                fmt(r.get("lammps_total_wall"), "d")]) + " |")
        md += ["", f"Pair table `{TABLE_FILE}`: keyword `{TABLE_KEYWORD}`, "
               f"{args.table_points} points evenly spaced in r on "
               f"[{args.table_rlo:g}, 1], columns r, E = 0.5*(1-r)^2, "
               "F = 1-r (written by the script into its work directory).",
               "", "LAMMPS input (here for the largest N; for the other sizes "
               "only N and the box side change):", "", "```",
               lammps_input(args, max(args.sizes)).rstrip(), "```", ""]
        if args.lammps_timestep is None:
            md += ["No `timestep` command: LAMMPS's FIRE starts from the lj "
                   "default dt = 0.005 and caps dt at 10 dt = 0.05, ten times "
                   "smaller than granmpi's FIRE (dt_start 0.05, dt_max 0.5), "
                   "so LAMMPS needs many more iterations.", ""]
        else:
            md += [f"`timestep {args.lammps_timestep!r}`: LAMMPS's FIRE starts "
                   f"at dt = {args.lammps_timestep!r} and caps it at 10 dt "
                   "(default `tmax 10`); with 0.05 this is the schedule of "
                   "granmpi's FIRE (dt_start 0.05, dt_max 0.5). The other "
                   "LAMMPS FIRE settings are its defaults: delaystep 20, "
                   "dtgrow 1.1, dtshrink 0.5, alpha0 0.25, alphashrink 0.99, "
                   "tmin 0.02, halfstepback yes, dmax 0.1 (granmpi at the "
                   "time of writing: n_delay 5, alpha_start 0.1, "
                   "dt_min 0.002, no displacement cap).", ""]
    md += ["## Commands", "",
           "1-minute load average before / after each run in brackets (a "
           "load well above P means something else competed for the "
           "CPUs). Work directory: "
           + ("`WORK` (kept)." if meta["workdir_kept"]
              else "a temporary directory, removed after the run."), ""]
    for r in rows:
        md += [f"- {r['code']} N={r['n']} P={r['p']} [load {r['load']}]: "
               f"`{r['cmd']}`"]
    md.append("")
    failed = [r for r in rows if r["status"] == "failed"]
    if failed:
        md += ["## Failures", ""]
        for r in failed:
            md += [f"### {r['code']} N={r['n']} P={r['p']}", "", "```",
                   r["detail"].rstrip() or "(no output)", "```", ""]
    return "\n".join(md)


# --------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------


def _timestep(text: str) -> float | None:
    if text.strip().lower() in ("none", "default", ""):
        return None
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError("timestep must be > 0 or 'none'")
    return value


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        description="Benchmark `granmpi pack` against LAMMPS FIRE "
        "minimisation of the same harmonic-sphere packing, side by side.")
    ap.add_argument("--sizes", type=int, nargs="+", default=[8000, 64000],
                    help="numbers of particles N (default: 8000 64000)")
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2],
                    help="MPI rank counts P (default: 1 2); LAMMPS also "
                    "always runs on 1 rank")
    ap.add_argument("--phi", type=float, default=0.74,
                    help="packing fraction (default: 0.74)")
    ap.add_argument("--seed", type=int, default=1,
                    help="random seed for both codes (default: 1)")
    ap.add_argument("--ftol", type=float, default=1e-13,
                    help="force tolerance (default: 1e-13)")
    ap.add_argument("--skip-lammps", action="store_true",
                    help="run granmpi only")
    ap.add_argument("--skip-granmpi", action="store_true",
                    help="run LAMMPS only")
    ap.add_argument("--out", default=str(DEFAULT_OUT),
                    help="markdown results file (default: "
                    "docs/benchmarks/packing.md in the repository)")
    ap.add_argument("--workdir", default=None,
                    help="directory for inputs, logs and outputs (kept); "
                    "default: a temporary directory, removed at the end "
                    "unless --keep-workdir")
    ap.add_argument("--keep-workdir", action="store_true",
                    help="keep the temporary work directory")
    ap.add_argument("--python", default=str(DEFAULT_PYTHON
                                            if DEFAULT_PYTHON.exists()
                                            else sys.executable),
                    help="Python interpreter that runs granmpi")
    ap.add_argument("--lmp", default=shutil.which("lmp") or "/usr/bin/lmp",
                    help="LAMMPS executable")
    ap.add_argument("--mpirun", default=shutil.which("mpirun") or "mpirun",
                    help="mpirun executable")
    ap.add_argument("--lammps-timestep", type=_timestep,
                    default=GRANMPI_FIRE_DT,
                    help="initial FIRE timestep of LAMMPS (its dtmax is 10x "
                    f"it); default {GRANMPI_FIRE_DT}, granmpi's FIRE dt_start "
                    "(granmpi's dt_max is also 10x); 'none' omits the "
                    "timestep command, i.e. LAMMPS's lj default 0.005")
    ap.add_argument("--lammps-maxiter", type=int, default=1000000,
                    help="LAMMPS minimize maxiter (default: 1000000)")
    ap.add_argument("--lammps-maxeval", type=int, default=10000000,
                    help="LAMMPS minimize maxeval (default: 10000000)")
    ap.add_argument("--lammps-thermo", type=int, default=1000,
                    help="LAMMPS thermo output interval (default: 1000)")
    ap.add_argument("--table-points", type=int, default=20000,
                    help="points of the LAMMPS pair table (default: 20000)")
    ap.add_argument("--table-rlo", type=float, default=1e-3,
                    help="inner radius of the LAMMPS pair table "
                    "(default: 1e-3)")
    ap.add_argument("--timeout", type=float, default=7200.0,
                    help="seconds after which one run is stopped and "
                    "recorded as failed (default: 7200)")
    ap.add_argument("--no-rss", dest="rss", action="store_false",
                    help="do not wrap the ranks in /usr/bin/time")
    ap.add_argument("--json", help="also append the rows as one JSON line to this file")
    harness.add_common(ap)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.smoke:
        args.sizes, args.ranks, args.ftol, args.timeout = [64], [1], 1e-10, 300.0
        args.skip_lammps = args.skip_lammps or not shutil.which(args.lmp)
    if args.skip_lammps and args.skip_granmpi:
        log("nothing to do: both --skip-lammps and --skip-granmpi given")
        return 2
    if min(args.sizes) < 1 or min(args.ranks) < 1:
        log("--sizes and --ranks must be positive")
        return 2
    if args.rss and not os.access(GNU_TIME, os.X_OK):
        log(f"{GNU_TIME} not found: peak memory is not measured")
        args.rss = False

    temporary = args.workdir is None
    workdir = Path(tempfile.mkdtemp(prefix="bench_packing_") if temporary
                   else args.workdir).resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    SHOWN["workdir"] = str(workdir)
    log(f"work directory: {workdir}")

    meta = {
        "workdir": str(workdir),
        "workdir_kept": not temporary or args.keep_workdir,
        "date": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "nproc": harness.nproc(), "cpu": harness.cpu_model(), "host": platform.node(),
        "os": platform.platform(),
        "lammps_version": "not run" if args.skip_lammps
        else first_line_of([args.lmp, "-nocite", "-h"]),
        "mpi_version": first_line_of([args.mpirun, "--version"]),
    }

    granmpi_ranks = [] if args.skip_granmpi else sorted(set(args.ranks))
    lammps_ranks = [] if args.skip_lammps else sorted({1, *args.ranks})
    if not args.skip_lammps:
        write_lammps_table(workdir, args.table_rlo, args.table_points)

    rows: list[dict] = []
    for n in args.sizes:
        for p in sorted(set(granmpi_ranks) | set(lammps_ranks)):
            if p in granmpi_ranks:
                row = run_granmpi(args, workdir, n, p)
                log(f"  -> {row['status']}, wall {fmt(row['wall'], '.2f')} s")
                rows.append(row)
            if p in lammps_ranks:
                row = run_lammps(args, workdir, n, p)
                log(f"  -> {row['status']}, wall {fmt(row['wall'], '.2f')} s, "
                    f"{row.get('iterations')} iterations, "
                    f"max |F_i| {row.get('max_force')}")
                rows.append(row)

    report = markdown_report(args, rows, meta)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(report + "\n")
    print(markdown_table(rows))
    log(f"results written to {out}")
    kept = {k: v for k, v in meta.items() if k != "workdir"}  # no machine's paths
    harness.append_record(args.json, dict(kept, revision=harness.revision(), rows=[
        {k: v for k, v in r.items() if k != "detail"} for r in rows],
        command=reproduce_command(args)))

    if temporary and not args.keep_workdir:
        shutil.rmtree(workdir, ignore_errors=True)
    else:
        log(f"inputs, logs and outputs kept in {workdir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``granmpi run JOB.toml``: one job, one sample, one file.

A job file (TOML, documented in ``docs/jobs.md``; ``granmpi run
--print-defaults`` prints a complete commented one) names the packing (made
or imported), the modes, the physics, the observables and the methods (``md``
and/or ``exact``, each for some damping models). The whole file is parsed
and validated before any work starts: an unknown key (with the nearest known
one suggested), a wrong type, a value out of range or an inconsistent
combination is an InputError naming the key.

Only what the job needs is computed: modes only if an observable or an md
equilibration needs them, eigenvectors only if K_l is observed, the elastic
moduli only if S_v is observed (they give its low-q theory), a damping matrix
only for the tangential model. Stages whose results are already in the file
(with the same parameters) are skipped, so a job re-run with ``--resume``
continues where it stopped: md and exact runs resume from their checkpoints.
"""

import difflib
import json
import math
import os

try:
    import tomllib
except ImportError:  # Python < 3.11: the same parser, from PyPI
    import tomli as tomllib

from .errors import InputError
from .observables import OBSERVABLES

__all__ = ["DEFAULTS", "load_job", "parse_job", "defaults_toml", "run_job", "output_path",
           "render", "estimate_hours", "SCHEDULERS"]

MODELS = ("stokes", "normal", "mixed", "tangential")

# section -> key -> (default, type, check, help). Types: int, float, str, bool, list.
_POS, _NONNEG = (lambda v: v > 0), (lambda v: v >= 0)
DEFAULTS = {
    "job": {
        "output": ("sample_N{n}_s{seed}.h5", str, None,
                   "output file; {n} and {seed} are replaced (one file per sample)"),
        "seed": (0, int, _NONNEG, "sample seed: the packing's and (offset) the noise's"),
    },
    "packing": {
        "n": (2000, int, lambda v: v >= 2, "number of spheres before rattler removal"),
        "phi": (0.74, float, lambda v: 0 < v < 1, "volume fraction"),
        "from": ("", str, None, "import positions from this file instead (xyz, LAMMPS data, npy)"),
        "box": ([], list, None, "box side(s) for a .npy import, sigma"),
        "ftol": (1e-13, float, _POS, "largest residual force, k sigma"),
        "min_contacts": (4, int, _NONNEG, "rattler threshold"),
    },
    "modes": {
        "nev": (30, int, _NONNEG,
                "lowest non-zero modes to compute (when needed); 0: every mode (dense)"),
        "method": ("auto", str, lambda v: v in ("auto", "sinvert", "sinvert-cg", "lobpcg",
                                                "davidson", "dense"), "SLEPc method"),
        "tol": (1e-10, float, lambda v: 0 < v < 1, "relative tolerance"),
    },
    "physics": {
        "B": (1e-4, float, _NONNEG, "noise strength, sigma^2 sqrt(m k^3)"),
        "eta_s": (0.158, float, _NONNEG, "Stokes drag, sqrt(m k)"),
        "eta_n": (0.158, float, _NONNEG, "normal contact damping, sqrt(m k)"),
        "eta_t": (0.158, float, _NONNEG, "tangential contact damping, sqrt(m k)"),
    },
    "observe": {
        "quantities": (list(OBSERVABLES), list, None, "subset of modes, energy, sv, psi"),
        "q_max": (2 * math.pi, float, _POS, "largest |q| of S_v, 1/sigma"),
        "sv_shells": (10, int, _POS, "exact |n|^2 shells"),
        "sv_per_bin": (64, int, _POS, "wave vectors per bin above them"),
    },
    "md": {
        "models": ([], list, None, "damping models to run with DPD-VV (empty: none)"),
        "dt": (0.005, float, _POS, "time step, sqrt(m/k)"),
        "steps": (100_000, int, _POS, "production steps"),
        "equil": (-1, int, lambda v: v >= -1, "equilibration steps; -1: five relaxation times"),
        "sample_every": (10, int, _POS, "steps between samples of K_l and energies"),
        "sv_every": (500, int, _POS, "steps between S_v samples"),
        "psi_every": (500, int, _POS, "steps between Psi samples"),
        "snapshot_every": (0, int, _NONNEG, "steps between velocity snapshots (0: none)"),
        "dynamics": (["linear"], list,
                     lambda v: len(v) > 0 and len(set(v)) == len(v)
                     and all(x in ("linear", "nonlinear") for x in v),
                     "linear and/or nonlinear (eq. 1, results in /results/<model>/nonlinear)"),
        "hessian_model": ("unstressed", str, lambda v: v in ("unstressed", "stressed"),
                          "H of the linear dynamics: unstressed (the paper's) or stressed"),
    },
    "exact": {
        "models": (["stokes", "normal"], list, None,
                   "damping models to sample exactly (empty: none)"),
        "samples": (100, int, _POS, "independent samples"),
        "expected_sv": ("all", str, lambda v: v in ("all", "shells", "lowest", "none"),
                        "exact S_v for every group, the shells only, the lowest shell, or none"),
        "snapshot": (False, bool, None,
                     "store the last sample's velocities and instantaneous Psi_i (Fig. 2)"),
        "hessian_model": ("unstressed", str, lambda v: v in ("unstressed", "stressed"),
                          "unstressed H (the paper's) or the stressed K (stokes only)"),
    },
}


def _suggest(word, options):
    near = difflib.get_close_matches(word, list(options), n=1)
    return f" (did you mean '{near[0]}'?)" if near else ""


def _typed(section, key, value, kind):
    where = f"[{section}] {key}"
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if kind is list:
        if not isinstance(value, list):
            raise InputError(f"{where} must be a list, got {value!r}")
        return value
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise InputError(f"{where} must be {kind.__name__}, got {type(value).__name__} "
                         f"{value!r}")
    if kind is float and not math.isfinite(value):
        raise InputError(f"{where} must be finite, got {value!r}")
    return value


def parse_job(data):
    """A validated job (section -> key -> value, every key present) from parsed TOML."""
    if not isinstance(data, dict):
        raise InputError("a job file is a TOML table")
    job = {}
    for section, table in data.items():
        if section not in DEFAULTS:
            raise InputError(f"unknown section [{section}]{_suggest(section, DEFAULTS)}")
        if not isinstance(table, dict):
            raise InputError(f"[{section}] must be a table")
        for key in table:
            if key not in DEFAULTS[section]:
                raise InputError(f"unknown key [{section}] {key}"
                                 f"{_suggest(key, DEFAULTS[section])}")
    for section, keys in DEFAULTS.items():
        job[section] = {}
        for key, (default, kind, check, _) in keys.items():
            value = data.get(section, {}).get(key, default)
            value = _typed(section, key, value, kind)
            if check is not None and not check(value):
                raise InputError(f"[{section}] {key} = {value!r} is out of range "
                                 f"({keys[key][3]})")
            job[section][key] = value
    _consistent(job)
    return job


def _consistent(job):
    obs = job["observe"]["quantities"]
    bad = [q for q in obs if q not in OBSERVABLES]
    if bad:
        raise InputError(f"[observe] quantities: unknown {bad[0]!r}"
                         f"{_suggest(str(bad[0]), OBSERVABLES)}; choose from "
                         f"{', '.join(OBSERVABLES)}")
    for method in ("md", "exact"):
        models = job[method]["models"]
        bad = [m for m in models if m not in MODELS]
        if bad:
            raise InputError(f"[{method}] models: unknown {bad[0]!r}"
                             f"{_suggest(str(bad[0]), MODELS)}; choose from {', '.join(MODELS)}")
        if len(set(models)) != len(models):
            raise InputError(f"[{method}] models lists a model twice")
    if not job["md"]["models"] and not job["exact"]["models"]:
        raise InputError("the job runs nothing: give [md] models or [exact] models")
    md = job["md"]
    for key, needed in (("sample_every", True), ("sv_every", "sv" in obs),
                        ("psi_every", "psi" in obs)):
        if md["models"] and needed and md[key] > md["steps"]:
            raise InputError(f"[md] {key} = {md[key]} exceeds [md] steps = {md['steps']}")
    p = job["packing"]
    if p["from"] and p["box"] and not p["from"].endswith(".npy"):
        raise InputError("[packing] box applies only to a .npy import")
    if p["from"].endswith(".npy") and not p["box"]:
        raise InputError("[packing] from = a .npy file needs [packing] box")
    if "tangential" in job["exact"]["models"]:
        from .exact import DENSE_LYAPUNOV_N

        if not p["from"] and p["n"] > DENSE_LYAPUNOV_N:
            raise InputError(f"[exact] models has tangential, whose exact path is a dense "
                             f"Lyapunov solve limited to N <= {DENSE_LYAPUNOV_N}; [packing] "
                             f"n = {p['n']}: run tangential with [md] instead")
    if job["exact"]["hessian_model"] == "stressed" and set(job["exact"]["models"]) - {"stokes"}:
        raise InputError("[exact] hessian_model = stressed samples only the stokes model "
                         "exactly (its damping commutes with the stressed Hessian); [exact] "
                         f"models = {job['exact']['models']}")
    if job["modes"]["method"] == "dense" and not p["from"] and 3 * p["n"] > 30000:
        raise InputError("[modes] method = dense is limited to 3N <= 30000")
    if job["modes"]["nev"] == 0 and not p["from"] and 3 * p["n"] > 30000:
        raise InputError("[modes] nev = 0 (every mode, dense) is limited to 3N <= 30000")


def load_job(path):
    """Parse and validate a job file; InputError names the problem."""
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise InputError(f"{path}: no such job file") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None
    return parse_job(data)


def _toml_value(value):
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def defaults_toml():
    """A complete job file with every key at its default, commented."""
    lines = ["# granmpi job file: every key with its default (the paper's values).",
             "# Units: sigma (diameter), m (mass), k (contact stiffness).", ""]
    for section, keys in DEFAULTS.items():
        lines.append(f"[{section}]")
        for key, (default, _, _, text) in keys.items():
            lines.append(f"{key} = {_toml_value(default)}  # {text}")
        lines.append("")
    return "\n".join(lines)


def output_path(job, folder="."):
    name = job["job"]["output"].format(n=job["packing"]["n"], seed=job["job"]["seed"])
    return os.path.join(folder, name)


def _needs(job):
    """What the observables and models require: (modes, vectors, elastic)."""
    obs = job["observe"]["quantities"]
    vectors = "modes" in obs
    equil_auto = job["md"]["equil"] == -1 and any(m != "stokes" for m in job["md"]["models"])
    return vectors or equil_auto, vectors, "sv" in obs


INTERRUPTED = 3  # the exit status of a stage stopped by a signal after its checkpoint


class _Interrupted(Exception):
    pass


def run_job(comm, job, logger, resume=False, force=False, folder=".", command=None):
    """Run every stage of ``job`` not already done (collective).

    Returns the output path, or None when a stage was stopped by a signal
    (after writing its checkpoint: run again with ``resume=True``).
    """
    try:
        return _stages(comm, job, logger, resume, force, folder)
    except _Interrupted:
        logger.warning("job: interrupted; run it again with --resume")
        return None


def _stages(comm, job, logger, resume, force, folder):
    from .cli import main as cli_main

    path = output_path(job, folder)
    exists = comm.bcast(os.path.exists(path) if comm.Get_rank() == 0 else None)
    if exists and not (resume or force):
        raise InputError(f"{path} exists: pass --resume to continue the job or --force to "
                         "start it afresh")
    p, j = job["packing"], job["job"]

    def run(argv):
        status = cli_main(argv)
        if status == INTERRUPTED:
            raise _Interrupted()
        if status:
            raise InputError(f"stage 'granmpi {' '.join(argv)}' failed with status {status}")

    def done(group):
        if not comm.bcast(os.path.exists(path) if comm.Get_rank() == 0 else None):
            return False
        from .io import h5_open

        with h5_open(comm, path, "r") as f:
            return group in f

    if force or not exists:
        argv = ["pack", "-o", path, "--ftol", repr(p["ftol"]), "--min-contacts",
                str(p["min_contacts"]), "--force"]
        if p["from"]:
            argv += ["--from", p["from"]] + (["--box", *map(repr, p["box"])] if p["box"]
                                             else [])
        else:
            argv += ["-n", str(p["n"]), "--phi", repr(p["phi"]), "--seed", str(j["seed"])]
        logger.info("job: packing -> %s", path)
        run(argv)
        resume = False
    need_modes, need_vectors, need_elastic = _needs(job)
    if need_modes and not (resume and done("modes")):
        argv = ["modes", path, "--nev", str(job["modes"]["nev"] or "all"), "--method",
                job["modes"]["method"], "--tol", repr(job["modes"]["tol"]), "--force"]
        argv += ["--store-vectors"] if need_vectors else []
        argv += [] if need_elastic else ["--no-elastic"]
        logger.info("job: modes (%s)", "with vectors" if need_vectors else "eigenvalues only")
        run(argv)
    ph, ob, md, ex = job["physics"], job["observe"], job["md"], job["exact"]
    common = ["--B", repr(ph["B"]), "--eta-s", repr(ph["eta_s"]), "--eta-n", repr(ph["eta_n"]),
              "--eta-t", repr(ph["eta_t"]), "--observe", ",".join(ob["quantities"]),
              "--q-max", repr(ob["q_max"]), "--sv-shells", str(ob["sv_shells"]),
              "--sv-per-bin", str(ob["sv_per_bin"])]
    noise_seed = str(j["seed"] + 1_000_003)  # not the packing's stream
    for model, dynamics in ((m, d) for d in md["dynamics"] for m in md["models"]):
        kind = "md" if dynamics == "linear" else "nonlinear"
        if resume and done(f"results/{model}/{kind}"):
            continue
        ckpt = os.path.exists(f"{os.path.splitext(path)[0]}.{model}-{kind}.ckpt.h5")
        argv = ["md", path, "--model", model, "--dt", repr(md["dt"]), "--steps",
                str(md["steps"]), "--equil", str(md["equil"]), "--sample-every",
                str(md["sample_every"]), "--sv-every", str(md["sv_every"]), "--psi-every",
                str(md["psi_every"]), "--snapshot-every", str(md["snapshot_every"]),
                "--seed", noise_seed, "--dynamics", dynamics,
                "--hessian-model", md["hessian_model"], *common]
        argv += ["--resume"] if resume and comm.bcast(ckpt) else ["--force"]
        logger.info("job: md, %s model, %s dynamics", model, dynamics)
        run(argv)
    for model in ex["models"]:
        if resume and done(f"results/{model}/exact"):
            continue
        ckpt = os.path.exists(f"{os.path.splitext(path)[0]}.{model}-exact.ckpt.h5")
        argv = ["sample", path, "--model", model, "--samples", str(ex["samples"]),
                "--expected-sv", ex["expected_sv"], "--seed", noise_seed, *common]
        argv += ["--snapshot"] if ex["snapshot"] else []
        argv += ["--hessian-model", ex["hessian_model"]]
        argv += ["--resume"] if resume and comm.bcast(ckpt) else ["--force"]
        logger.info("job: exact sampling, %s model", model)
        run(argv)
    return path


# ---------------------------------------------------------------- campaigns

SCHEDULERS = ("slurm", "pbs", "mpirun")
# Per-particle costs from this project's benchmarks on one core (docs/benchmarks/):
# one product with H is 0.17 us a particle (11 ms at N = 64000); a DPD-VV step
# costs about 1.05 of them (stokes) to 1.95 (normal); an exact sample 82 us a
# particle (5.2 s at N = 64000, two CG solves); a packing about 5 ms a particle.
_US_PRODUCT, _US_SAMPLE, _US_PACK = 0.17, 82.0, 5000.0
_PRODUCTS = dict(stokes=1.05, normal=1.95, mixed=1.95, tangential=3.5)  # docs/benchmarks/md.md


def estimate_hours(job, ranks):
    """Rough wall hours of one sample on ``ranks`` ranks (perfect scaling assumed)."""
    n = job["packing"]["n"]
    us = _US_PACK * n
    md = job["md"]
    steps = md["steps"] + (md["equil"] if md["equil"] > 0 else 5 * md["steps"])
    us += sum(_PRODUCTS[m] * _US_PRODUCT * n * steps for m in md["models"])
    us += len(job["exact"]["models"]) * job["exact"]["samples"] * _US_SAMPLE * n
    return us * 1e-6 / 3600.0 / max(ranks, 1)


_HEADER = """#!/bin/bash
# granmpi campaign: {samples} samples of {job_name}, seeds {first}..{last}, {ranks} ranks each.
#
# Launch:   {launch}
# Cost:     about {estimate:.2g} h per sample on {ranks} ranks (estimate from
#           docs/benchmarks: products with H, exact samples, packing; equilibration
#           taken as 5 x the production when automatic); {hours:g} h requested.
#           Each sample writes its own file ({output}); a re-run resumes.
"""

_BODY = {
    "slurm": """#SBATCH --job-name=granmpi
#SBATCH --array=0-{last_index}
#SBATCH --ntasks={ranks}
#SBATCH --time={hhmmss}
#SBATCH --signal=USR1@300
#SBATCH --output=granmpi-%A_%a.log
set -uo pipefail
export OMP_NUM_THREADS=1
SEED=$(( {first} + SLURM_ARRAY_TASK_ID ))
srun {granmpi} run {job} --seed "$SEED" --resume
status=$?
# status 3: a stage was stopped by the time-limit signal after writing its checkpoint
[ "$status" -eq 3 ] && scontrol requeue "$SLURM_JOB_ID"
exit "$status"
""",
    "pbs": """#PBS -N granmpi
#PBS -J 0-{last_index}
#PBS -l select=1:ncpus={ranks}:mpiprocs={ranks}
#PBS -l walltime={hhmmss}
#PBS -j oe
set -uo pipefail
cd "$PBS_O_WORKDIR"
export OMP_NUM_THREADS=1
SEED=$(( {first} + PBS_ARRAY_INDEX ))
mpirun -n {ranks} {granmpi} run {job} --seed "$SEED" --resume
""",
    "mpirun": """set -uo pipefail
export OMP_NUM_THREADS=1
status=0
for ((i = 0; i <= {last_index}; i++)); do
  SEED=$(( {first} + i ))
  mpirun --oversubscribe -n {ranks} {granmpi} run {job} --seed "$SEED" --resume || status=1
done
exit "$status"
""",
}

_LAUNCH = dict(slurm="sbatch {out}", pbs="qsub {out}", mpirun="bash {out}")


def render(job_path, job, scheduler, samples, ranks, hours, out, first_seed=0,
           granmpi="granmpi"):
    """The text of a ready-to-submit campaign script (array index -> seed)."""
    if scheduler not in SCHEDULERS:
        raise InputError(f"unknown scheduler {scheduler!r}{_suggest(scheduler, SCHEDULERS)}: "
                         f"choose one of {', '.join(SCHEDULERS)}")
    if samples < 1 or ranks < 1 or not hours > 0:
        raise InputError("--samples and --ranks must be at least 1 and --hours positive")
    minutes = int(math.ceil(hours * 60))
    fields = dict(samples=samples, job_name=os.path.basename(job_path), first=first_seed,
                  last=first_seed + samples - 1, last_index=samples - 1, ranks=ranks,
                  estimate=estimate_hours(job, ranks), hours=hours,
                  output=job["job"]["output"].format(n=job["packing"]["n"], seed="SEED"),
                  launch=_LAUNCH[scheduler].format(out=out),
                  hhmmss=f"{minutes // 60:02d}:{minutes % 60:02d}:00", job=job_path,
                  granmpi=granmpi)
    return _HEADER.format(**fields) + _BODY[scheduler].format(**fields)

"""``granmpi run JOB.toml``: one job, one sample, one file.

A job file (TOML, documented in ``docs/jobs.md``; ``granmpi run
--print-defaults`` prints a complete commented one) names the packing (made
or imported), the modes, the physics, the observables and the methods (``md``
and/or ``exact``, each for some damping models). Its keys, types, defaults and
ranges are those of :data:`granmpi.params.SPEC`. The whole file is parsed
and validated before any work starts: an unknown key (with the nearest known
one suggested), a wrong type, a value out of range or an inconsistent
combination is an InputError naming the key.

Only what the job needs is computed: modes only if an observable or an md
equilibration needs them, eigenvectors only if K_l is observed, the elastic
moduli only if S_v is observed (they give its low-q theory), a damping matrix
only for the tangential model. Each stage is a call of :mod:`granmpi.stages`
with its config; ``[modes.petsc_options]``, ``[md.petsc_options]`` and
``[exact.petsc_options]`` are that stage's PETSc options. The file records the
command that ran the job (``command``) and the complete job as TOML (root
attribute ``job``). Stages whose results are already in the file are skipped,
so a job re-run with ``--resume`` continues where it stopped: md and exact
runs resume from their checkpoints. When every stage has finished, the file's
generation files are folded into it once (:func:`granmpi.stages.fold`; not with
``[job] consolidate = false`` or ``--no-consolidate``): the job leaves one
self-contained file.
"""

import dataclasses
import math
import os
import shlex
import sys

try:
    import tomllib
except ImportError:  # Python < 3.11: the same parser, from PyPI
    import tomli as tomllib

from . import stages
from .config import ExactConfig, MDConfig, PackConfig
from .cost import cost_lines
from .errors import InputError
from .params import (DENSE_LIMIT, EXIT_INTERRUPTED, NOISE_SEED_OFFSET, checkpoint_path,
                     config_from_job, defaults_toml, job_defaults, job_toml, parse_job_tables,
                     suggest)

__all__ = ["DEFAULTS", "load_job", "parse_job", "defaults_toml", "job_toml", "run_job",
           "output_path", "render", "SCHEDULERS", "INTERRUPTED"]

# section -> key -> (default, type, check, help), from granmpi.params.SPEC
DEFAULTS = {section: {key: (p.toml_default, p.type, p.check, p.help)
                      for key, p in keys.items()}
            for section, keys in job_defaults().items()}
INTERRUPTED = EXIT_INTERRUPTED


def parse_job(data):
    """A validated job (section -> key -> value, every key present) from parsed TOML."""
    job = parse_job_tables(data)
    _consistent(job)
    return job


def _consistent(job):
    if not job["md"]["models"] and not job["exact"]["models"]:
        raise InputError("the job runs nothing: give [md] models or [exact] models")
    obs = job["observe"]["quantities"]
    md = job["md"]
    for key, needed in (("sample_every", True), ("sv_every", "sv" in obs),
                        ("psi_every", "psi" in obs)):
        if md["models"] and needed and md[key] > md["steps"]:
            raise InputError(f"[md] {key} = {md[key]} exceeds [md] steps = {md['steps']}")
    p = job["packing"]
    if p["box"] and not p["from"].endswith(".npy"):
        raise InputError("[packing] box applies only to a .npy import")
    if p["from"].endswith(".npy") and not p["box"]:
        raise InputError("[packing] from = a .npy file needs [packing] box")
    if "tangential" in job["exact"]["models"] and job["exact"]["hessian_model"] != "stressed":
        from .exact import DENSE_LYAPUNOV_N

        if not p["from"] and p["n"] > DENSE_LYAPUNOV_N:
            raise InputError(f"[exact] models has tangential, whose exact path is a dense "
                             f"Lyapunov solve limited to N <= {DENSE_LYAPUNOV_N}; [packing] "
                             f"n = {p['n']}: run tangential with [md] instead")
    ex = job["exact"]
    if (ex["hessian_model"] == "stressed" and ex["stressed_method"] == "dense"
            and set(ex["models"]) - {"stokes"} and not p["from"]):
        from .exact import DENSE_LYAPUNOV_N

        if p["n"] > DENSE_LYAPUNOV_N:
            raise InputError(f"[exact] stressed_method = dense is limited to N <= "
                             f"{DENSE_LYAPUNOV_N}; [packing] n = {p['n']}: use 'reduced'")
    ex_model, modes_model = job["exact"]["hessian_model"], job["modes"]["hessian_model"]
    if job["exact"]["models"] and _needs(job)[1] and ex_model != modes_model:
        # the exact sampler observes K_l on the stored modes and refuses another Hessian's
        raise InputError(f"[exact] hessian_model = {ex_model!r} but [modes] hessian_model = "
                         f"{modes_model!r}: K_l is observed on the stored modes, which must "
                         f"be the sampled Hessian's; set [modes] hessian_model = {ex_model!r}")
    if job["modes"]["method"] == "dense" and not p["from"] and 3 * p["n"] > DENSE_LIMIT:
        raise InputError(f"[modes] method = dense is limited to 3N <= {DENSE_LIMIT}")
    if job["modes"]["nev"] == 0 and not p["from"] and 3 * p["n"] > DENSE_LIMIT:
        raise InputError(f"[modes] nev = 0 (every mode, dense) is limited to 3N <= "
                         f"{DENSE_LIMIT}")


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


def output_path(job, folder="."):
    name = job["job"]["output"].format(n=job["packing"]["n"], seed=job["job"]["seed"])
    return os.path.join(folder, name)


def md_models(job):
    """The md models this job's seed runs: none when ``[md] seeds`` leaves the seed out."""
    md = job["md"]
    if md["seeds"] >= 0 and job["job"]["seed"] >= md["seeds"]:
        return []
    return list(md["models"])


def _needs(job):
    """What the observables and models require: (modes, vectors, elastic)."""
    obs = job["observe"]["quantities"]
    vectors = "modes" in obs
    equil_auto = job["md"]["equil"] == -1 and any(m != "stokes" for m in md_models(job))
    return vectors or equil_auto, vectors, "sv" in obs


class _Interrupted(Exception):
    pass


def run_job(comm, job, logger, resume=False, force=False, folder=".", command=None):
    """Run every stage of ``job`` not already done (collective).

    Returns the output path, or None when a stage was stopped by a signal
    (after writing its checkpoint: run again with ``resume=True``). ``command``
    is recorded as the command of every stage (default: this process's).
    """
    if command is None:
        command = shlex.join(sys.argv)
    try:
        return _stages(comm, job, logger, resume, force, folder, command)
    except _Interrupted:
        logger.warning("job: interrupted; run it again with --resume")
        return None


def _record_job(comm, path, job):
    """Store the complete job as TOML text in the root attribute ``job`` (collective)."""
    from .io.hdf5 import atomic_h5

    text = job_toml(job, ["# the job that made this file (granmpi run), every key", ""])
    with atomic_h5(comm, path, update=True) as f:
        f.attrs["job"] = text


def _configs(job):
    """The configs of the md and exact stages, less the model (and md's dynamics)."""
    seed = job["job"]["seed"] + NOISE_SEED_OFFSET  # not the packing's stream
    return (config_from_job(MDConfig, job, seed=seed),
            config_from_job(ExactConfig, job, seed=seed))


def _stages(comm, job, logger, resume, force, folder, command):
    path = output_path(job, folder)
    exists = comm.bcast(os.path.exists(path) if comm.Get_rank() == 0 else None)
    if exists and not (resume or force):
        raise InputError(f"{path} exists: pass --resume to continue the job or --force to "
                         "start it afresh")
    p, j = job["packing"], job["job"]

    def done(group):
        if not comm.bcast(os.path.exists(path) if comm.Get_rank() == 0 else None):
            return False
        from .io.hdf5 import h5_open

        with h5_open(comm, path, "r") as f:
            return group in f

    def modes_done():
        """/modes there with every pair asked for (a stage that stopped short of them
        stores the converged ones and fails: a resumed job computes them again)."""
        if not done("modes"):
            return False
        from .io.hdf5 import h5_open

        with h5_open(comm, path, "r") as f:
            a = f["modes"].attrs
            return int(a.get("n_converged", 0)) >= int(a.get("n_requested", 0))

    def has_checkpoint(model, kind):
        return comm.bcast(os.path.exists(checkpoint_path(path, model, kind))
                          if comm.Get_rank() == 0 else None)

    def finished(result):
        if result is None:
            raise _Interrupted()

    if force or not exists:
        config = config_from_job(PackConfig, job, seed=j["seed"],
                                 **(dict(n=None) if p["from"] else {}))
        logger.info("job: packing -> %s", path)
        stages.pack(comm, config, path, logger, force=True, command=command)
        _record_job(comm, path, job)
        resume = False
    need_modes, need_vectors, need_elastic = _needs(job)
    if need_modes and not (resume and modes_done()):
        from .modes import ModesConfig

        config = config_from_job(ModesConfig, job, nev=job["modes"]["nev"] or "all",
                                 store_vectors=need_vectors, elastic=need_elastic)
        logger.info("job: modes (%s)", "with vectors" if need_vectors else "eigenvalues only")
        stages.modes(comm, path, config, logger, force=True, command=command)
    md_config, exact_config = _configs(job)
    md = job["md"]
    for model, dynamics in ((m, d) for d in md["dynamics"] for m in md_models(job)):
        kind = "md" if dynamics == "linear" else "nonlinear"
        if resume and done(f"results/{model}/{kind}"):
            continue
        again = resume and has_checkpoint(model, kind)
        logger.info("job: md, %s model, %s dynamics", model, dynamics)
        config = dataclasses.replace(md_config, model=model, dynamics=dynamics,
                                     # hops are counted in the nonlinear runs only
                                     quench_every=md_config.quench_every
                                     if dynamics == "nonlinear" else 0)
        finished(stages.md(comm, path, config, logger, resume=again, force=not again,
                           command=command))
    for model in job["exact"]["models"]:
        if resume and done(f"results/{model}/exact"):
            continue
        again = resume and has_checkpoint(model, "exact")
        logger.info("job: exact sampling, %s model", model)
        config = dataclasses.replace(exact_config, model=model)
        finished(stages.sample(comm, path, config, logger, resume=again, force=not again,
                               command=command))
    if j["consolidate"]:  # once, at the end: one self-contained file
        stages.fold(comm, path, logger)
    return path


# ---------------------------------------------------------------- campaigns

SCHEDULERS = ("slurm", "pbs", "mpirun")


_HEADER = """#!/bin/bash
# granmpi campaign: {samples} samples of {job_name}, seeds {first}..{last}, {ranks} ranks each.
#
# Launch:   {launch}
# Cost:     {cost}
#           Each sample writes its own file ({output}); a re-run resumes.
# Needs:    granmpi's environment: GRANMPI_VENV (default: .venv of the folder this is
#           submitted from) is activated if it exists; otherwise load the modules that
#           provide granmpi before submitting.
"""

_ENV = """VENV=${{GRANMPI_VENV:-.venv}}
if [ -f "$VENV/bin/activate" ]; then . "$VENV/bin/activate"; fi
command -v {granmpi} >/dev/null || \
{{ echo "{granmpi} not found: set GRANMPI_VENV or load its modules" >&2; exit 2; }}
export OMP_NUM_THREADS=1
"""

_BODY = {
    "slurm": """#SBATCH --job-name=granmpi
#SBATCH --array=0-{last_index}
#SBATCH --ntasks={ranks}
#SBATCH --time={hhmmss}
#SBATCH --signal=USR1@300
#SBATCH --output=granmpi-%A_%a.log
set -uo pipefail
cd "${{SLURM_SUBMIT_DIR:-.}}"
{env}SEED=$(( {first} + SLURM_ARRAY_TASK_ID ))
srun {granmpi} run {job} --seed "$SEED" --resume
status=$?
# status {interrupted}: a stage was stopped by the time-limit signal after writing its checkpoint
[ "$status" -eq {interrupted} ] && scontrol requeue "$SLURM_JOB_ID"
exit "$status"
""",
    "pbs": """#PBS -N granmpi
#PBS -J 0-{last_index}
#PBS -l select=1:ncpus={ranks}:mpiprocs={ranks}
#PBS -l walltime={hhmmss}
#PBS -j oe
set -uo pipefail
cd "$PBS_O_WORKDIR"
{env}SEED=$(( {first} + PBS_ARRAY_INDEX ))
mpirun -n {ranks} {granmpi} run {job} --seed "$SEED" --resume
""",
    "mpirun": """set -uo pipefail
{env}status=0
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
        raise InputError(f"unknown scheduler {scheduler!r}{suggest(scheduler, SCHEDULERS)}: "
                         f"choose one of {', '.join(SCHEDULERS)}")
    if samples < 1 or ranks < 1 or not hours > 0:
        raise InputError("--samples and --ranks must be at least 1 and --hours positive")
    minutes = int(math.ceil(hours * 60))
    fields = dict(samples=samples, job_name=os.path.basename(job_path), first=first_seed,
                  last=first_seed + samples - 1, last_index=samples - 1, ranks=ranks,
                  cost=cost_lines(job, samples, first_seed, ranks, hours),
                  output=job["job"]["output"].format(n=job["packing"]["n"], seed="SEED"),
                  launch=_LAUNCH[scheduler].format(out=out),
                  hhmmss=f"{minutes // 60:02d}:{minutes % 60:02d}:00", job=job_path,
                  granmpi=granmpi, interrupted=EXIT_INTERRUPTED)
    fields["env"] = _ENV.format(**fields)
    return _HEADER.format(**fields) + _BODY[scheduler].format(**fields)

"""The ``granmpi`` command line: a leaf over the library, which nothing imports.

Each subcommand parses its options (built from :data:`granmpi.params.SPEC`)
and calls its stage (:mod:`granmpi.stages`) or the job runner
(:mod:`granmpi.job`); the files record this command line. Run under ``mpirun
-n P granmpi ...`` for P ranks. Errors a user can fix exit with status 2 and
one line naming the problem; an unexpected failure on any rank aborts every
rank with status 1; a stage stopped by SIGTERM/SIGUSR1 exits with status 3.
"""

import argparse
import shlex
import sys

from . import __version__
from .params import (EXIT_INPUT, EXIT_INTERRUPTED, EXIT_OK, add_options, check_value,
                     config_from_args, job_defaults, petsc_options_json)

__all__ = ["main", "build_parser"]

# commands that never touch PETSc: without PETSc options they skip its
# initialisation (0.4 s of a packing's start-up)
PETSC_FREE = ("pack",)


def _subcommand(sub, stage, func, help, description, writes=None):
    """A subcommand; ``writes``: the argument naming the file it writes, folded at the end
    (:func:`_fold`)."""
    p = sub.add_parser(stage, help=help, description=description)
    add_options(p, stage)
    p.set_defaults(func=func, writes=writes)
    return p


def _add_pack(sub):
    _subcommand(sub, "pack", _run_pack, "make or import a jammed packing",
                "Make a jammed packing of N frictionless harmonic spheres from random "
                "positions (FIRE minimisation to --ftol, iterative rattler removal), or "
                "import one with --from. Writes the granmpi HDF5 schema.", writes="output")


def _run_pack(args, comm, logger):
    from .config import PackConfig
    from .stages import pack

    pack(comm, config_from_args(PackConfig, args), args.output, logger, force=args.force,
         command=args.command_line)
    return EXIT_OK


def _add_modes(sub):
    _subcommand(sub, "modes", _run_modes,
                "lowest eigenmodes of the Hessian and the elastic moduli",
                "Compute the K lowest non-zero eigenpairs of the unstressed Hessian H of "
                "a packing with SLEPc (the three translations deflated) and the bulk and "
                "shear moduli and sound speeds, and add /modes and /elastic to FILE. "
                "PETSc/SLEPc options pass through with the prefix granmpi_, for example "
                "-granmpi_eps_type lobpcg -granmpi_st_pc_type gamg -log_view.", writes="file")


def _run_modes(args, comm, logger):
    from .modes import ModesConfig
    from .stages import modes

    config = config_from_args(ModesConfig, args, petsc_options=args.petsc_options)
    modes(comm, args.file, config, logger, force=args.force, command=args.command_line)
    return EXIT_OK


def _add_md(sub):
    _subcommand(sub, "md", _run_md, "noisy linearised dynamics (DPD-VV) with on-the-fly "
                "observables",
                "Integrate m u'' + Gamma u' + H u = F^R with DPD-VV from the packing in "
                "FILE and accumulate K_l of the stored modes, the energies, S_v(q) and "
                "Psi_i; write /results/<model>/md/ to FILE. Defaults are the paper's "
                "(units sigma, m, k). Checkpoints every --checkpoint-every seconds and on "
                f"SIGTERM/SIGUSR1 (then exits with status {EXIT_INTERRUPTED}); --resume "
                "continues.", writes="file")


def _damping(args):
    """--eta sets both eta_s and eta_n."""
    if args.eta is None:
        return dict(eta_s=args.eta_s, eta_n=args.eta_n)
    return dict(eta_s=args.eta, eta_n=args.eta)


def _run_md(args, comm, logger):
    from .config import MDConfig
    from .stages import md

    config = config_from_args(MDConfig, args, petsc_options=args.petsc_options,
                              **_damping(args))
    result = md(comm, args.file, config, logger, resume=args.resume, force=args.force,
                checkpoint=args.checkpoint, snapshots=args.snapshots,
                checkpoint_every=args.checkpoint_every, command=args.command_line)
    return EXIT_INTERRUPTED if result is None else EXIT_OK


def _add_sample(sub):
    _subcommand(sub, "sample", _run_sample, "exact steady-state samples, no time steps, and "
                "expected values",
                "Draw independent steady-state configurations of m u'' + Gamma u' + H u "
                "= F^R with CG solves (stokes, normal, mixed: Gamma commutes with H) or "
                "from the dense Lyapunov covariance (tangential, small N), accumulate the "
                "same observables as granmpi md, and write them with their exact "
                "expected values to /results/<model>/exact/ of FILE.", writes="file")


def _run_sample(args, comm, logger):
    from .config import ExactConfig
    from .stages import sample

    config = config_from_args(ExactConfig, args, petsc_options=args.petsc_options,
                              **_damping(args))
    result = sample(comm, args.file, config, logger, resume=args.resume, force=args.force,
                    checkpoint=args.checkpoint, checkpoint_every=args.checkpoint_every,
                    command=args.command_line)
    return EXIT_INTERRUPTED if result is None else EXIT_OK


def _add_run(sub):
    p = sub.add_parser(
        "run", help="run a whole job (packing, modes, md, exact) from a TOML file",
        description="Run every stage of the job in JOB.toml into one HDF5 file per sample, "
                    "doing only what the job asks for. The job file is validated before any "
                    "work starts; --print-defaults prints a complete commented one "
                    "(docs/jobs.md).")
    p.add_argument("job", nargs="?", help="the job file (TOML)")
    p.add_argument("--seed", type=int, help="override [job] seed (campaign array index)")
    p.add_argument("--output-dir", default=".", help="folder of the output file (default .)")
    p.add_argument("--resume", action="store_true",
                   help="continue a job: finished stages are skipped, md/exact resume")
    p.add_argument("--force", action="store_true", help="start the job afresh")
    p.add_argument("--print-defaults", action="store_true",
                   help="print a complete job file with every default and exit")
    p.add_argument("--no-consolidate", dest="consolidate", action="store_false",
                   help="leave the generation files beside the output at the end instead of "
                        "folding them in ([job] consolidate = false)")
    p.set_defaults(func=_run_run, writes=None)  # the job folds at its end (run_job)


def _run_run(args, comm, logger):
    from .errors import InputError
    from .job import defaults_toml, load_job, run_job

    if args.print_defaults:
        if comm.Get_rank() == 0:
            print(defaults_toml())
        return EXIT_OK
    if not args.job:
        raise InputError("give a job file (or --print-defaults)")
    job = load_job(args.job)
    if args.seed is not None:  # checked as [job] seed is
        check_value(job_defaults()["job"]["seed"], args.seed, "--seed")
        job["job"]["seed"] = args.seed
    if not args.consolidate:
        job["job"]["consolidate"] = False
    path = run_job(comm, job, logger, resume=args.resume, force=args.force,
                   folder=args.output_dir, command=args.command_line)
    if path is None:
        return EXIT_INTERRUPTED
    logger.info("job: done, %s", path)
    return EXIT_OK


def _add_jobs(sub):
    p = sub.add_parser("jobs", help="campaign scripts for Slurm, PBS or plain mpirun")
    jsub = p.add_subparsers(dest="jobs_command", metavar="ACTION")
    jsub.required = True
    r = jsub.add_parser("render", help="write a ready-to-submit campaign script",
                        description="Write a script that runs JOB for --samples seeds as an "
                                    "array job (the array index becomes the seed; each "
                                    "sample writes its own file).")
    r.add_argument("--scheduler", required=True, help="slurm, pbs or mpirun")
    r.add_argument("--job", required=True, help="the job file (TOML)")
    r.add_argument("--samples", type=int, required=True, help="number of seeds")
    r.add_argument("--first-seed", type=int, default=0, help="first seed (default 0)")
    r.add_argument("--ranks", type=int, required=True, help="MPI ranks per sample")
    r.add_argument("--hours", type=float, required=True, help="wall hours per sample")
    r.add_argument("-o", "--output", required=True, help="the script to write")
    r.add_argument("--force", action="store_true", help="overwrite an existing script")
    p.set_defaults(func=_run_jobs)


def _run_jobs(args, comm, logger):
    from .errors import InputError
    from .job import load_job, render

    job = load_job(args.job)
    text = render(args.job, job, args.scheduler, args.samples, args.ranks, args.hours,
                  args.output, args.first_seed)
    if comm.Get_rank() == 0:
        import os

        if os.path.exists(args.output) and not args.force:
            raise InputError(f"{args.output} exists; pass --force to overwrite it")
        with open(args.output + ".tmp", "w") as f:
            f.write(text)
        os.chmod(args.output + ".tmp", 0o755)
        os.replace(args.output + ".tmp", args.output)
    logger.info("wrote %s (%s, %d samples, %d ranks each)", args.output, args.scheduler,
                args.samples, args.ranks)
    return EXIT_OK


def _add_export(sub):
    p = sub.add_parser(
        "export", help="viewer files: XDMF (ParaView, VisIt), extended XYZ, LAMMPS dump",
        description="Write the particles of a granmpi file for a viewer, with per-particle "
                    "fields: contact count, Psi_i (instantaneous and averaged), the velocity "
                    "snapshot and mode displacements where stored. xdmf writes FILE-stem.xdmf "
                    "beside FILE, pointing at its datasets in place; extxyz (OVITO, ASE) and "
                    "lammps-dump copy the values as text. Runs on rank 0.")
    p.add_argument("file", help="a granmpi HDF5 file")
    p.add_argument("--format", choices=("xdmf", "extxyz", "lammps-dump"), default="xdmf",
                   help="output format (default xdmf)")
    p.add_argument("--mode", type=int, action="append", default=[], metavar="L",
                   help="add the displacement field of stored mode L (0 is the lowest above "
                        "the translations; repeatable; needs /modes/eigenvectors)")
    p.add_argument("--results", action="append", default=[], metavar="MODEL/METHOD",
                   help="fields of /results/MODEL/METHOD only (repeatable; default every "
                        "results group)")
    p.add_argument("--out", help="output path (default FILE-stem.xdmf, .extxyz or .dump)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    p.set_defaults(func=_run_export)


def _run_export(args, comm, logger):
    from .io.export import export_file

    out = export_file(comm, args.file, args.format, modes=args.mode, results=args.results,
                      out=args.out, force=args.force)
    logger.info("wrote %s", out)
    return 0


def _add_consolidate(sub):
    _subcommand(sub, "consolidate", _run_consolidate,
                "fold a file's generation files into it (one self-contained file)",
                "Rewrite FILE as one self-contained HDF5 file with every dataset it links "
                "to in its generation files FILE.grp-* (a temporary and a rename: a kill "
                "leaves FILE as it was), then remove those generation files and the stale "
                "ones of killed writers; a generation file that another file in the folder "
                "links to is kept. Runs on rank 0 (docs/schema.md).")


def _run_consolidate(args, comm, logger):
    from .stages import consolidate

    consolidate(comm, args.file, logger, prune=args.prune, dry_run=args.dry_run)
    return EXIT_OK


def build_parser():
    parser = argparse.ArgumentParser(
        prog="granmpi",
        description="Noisy vibrations of jammed granular packings with PETSc, SLEPc and MPI. "
                    "Run under mpirun for more than one rank.")
    parser.add_argument("--version", action="version", version=f"granmpi {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    _add_pack(sub)
    _add_modes(sub)
    _add_md(sub)
    _add_sample(sub)
    _add_run(sub)
    _add_jobs(sub)
    _add_export(sub)
    _add_consolidate(sub)
    return parser


def _init_petsc(options):
    """Hand single-dash options (-granmpi_eps_type lobpcg, -log_view) to PETSc.

    With any such option, ``-options_left`` is added (unless given): PETSc then
    names, at exit, every option that nothing used, so a misspelt one does not
    pass unnoticed (``-options_left 0`` silences it).
    """
    options = list(options)
    if options and not any(o.startswith("-options_left") for o in options):
        options.append("-options_left")
    if "petsc4py.PETSc" not in sys.modules:
        import petsc4py

        petsc4py.init(["granmpi"] + list(options))
    elif options:
        from petsc4py import PETSc

        PETSc.Options().insertString(" ".join(options))


def _petsc_dict(options):
    """name -> value (None for a flag) of single-dash command-line options, for the record."""
    out, name = {}, None
    for token in options:
        if token.startswith("-") and not _is_number(token):
            name = token.lstrip("-")
            out[name] = None
        elif name is not None:
            out[name], name = token, None
    return out


def _is_number(token):
    try:
        float(token)
    except ValueError:
        return False
    return True


def main(argv=None):
    """Run the command line; returns the exit status (0 ok, 2 bad input, 3 interrupted)."""
    parser = build_parser()
    try:
        args, extra = parser.parse_known_args(argv)
        bad = [a for a in extra if a.startswith("--")]
        if extra and not extra[0].startswith("-"):
            bad.insert(0, extra[0])
        if bad:
            parser.error(f"unrecognized arguments: {' '.join(bad)}")
    except SystemExit as exc:  # --help, --version, or an argparse error
        return exc.code
    if extra or args.command not in PETSC_FREE:
        _init_petsc(extra)
    args.petsc_options = petsc_options_json(_petsc_dict(extra))
    args.command_line = shlex.join(["granmpi", *(sys.argv[1:] if argv is None else argv)])
    from mpi4py import MPI

    from .errors import ConvergenceError, GranmpiError
    from .log import get_logger
    from .parallel import abort_on_error

    comm = MPI.COMM_WORLD
    logger = get_logger(comm)
    with abort_on_error(comm):
        try:
            try:
                status = args.func(args, comm, logger)
            except ConvergenceError:  # modes: the converged pairs are stored, then raised
                _fold(args, comm, logger)
                raise
            if status == EXIT_OK:
                _fold(args, comm, logger)
            return status
        except GranmpiError as exc:
            if comm.Get_rank() == 0:
                print(f"granmpi {args.command}: error: {exc}", file=sys.stderr)
            return EXIT_INPUT


def _fold(args, comm, logger):
    """The end of a command that wrote a file: one self-contained file, its generation
    files removed (:func:`granmpi.stages.fold`), unless --no-consolidate. Not after an
    interruption (exit status 3: the run continues with --resume) nor after bad input."""
    if getattr(args, "writes", None) and getattr(args, "consolidate", False):
        from .stages import fold

        fold(comm, getattr(args, args.writes), logger)

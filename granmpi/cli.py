"""The ``granmpi`` command line: a thin layer over the library.

Run under ``mpirun -n P granmpi ...`` for P ranks. Errors a user can fix exit
with status 2 and one line naming the problem; an unexpected failure on any
rank aborts every rank with status 1.
"""

import argparse
import shlex
import sys

from . import __version__

__all__ = ["main", "build_parser"]


def _add_pack(sub):
    p = sub.add_parser(
        "pack", help="make or import a jammed packing",
        description="Make a jammed packing of N frictionless harmonic spheres from random "
                    "positions (FIRE minimisation to --ftol, iterative rattler removal), or "
                    "import one with --from. Writes the granmpi HDF5 schema.")
    p.add_argument("-n", type=int, help="number of spheres (before rattler removal)")
    p.add_argument("--phi", type=float, default=0.74, help="volume fraction (default 0.74)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("-o", "--output", required=True, help="output HDF5 file")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    p.add_argument("--ftol", type=float, default=1e-13,
                   help="largest residual force on any particle, in k sigma (default 1e-13)")
    p.add_argument("--min-contacts", type=int, default=4,
                   help="particles with fewer contacts are rattlers (default 4)")
    p.add_argument("--max-iter", type=int, default=1_000_000,
                   help="most FIRE iterations per minimisation (default 1e6)")
    p.add_argument("--diameter", type=float, default=1.0, help="sphere diameter sigma (default 1)")
    p.add_argument("--mass", type=float, default=1.0, help="sphere mass m (default 1)")
    p.add_argument("--spring-constant", type=float, default=1.0,
                   help="contact stiffness k (default 1)")
    p.add_argument("--from", dest="source", metavar="FILE",
                   help="import positions from an extended XYZ (.xyz, .extxyz), a LAMMPS "
                        "data file (.data, .lmp, data.*) or a .npy array (with --box)")
    p.add_argument("--box", type=float, nargs="+", metavar="L",
                   help="box side (one value: a cube) or three sides, for .npy input")
    p.add_argument("--relax", action="store_true",
                   help="minimise an imported configuration before removing rattlers")
    p.set_defaults(func=_run_pack)


# the choices of granmpi.modes.METHODS, spelled out so that building the parser
# does not import PETSc before the command line's PETSc options reach it
MODE_METHODS = ("auto", "sinvert", "sinvert-cg", "sinvert-block", "lobpcg-amg", "lobpcg", "davidson",
                "dense")


def _add_modes(sub):
    p = sub.add_parser(
        "modes", help="lowest eigenmodes of the Hessian and the elastic moduli",
        description="Compute the K lowest non-zero eigenpairs of the unstressed Hessian H of "
                    "a packing with SLEPc (the three translations deflated) and the bulk and "
                    "shear moduli and sound speeds, and add /modes and /elastic to FILE. "
                    "PETSc/SLEPc options pass through with the prefix granmpi_, for example "
                    "-granmpi_eps_type lobpcg -granmpi_st_pc_type gamg -log_view.")
    p.add_argument("file", help="a granmpi packing file (updated in place, atomically)")
    p.add_argument("--nev", default="20",
                   help="number of eigenpairs, or 'all' with --method dense (default 20)")
    p.add_argument("--method", choices=MODE_METHODS, default="auto",
                   help="auto: dense for 3N <= 3000, sinvert-block up to 3N = 200000, sinvert up "
                        "to 600000, then sinvert-cg")
    p.add_argument("--tol", type=float, default=None,
                   help="relative tolerance: for sinvert-block and lobpcg-amg the largest "
                        "||H e - lambda e|| / lambda (default 1e-9), for the SLEPc methods "
                        "SLEPc's (default 1e-10)")
    p.add_argument("--max-it", type=int, default=None, help="SLEPc iteration limit")
    p.add_argument("--store-vectors", action="store_true",
                   help="also store the eigenvectors as /modes/eigenvectors (K, 3N)")
    p.add_argument("--no-elastic", action="store_true", help="skip the elastic moduli")
    p.add_argument("--hessian-model", choices=("unstressed", "stressed"), default="unstressed",
                   help="modes of the paper's unstressed H (default) or of the full Hessian "
                        "with the prestress term; the elastic moduli are the unstressed "
                        "network's either way")
    p.add_argument("--force", action="store_true", help="replace existing /modes and /elastic")
    p.set_defaults(func=_run_modes)


def _run_modes(args, comm, logger):
    import time

    from .elastic import elastic_moduli
    from .errors import ConvergenceError, InputError
    from .io import check_group_free, read_packing, write_modes
    from .modes import lowest_modes
    from .operators import assemble_hessian, destroying

    nev = args.nev if args.nev == "all" else _int_or_error(args.nev, "--nev")
    if args.tol is not None and not (0 < args.tol < 1):
        raise InputError(f"--tol must lie between 0 and 1, got {args.tol!r}")
    packing = read_packing(comm, args.file)
    check_group_free(comm, args.file, ["modes"] + ([] if args.no_elastic else ["elastic"]),
                     args.force)
    start = time.perf_counter()
    stressed = args.hessian_model == "stressed"
    with destroying(assemble_hessian(packing, stressed=stressed)) as H:
        logger.info("Hessian (%s): 3N = %d, %d contacts; method %s", args.hessian_model,
                    3 * packing.n, packing.n_contacts, args.method)
        failure = None
        try:
            modes = lowest_modes(comm, H, nev, method=args.method, tol=args.tol,
                                 max_it=args.max_it, keep_vectors=args.store_vectors,
                                 positions=packing.positions, box=packing.box)
        except ConvergenceError as exc:
            if not hasattr(exc, "modes"):
                raise
            modes, failure = exc.modes, exc
        modes.settings["seconds"] = time.perf_counter() - start
        moduli = None
        if not (args.no_elastic or failure):
            if stressed:
                with destroying(assemble_hessian(packing)) as H0:
                    moduli = elastic_moduli(packing, H0)
            else:
                moduli = elastic_moduli(packing, H)
    write_modes(comm, args.file, modes, moduli, store_vectors=args.store_vectors,
                command=args.command_line, hessian=args.hessian_model)
    if len(modes.eigenvalues):
        logger.info("modes (%s): %d pairs, lambda %.6e .. %.6e, largest residual %.2e, %.1f s",
                    modes.method, len(modes.eigenvalues), modes.eigenvalues[0],
                    modes.eigenvalues[-1], modes.residuals.max(), modes.settings["seconds"])
    if moduli:
        logger.info("elastic: K = %.6f, G = %.6f, c_L = %.6f, c_T = %.6f", moduli["bulk_modulus"],
                    moduli["shear_modulus"], moduli["c_L"], moduli["c_T"])
    if failure:
        raise failure  # the converged pairs are stored
    logger.info("updated %s", args.file)
    return 0


def _int_or_error(text, name):
    from .errors import InputError

    try:
        return int(text)
    except ValueError:
        raise InputError(f"{name} must be an integer or 'all', got {text!r}") from None


def _add_md(sub):
    from math import pi

    p = sub.add_parser(
        "md", help="noisy linearised dynamics (DPD-VV) with on-the-fly observables",
        description="Integrate m u'' + Gamma u' + H u = F^R with DPD-VV from the packing in "
                    "FILE and accumulate K_l of the stored modes, the energies, S_v(q) and "
                    "Psi_i; write /results/<model>/md/ to FILE. Defaults are the paper's "
                    "(units sigma, m, k). Checkpoints every --checkpoint-every seconds and on "
                    "SIGTERM/SIGUSR1 (then exits with status 3); --resume continues.")
    p.add_argument("file", help="a granmpi packing file with /modes (granmpi modes "
                                "--store-vectors); updated in place, atomically")
    p.add_argument("--model", choices=("stokes", "normal", "mixed", "tangential"),
                   default="normal", help="damping model (default normal)")
    p.add_argument("--dt", type=float, default=0.005, help="time step (default 0.005)")
    p.add_argument("--steps", type=int, default=100_000,
                   help="production steps (default 100000)")
    p.add_argument("--equil", type=int, default=-1,
                   help="equilibration steps; -1 (default): five slowest relaxation times")
    p.add_argument("--B", type=float, default=1e-4, help="noise strength B (default 1e-4)")
    p.add_argument("--eta", type=float, default=None,
                   help="sets both --eta-s and --eta-n (the paper uses one value, 0.158)")
    p.add_argument("--eta-s", type=float, default=0.158, help="Stokes drag (default 0.158)")
    p.add_argument("--eta-n", type=float, default=0.158,
                   help="normal contact damping (default 0.158)")
    p.add_argument("--eta-t", type=float, default=0.158,
                   help="tangential contact damping, tangential model (default 0.158)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument("--sample-every", type=int, default=10,
                   help="steps between samples of the observables (default 10)")
    p.add_argument("--sv-every", type=int, default=500,
                   help="steps between S_v(q) samples (default 500; one costs about 100 "
                        "products with H at q_max 2 pi)")
    p.add_argument("--psi-every", type=int, default=500,
                   help="steps between Psi_i samples (default 500)")
    p.add_argument("--observe", default=",".join(OBSERVABLES),
                   help="comma-separated subset of modes,energy,sv,psi (default all)")
    p.add_argument("--q-max", type=float, default=2 * pi,
                   help="largest |q| of S_v(q), 1/sigma (default 2 pi)")
    p.add_argument("--sv-shells", type=int, default=10,
                   help="lowest |q| shells kept exact, every vector (default 10)")
    p.add_argument("--sv-per-bin", type=int, default=64,
                   help="most wave vectors per bin of width 2 pi / L above them (default 64)")
    p.add_argument("--snapshot-every", type=int, default=0,
                   help="production steps between velocity snapshots (default 0: none)")
    p.add_argument("--snapshots", help="snapshot file (default FILE-stem.<model>-md.snapshots.h5)")
    p.add_argument("--open-threshold", type=float, default=1e-3,
                   help="warn above this fraction of opened contacts (default 1e-3)")
    p.add_argument("--hessian", choices=("contacts", "assembled"), default="contacts",
                   help="products with H straight from the contacts (matrix-free, the "
                        "default: faster, less memory) or with the assembled PETSc matrix")
    p.add_argument("--hessian-model", choices=("unstressed", "stressed"), default="unstressed",
                   help="linear dynamics with the paper's unstressed H (default) or the full "
                        "Hessian with the prestress term (the exact small-B limit of eq. 1)")
    p.add_argument("--dynamics", choices=("linear", "nonlinear"), default="linear",
                   help="the linearised equation (default) or the full equation of motion "
                        "(eq. 1: contacts open and form; results in /results/<model>/nonlinear)")
    p.add_argument("--raw-noise", action="store_true",
                   help="keep the net random force in the normal/tangential models (the "
                        "centre of mass then random-walks); default: remove it each step")
    p.add_argument("--checkpoint", help="checkpoint file (default FILE-stem.<model>-md.ckpt.h5)")
    p.add_argument("--checkpoint-every", type=float, default=600.0,
                   help="seconds of wall time between checkpoints (default 600)")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint")
    p.add_argument("--force", action="store_true",
                   help="replace existing results, checkpoint and snapshots")
    p.set_defaults(func=_run_md)


def _add_sample(sub):
    from math import pi

    p = sub.add_parser(
        "sample", help="exact steady-state samples, no time steps, and expected values",
        description="Draw independent steady-state configurations of m u'' + Gamma u' + H u "
                    "= F^R with CG solves (stokes, normal, mixed: Gamma commutes with H) or "
                    "from the dense Lyapunov covariance (tangential, small N), accumulate the "
                    "same observables as granmpi md, and write them with their exact "
                    "expected values to /results/<model>/exact/ of FILE.")
    p.add_argument("file", help="a granmpi packing file (with /modes --store-vectors for K_l)")
    p.add_argument("--model", choices=("stokes", "normal", "mixed", "tangential"),
                   default="normal", help="damping model (default normal)")
    p.add_argument("--samples", type=int, default=100, help="number of samples (default 100)")
    p.add_argument("--B", type=float, default=1e-4, help="noise strength B (default 1e-4)")
    p.add_argument("--eta", type=float, default=None, help="sets both --eta-s and --eta-n")
    p.add_argument("--eta-s", type=float, default=0.158, help="Stokes drag (default 0.158)")
    p.add_argument("--eta-n", type=float, default=0.158, help="normal damping (default 0.158)")
    p.add_argument("--eta-t", type=float, default=0.158,
                   help="tangential damping, tangential model (default 0.158)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--observe", default=",".join(OBSERVABLES),
                   help="comma-separated subset of modes,energy,sv,psi (default all)")
    p.add_argument("--q-max", type=float, default=2 * pi, help="largest |q| (default 2 pi)")
    p.add_argument("--sv-shells", type=int, default=10, help="exact |n|^2 shells (default 10)")
    p.add_argument("--sv-per-bin", type=int, default=64, help="vectors per bin (default 64)")
    p.add_argument("--expected-sv", choices=("all", "shells", "lowest", "none"), default="lowest",
                   help="exact S_v for the lowest shell only (default: what the collapse check "
                        "needs), the exact |n|^2 shells, every group, or none: 6 CG solves per "
                        "wave vector (docs/sampling.md)")
    p.add_argument("--snapshot", action="store_true",
                   help="store the last sample's velocities and instantaneous Psi_i")
    p.add_argument("--hessian-model", choices=("unstressed", "stressed"), default="unstressed",
                   help="the paper's unstressed H (default) or the full Hessian K with the "
                        "prestress term, whose exact small-B limit only Stokes drag samples "
                        "exactly (Gamma commutes with K)")
    p.add_argument("--rtol", type=float, default=1e-10, help="CG tolerance (default 1e-10)")
    p.add_argument("--checkpoint", help="checkpoint file (default FILE-stem.<model>-exact.ckpt.h5)")
    p.add_argument("--checkpoint-every", type=float, default=600.0,
                   help="seconds between checkpoints (default 600)")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint")
    p.add_argument("--force", action="store_true", help="replace existing results")
    p.set_defaults(func=_run_sample)


def _run_sample(args, comm, logger):
    from .errors import InputError
    from .exact import EXIT_INTERRUPTED, ExactConfig, run_exact

    eta_s, eta_n = (args.eta, args.eta) if args.eta is not None else (args.eta_s, args.eta_n)
    if args.checkpoint_every <= 0:
        raise InputError("--checkpoint-every must be positive (seconds)")
    config = ExactConfig(model=args.model, samples=args.samples, B=args.B, eta_s=eta_s,
                         eta_n=eta_n, eta_t=args.eta_t, seed=args.seed,
                         observe=tuple(x for x in args.observe.split(",") if x),
                         q_max=args.q_max, sv_shells=args.sv_shells,
                         sv_per_bin=args.sv_per_bin, rtol=args.rtol,
                         expected_sv=args.expected_sv, snapshot=args.snapshot,
                         hessian_model=args.hessian_model)
    result = run_exact(comm, args.file, config, logger, resume=args.resume, force=args.force,
                       checkpoint=args.checkpoint, checkpoint_every=args.checkpoint_every,
                       command=args.command_line)
    if result is None:
        return EXIT_INTERRUPTED
    a = result["attrs"]
    logger.info("sample: %d samples in %.1f s (%.3g s each, CG iterations %.1f on average); "
                "wrote /results/%s/exact to %s", args.samples, a["wall_seconds"],
                a["seconds_per_sample"], a["cg_iterations_mean"], args.model, args.file)
    return 0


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
    p.set_defaults(func=_run_run)


def _run_run(args, comm, logger):
    from .errors import InputError
    from .job import defaults_toml, load_job, run_job

    if args.print_defaults:
        if comm.Get_rank() == 0:
            print(defaults_toml())
        return 0
    if not args.job:
        raise InputError("give a job file (or --print-defaults)")
    job = load_job(args.job)
    if args.seed is not None:
        if args.seed < 0:
            raise InputError(f"--seed must be non-negative, got {args.seed}")
        job["job"]["seed"] = args.seed
    path = run_job(comm, job, logger, resume=args.resume, force=args.force,
                   folder=args.output_dir, command=args.command_line)
    if path is None:
        from .job import INTERRUPTED

        return INTERRUPTED
    logger.info("job: done, %s", path)
    return 0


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
    return 0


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
    from .export import export_file

    out = export_file(comm, args.file, args.format, modes=args.mode, results=args.results,
                      out=args.out, force=args.force)
    logger.info("wrote %s", out)
    return 0


# granmpi.md.OBSERVABLES, spelled out so that the parser does not import PETSc
OBSERVABLES = ("modes", "energy", "sv", "psi")


def _run_md(args, comm, logger):
    from .errors import InputError
    from .md import EXIT_INTERRUPTED, MDConfig, run_md

    eta_s, eta_n = (args.eta, args.eta) if args.eta is not None else (args.eta_s, args.eta_n)
    observe = tuple(x for x in args.observe.split(",") if x)
    if args.checkpoint_every <= 0:
        raise InputError("--checkpoint-every must be positive (seconds)")
    config = MDConfig(model=args.model, dt=args.dt, steps=args.steps, equil=args.equil,
                      B=args.B, eta_s=eta_s, eta_n=eta_n, eta_t=args.eta_t, seed=args.seed,
                      sample_every=args.sample_every, sv_every=args.sv_every,
                      psi_every=args.psi_every, observe=observe, q_max=args.q_max,
                      sv_shells=args.sv_shells, sv_per_bin=args.sv_per_bin,
                      snapshot_every=args.snapshot_every, open_threshold=args.open_threshold,
                      remove_mean_force=False if args.raw_noise else None,
                      hessian=args.hessian, hessian_model=args.hessian_model,
                      dynamics=args.dynamics)
    result = run_md(comm, args.file, config, logger, resume=args.resume, force=args.force,
                    checkpoint=args.checkpoint, snapshots=args.snapshots,
                    checkpoint_every=args.checkpoint_every, command=args.command_line)
    if result is None:
        return EXIT_INTERRUPTED
    a = result["attrs"]
    logger.info("md: %d steps in %.1f s; contacts opened %.3g; wrote /results/%s/%s to %s",
                a["equil_steps"] + a["production_steps"], a["wall_seconds"],
                a["contacts_opened_fraction"], args.model,
                "md" if args.dynamics == "linear" else "nonlinear", args.file)
    return 0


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
    return parser


def _run_pack(args, comm, logger):
    from .errors import InputError
    from .io import check_output_path, write_packing
    from .packing import make_packing, prepare_packing

    check_output_path(comm, args.output, args.force)
    common = dict(ftol=args.ftol, min_contacts=args.min_contacts, diameter=args.diameter,
                  spring_constant=args.spring_constant, mass=args.mass,
                  max_iter=args.max_iter, logger=logger)
    if args.source:
        if args.n is not None:
            raise InputError("-n and --from exclude each other: an import brings its own N")
        positions, box = _read_on_root(comm, args.source, args.box)
        logger.info("imported %d particles from %s, box %s", len(positions), args.source, box)
        packing = prepare_packing(comm, positions, box, relax=args.relax, **common)
    else:
        if args.n is None:
            raise InputError("give -n N (the number of spheres) or --from FILE")
        if args.box is not None or args.relax:
            raise InputError("--box and --relax apply only to --from imports")
        packing = make_packing(comm, args.n, args.phi, args.seed, **common)
    _report(logger, packing)
    write_packing(comm, args.output, packing, force=args.force, command=args.command_line)
    logger.info("wrote %s", args.output)
    return 0


def _read_on_root(comm, path, box):
    """Read an import file on rank 0 and broadcast it, errors included."""
    from .errors import InputError
    from .importers import read_configuration

    result = None
    if comm.Get_rank() == 0:
        try:
            result = read_configuration(path, box=box)
        except InputError as exc:
            result = exc
    result = comm.bcast(result, root=0)
    if isinstance(result, InputError):
        raise result
    return result


def _report(logger, packing):
    a = packing.attrs
    logger.info("packing: N = %d (of %d; %d rattlers removed), phi = %.4f", packing.n,
                a["n_initial"], a["n_rattlers"], a["phi_final"])
    logger.info("  z = %.4f   pressure = %.6e   energy/particle = %.6e", a["z"], a["pressure"],
                a["energy_per_particle"])
    logger.info("  largest force = %.3e   Q6 = %.4f   minimisation: %d iterations, %.1f s",
                a["max_force"], a["q6"], a["minimization_iterations"],
                a["minimization_seconds"])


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


def main(argv=None):
    """Run the command line; returns the exit status (0 ok, 2 bad input)."""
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
    _init_petsc(extra)
    args.command_line = shlex.join(["granmpi", *(sys.argv[1:] if argv is None else argv)])
    from mpi4py import MPI

    from .errors import GranmpiError
    from .log import get_logger
    from .parallel import abort_on_error

    comm = MPI.COMM_WORLD
    logger = get_logger(comm)
    with abort_on_error(comm):
        try:
            return args.func(args, comm, logger)
        except GranmpiError as exc:
            if comm.Get_rank() == 0:
                print(f"granmpi {args.command}: error: {exc}", file=sys.stderr)
            return 2

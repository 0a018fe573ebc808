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


def build_parser():
    parser = argparse.ArgumentParser(
        prog="granmpi",
        description="Noisy vibrations of jammed granular packings with PETSc, SLEPc and MPI. "
                    "Run under mpirun for more than one rank.")
    parser.add_argument("--version", action="version", version=f"granmpi {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    _add_pack(sub)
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


def main(argv=None):
    """Run the command line; returns the exit status (0 ok, 2 bad input)."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help, --version, or an argparse error
        return exc.code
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

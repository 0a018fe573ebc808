"""granmpi's stages as library calls: pack, modes, md (linear or nonlinear), sample,
consolidate (on rank 0: the file and two flags, no config), and the fold that ends
every writing command (:func:`fold`).

Each takes the communicator first, then its typed config (``PackConfig``,
``ModesConfig``, ``MDConfig``, ``ExactConfig``, all generated from
:mod:`granmpi.params`), writes its result to the granmpi file and returns it.
The command line (:mod:`granmpi.cli`) and ``granmpi run`` (:mod:`granmpi.job`)
both call these; ``command`` is what the file records as the command that made
it (the true command line, or the ``granmpi run`` command of a job). A stage
adds its group without copying the file (generation files,
``docs/schema.md``); the command line, and a job at its end, then call
:func:`fold` once, so the file they leave is self-contained.

A config's ``petsc_options`` (JSON text: name -> value) are in PETSc's options
database while the stage runs and only then (:func:`petsc_options`); an md or
exact run records them in its results (attribute ``petsc_options``), modes in
``/modes`` settings (``petsc_options``).
"""

import functools
import json
import os
import time
import traceback
from contextlib import contextmanager

from .errors import ConvergenceError, InputError
from .params import SPEC, check_value, default

__all__ = ["pack", "modes", "md", "sample", "consolidate", "fold", "petsc_options"]

_CHECKPOINT_EVERY = default("checkpoint_every")  # seconds, the command line's default


def _releasing(stage):
    """A stage that raises leaves no PETSc object alive.

    Its objects are destroyed on the way out (``with`` blocks and
    :class:`~granmpi.operators.Destroyable`); what the frames of the traceback
    still hold (the locals of every function the error passed through) is
    dropped here, while PETSc is up. Held by the traceback instead, they would
    live as long as the error, that is, for an error escaping a script, until
    the interpreter exits, after PETSc has finalised.
    """
    @functools.wraps(stage)
    def run(*args, **kwargs):
        try:
            return stage(*args, **kwargs)
        except BaseException as exc:
            seen = set()
            while exc is not None and id(exc) not in seen:
                seen.add(id(exc))
                traceback.clear_frames(exc.__traceback__)
                exc = exc.__cause__ or exc.__context__
            raise

    return run


def _petsc_value(value):
    if value is True or value is None:
        return None  # a flag: true in a job file, null when recorded from a command line
    if value is False:
        return "false"
    return repr(value) if isinstance(value, float) else str(value)


@contextmanager
def petsc_options(text):
    """Insert the options of ``text`` (JSON: name -> value) for the duration of the block.

    Options already set to the same value (the command line's) are left alone;
    the others are restored or removed afterwards, so a job's stage options do
    not reach the next stage.
    """
    options = {k: _petsc_value(v) for k, v in json.loads(text or "{}").items()}
    if not options:
        yield
        return
    from petsc4py import PETSc

    db = PETSc.Options()
    before = db.getAll()
    changed = [k for k, v in options.items() if k not in before or before[k] != v]
    for key in changed:
        db.setValue(key, options[key])
    try:
        yield
    finally:
        for key in changed:
            if key in before:
                db.setValue(key, before[key])
            else:
                db.delValue(key)


# ---------------------------------------------------------------- pack

@_releasing
def pack(comm, config, output, logger, force=False, command=None):
    """Make (``config.n``) or import (``config.source``) a packing and write ``output``."""
    from .io.hdf5 import check_output_path, write_packing
    from .packing import make_packing, prepare_packing

    config.check()
    check_output_path(comm, output, force)
    common = dict(ftol=config.ftol, min_contacts=config.min_contacts,
                  diameter=config.diameter, spring_constant=config.spring_constant,
                  mass=config.mass, max_iter=config.max_iter, logger=logger)
    if config.source:
        positions, box = _read_on_root(comm, config.source, list(config.box) or None)
        logger.info("imported %d particles from %s, box %s", len(positions), config.source,
                    box)
        packing = prepare_packing(comm, positions, box, relax=config.relax, **common)
    else:
        packing = make_packing(comm, config.n, config.phi, config.seed, **common)
    _report(logger, packing)
    write_packing(comm, output, packing, force=force, command=command)
    logger.info("wrote %s", output)
    return packing


def _read_on_root(comm, path, box):
    """Read an import file on rank 0 and broadcast it, errors included."""
    from .io.importers import read_configuration

    return _on_root(comm, lambda: read_configuration(path, box=box))


def _report(logger, packing):
    a = packing.attrs
    logger.info("packing: N = %d (of %d; %d rattlers removed), phi = %.4f", packing.n,
                a["n_initial"], a["n_rattlers"], a["phi_final"])
    logger.info("  z = %.4f   pressure = %.6e   energy/particle = %.6e", a["z"], a["pressure"],
                a["energy_per_particle"])
    logger.info("  largest force = %.3e   Q6 = %.4f   minimisation: %d iterations, %.1f s",
                a["max_force"], a["q6"], a["minimization_iterations"],
                a["minimization_seconds"])


# ---------------------------------------------------------------- modes

@_releasing
def modes(comm, path, config, logger, force=False, command=None):
    """Add /modes (and /elastic unless ``config.elastic`` is False) to ``path``.

    /elastic holds the unstressed network's moduli (:func:`~granmpi.elastic.elastic_moduli`
    of H); with the stressed Hessian model also K's isotropic sound speeds from its
    wave tensor (:func:`~granmpi.elastic.wave_speeds`), as the attributes
    ``c_L_stressed``, ``c_T_stressed``, ``rho_c_L2_stressed``, ``rho_c_T2_stressed``,
    ``cg_rtol_stressed`` and the dataset ``cg_iterations_stressed`` (9,); if those CG
    solves do not converge, a warning is logged and only H's moduli are written.

    Returns the :class:`~granmpi.modes.Modes`; when fewer pairs converge than
    asked, the converged ones are stored and the ConvergenceError raised.
    """
    from .elastic import STRESSED_ELASTIC, elastic_moduli, wave_speeds
    from .io.hdf5 import check_group_free, read_packing, write_modes
    from .modes import lowest_modes
    from .operators import assemble_hessian, destroying

    config.check()
    packing = read_packing(comm, path)
    check_group_free(comm, path, ["modes"] + (["elastic"] if config.elastic else []), force)
    start = time.perf_counter()
    stressed = config.hessian_model == "stressed"
    with petsc_options(config.petsc_options), \
            destroying(assemble_hessian(packing, stressed=stressed)) as H:
        logger.info("Hessian (%s): 3N = %d, %d contacts; method %s", config.hessian_model,
                    3 * packing.n, packing.n_contacts, config.method)
        failure = None
        try:
            found = lowest_modes(comm, H, config.nev, method=config.method, tol=config.tol,
                                 max_it=config.max_it, keep_vectors=config.store_vectors,
                                 positions=packing.positions, box=packing.box,
                                 logger=logger)
        except ConvergenceError as exc:
            if not hasattr(exc, "modes"):
                raise
            found, failure = exc.modes, exc
        found.settings["seconds"] = time.perf_counter() - start
        found.settings["petsc_options"] = json.loads(config.petsc_options)
        moduli = None
        if config.elastic and not failure:
            if stressed:
                with destroying(assemble_hessian(packing)) as H0:
                    moduli = elastic_moduli(packing, H0)
                try:  # K's own sound speeds, beside H's moduli
                    waves = wave_speeds(packing, H)
                    moduli.update({f"{key}_stressed": waves[key] for key in STRESSED_ELASTIC})
                except ConvergenceError as exc:  # the modes and H's moduli are still written
                    logger.warning("elastic: no stressed sound speeds: %s", exc)
            else:
                moduli = elastic_moduli(packing, H)
    write_modes(comm, path, found, moduli, store_vectors=config.store_vectors,
                command=command, hessian=config.hessian_model)
    if len(found.eigenvalues):
        logger.info("modes (%s): %d pairs, lambda %.6e .. %.6e, largest residual %.2e, %.1f s",
                    found.method, len(found.eigenvalues), found.eigenvalues[0],
                    found.eigenvalues[-1], found.residuals.max(), found.settings["seconds"])
    if moduli:
        logger.info("elastic: K = %.6f, G = %.6f, c_L = %.6f, c_T = %.6f", moduli["bulk_modulus"],
                    moduli["shear_modulus"], moduli["c_L"], moduli["c_T"])
    if moduli and "c_L_stressed" in moduli:
        logger.info("elastic (stressed wave tensor): c_L = %.6f, c_T = %.6f, %d CG iterations",
                    moduli["c_L_stressed"], moduli["c_T_stressed"],
                    int(sum(moduli["cg_iterations_stressed"])))
    if failure:
        raise failure  # the converged pairs are stored
    logger.info("updated %s", path)
    return found


# ---------------------------------------------------------------- md, sample

def _positive_interval(checkpoint_every):
    p = next(p for p in SPEC if p.name == "checkpoint_every")
    check_value(p, checkpoint_every, p.option)


@_releasing
def md(comm, path, config, logger, resume=False, force=False, checkpoint=None,
       snapshots=None, checkpoint_every=_CHECKPOINT_EVERY, command=None, stop_at=None):
    """Run (or resume) md on ``path`` (``config.dynamics`` linear or nonlinear).

    Returns the results, or None when a signal stopped it after its checkpoint.
    """
    from .dynamics import run_md

    _positive_interval(checkpoint_every)
    with petsc_options(config.petsc_options):
        result = run_md(comm, path, config, logger, resume=resume, force=force,
                        checkpoint=checkpoint, snapshots=snapshots,
                        checkpoint_every=checkpoint_every, command=command, stop_at=stop_at)
    if result is not None:
        a = result["attrs"]
        logger.info("md: %d steps in %.1f s; contacts opened %.3g; wrote /results/%s/%s to %s",
                    a["equil_steps"] + a["production_steps"], a["wall_seconds"],
                    a["contacts_opened_fraction"], config.model,
                    "md" if config.dynamics == "linear" else "nonlinear", path)
    return result


@_releasing
def sample(comm, path, config, logger, resume=False, force=False, checkpoint=None,
           checkpoint_every=_CHECKPOINT_EVERY, command=None, stop_at=None):
    """Exact steady-state sampling on ``path``; the results, or None if stopped by a signal."""
    from .exact import run_exact

    _positive_interval(checkpoint_every)
    with petsc_options(config.petsc_options):
        result = run_exact(comm, path, config, logger, resume=resume, force=force,
                           checkpoint=checkpoint, checkpoint_every=checkpoint_every,
                           command=command, stop_at=stop_at)
    if result is not None:
        a = result["attrs"]
        logger.info("sample: %d samples in %.1f s (%.3g s each, CG iterations %.1f on "
                    "average); wrote /results/%s/exact to %s", config.samples,
                    a["wall_seconds"], a["seconds_per_sample"], a["cg_iterations_mean"],
                    config.model, path)
    return result


# ---------------------------------------------------------------- consolidate

def _on_root(comm, fn):
    """``fn()`` on rank 0, its result (or its InputError, raised) on every rank."""
    result = None
    if comm.Get_rank() == 0:
        try:
            result = fn()
        except InputError as exc:
            result = exc
    result = comm.bcast(result, root=0)
    if isinstance(result, InputError):
        raise result
    return result


def _log_kept(logger, report):
    for name, why in sorted(report["kept"].items()):
        logger.info("  kept %s: %s", name, why)


def consolidate(comm, path, logger, prune=False, dry_run=False):
    """Fold the generation files of ``path`` into it and remove the unneeded ones.

    :func:`granmpi.io.generations.consolidate_file` on rank 0 (the others wait; an
    error is raised on every rank); returns its report on every rank.
    """
    from .io.generations import consolidate_file

    report = _on_root(comm, lambda: consolidate_file(path, prune=prune, dry_run=dry_run))
    would = "would be " if dry_run else ""
    if not prune:
        count = len(report["folded"])
        logger.info("%s: %d generation file%s %sfolded in", path, count,
                    "" if count == 1 else "s", would)
    for name in report["removed"]:
        logger.info("  %sremoved %s", would, name)
    _log_kept(logger, report)
    if not dry_run and not prune:
        logger.info("%s is self-contained", path)
    return report


def fold(comm, path, logger):
    """End a command that wrote ``path``: fold its generation files in, remove them.

    :func:`granmpi.io.generations.consolidate_file` on rank 0 (a temporary and a
    rename: a kill leaves the file as the command's last write left it, or
    folded), timed; collective. Returns the report with ``seconds`` (the fold's
    wall time) and ``bytes`` (the folded file's size) added.
    """
    from .io.generations import consolidate_file

    def run():
        start = time.perf_counter()
        report = consolidate_file(path)
        return dict(report, seconds=time.perf_counter() - start,
                    bytes=os.path.getsize(path))

    report = _on_root(comm, run)
    count, removed = len(report["folded"]), len(report["removed"])
    if count or removed:
        logger.info("%s: self-contained (%d generation file%s folded in, %d removed; %.1f "
                    "MiB in %.3g s)", path, count, "" if count == 1 else "s", removed,
                    report["bytes"] / 2**20, report["seconds"])
    _log_kept(logger, report)
    return report

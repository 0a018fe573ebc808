"""``granmpi md``: the linearised noisy dynamics of a packing, observed as it runs.

One run integrates ``m u'' + Gamma u' + H u = F^R`` with DPD-VV
(:class:`~granmpi.dynamics.Integrator`) from u = v = 0: ``equil`` steps of
equilibration, then ``steps`` steps of production in which, every
``sample_every`` steps, the observables the job asks for are accumulated
(:mod:`granmpi.observables`): K_l of the stored modes ('modes'), kinetic and
potential energy per particle ('energy'), S_v(q) ('sv'), Psi_i ('psi'). The
contact-opening check runs at every sample whatever is asked: the linear
model holds only while no contact opens. Velocity (and Psi) snapshots go to a
separate file every ``snapshot_every`` production steps.

Before running it knows the stability limit of dt (refusing a dt beyond it),
warns when dt is stable but inaccurate (omega_max dt > 0.5), and computes the
slowest relaxation time of the stored modes (:func:`granmpi.theory.relaxation_time`):
``equil = -1`` means five of them; a run whose equilibration is shorter than
three says so in its log and in its results (``equilibrated`` = False).

Checkpoints (the loop, the vote, the signals and resume are
:class:`granmpi.dynamics.runs.Run`'s; a tick is one step). Every ``checkpoint_every``
seconds of wall time, on SIGTERM or
SIGUSR1 (checked every ``CHECK_EVERY`` steps, collectively), the state (u, v,
the random force, step, every accumulator, the contact-opening record, the
snapshot count) is written atomically to the checkpoint file. A signal ends
the run there with status ``EXIT_INTERRUPTED``; ``resume=True`` continues
from the last checkpoint (after SIGKILL too) and ends bitwise equal to an
uninterrupted run on the same rank count (on another rank count, equal to
rounding). The checkpoint is removed when the results are written.

The products with H are matrix-free by default
(:func:`~granmpi.operators.contact_hessian`, ``hessian="contacts"``): the
assembled matrix is not needed for time stepping, and is not built.

Results: ``/results/<model>/md/`` of the packing file (see ``docs/schema.md``).

Model choices (``docs/nonlinear.md``): ``hessian_model="stressed"`` time-steps
with the full Hessian K (prestress kept; normal dashpots then a separate
matrix), and ``dynamics="nonlinear"`` runs eq. 1 itself through
:class:`granmpi.dynamics.nonlinear.NonlinearRun` (this class with another
integrator and observers; results in ``/results/<model>/nonlinear/``);
:func:`granmpi.dynamics.run_md` picks the one ``dynamics`` names.
"""

import math
import os
from dataclasses import asdict

import numpy as np

from ..config import MDConfig
from ..errors import InputError
from ..io.hdf5 import (atomic_h5, check_checkpoint, check_group_free, check_same_config,
                       h5_open, read_modes_for, read_modes_hessian, read_packing, write_group)
from ..io.schema import snapshot_attrs
from ..params import (DYNAMICS, EXIT_INTERRUPTED, HESSIAN_MODELS, HESSIANS, checkpoint_path,
                      snapshot_path)
from ..observables import OBSERVABLES, Observers
from ..operators import assemble_hessian, contact_hessian, damping_operator, require_rigid
from ..theory import relaxation_time
from .integrator import Integrator, largest_eigenvalue, limit_from_spectrum
from .runs import Run, put_rows, read_data

__all__ = ["MDConfig", "MDRun", "OBSERVABLES", "HESSIANS", "HESSIAN_MODELS",
           "DYNAMICS", "EXIT_INTERRUPTED", "checkpoint_path", "snapshot_path"]

CHECK_EVERY = 100          # steps between collective checks for signals and checkpoint time
EQUIL_TAUS, WARN_TAUS = 5.0, 3.0
INACCURATE_OMEGA_DT = 0.5  # warn above this omega_max dt
# HESSIANS: "contacts" is operators.contact_hessian, products straight from the
# contacts (faster per product than the assembled matrix: docs/benchmarks/md.md);
# "assembled" the aij matrix of operators.assemble_hessian.
# DYNAMICS: "nonlinear" is eq. 1 itself (granmpi.dynamics.nonlinear).


def _slowest_time(comm, config, packing, eigenvalues, vectors, damping, H, logger):
    """(per-mode relaxation times or None, the slowest, how it was found)."""
    m, k = packing.attrs["mass"], packing.attrs["spring_constant"]
    if eigenvalues is None or not len(eigenvalues):
        if config.model == "stokes":
            return None, m / config.eta_s, "m / eta_s (no stored modes)"
        return None, None, "unknown (no /modes)"
    lam = np.asarray(eigenvalues, dtype=np.float64)
    if config.model == "tangential" or damping.matrix is not None:
        if vectors is None and config.model != "tangential":  # stressed K, normal dashpots
            gam = config.eta_n * lam / k + (config.eta_s if config.model == "mixed" else 0)
            how = "stored eigenvalues as if Gamma commuted with K (no stored vectors)"
        elif vectors is None:
            gam = config.eta_n * lam / k  # normal dashpots only: an upper bound of the time
            how = "stored eigenvalues, normal dashpots only (no stored vectors)"
        else:  # Rayleigh quotients e^T Gamma e: Gamma does not commute with H
            e, out = H.createVecs()
            gam = np.empty(len(lam))
            for i, row in enumerate(vectors):
                e.setArray(row)
                damping.mult(H, e, out)
                gam[i] = comm.allreduce(float(row @ out.getArray(readonly=True)))
            e.destroy()
            out.destroy()
            how = "Rayleigh quotients e_l^T Gamma e_l of the stored modes (an estimate)"
    else:
        gam = {"stokes": config.eta_s + 0 * lam, "normal": config.eta_n * lam / k,
               "mixed": config.eta_s + config.eta_n * lam / k}[config.model]
        how = "stored modes, exact for commuting damping"
    taus = relaxation_time(lam, gam, m)
    slowest = float(np.max(taus))
    if config.model == "stokes":
        slowest = max(slowest, m / config.eta_s)
    return taus, slowest, how


class MDRun(Run):
    """One md run on one file: set-up, the loop, checkpoints, results (collective).

    The tick is one DPD-VV step; the loop, checkpoint vote, signals and
    resume are :class:`granmpi.dynamics.runs.Run`'s. ``extra_observables``: callables
    of a :class:`granmpi.observables.Setup` returning more observables
    (:class:`granmpi.observables.Observable`), sampled, checkpointed and
    written with the built-in ones.
    """

    OWNED = ("obs", "integ", "damping", "H")
    KIND = "md"  # results/<model>/<KIND>, FILE-stem.<model>-<KIND>.ckpt.h5
    LABEL, TICKS = "md", "steps"
    CHECK_EVERY = CHECK_EVERY
    FAULT_POINT = "md-loop"

    def __init__(self, comm, path, config, logger, resume, force, checkpoint, snapshots,
                 command, extra_observables=()):
        self.comm, self.path, self.config, self.logger = comm, path, config.check(), logger
        self.command = command
        self.extra_observables = tuple(extra_observables)
        self.group = f"results/{config.model}/{self.KIND}"
        self.ckpt = checkpoint or checkpoint_path(path, config.model, self.KIND)
        self.snap = (snapshots or snapshot_path(path, config.model, self.KIND)) \
            if config.snapshot_every else None
        self.packing = read_packing(comm, path)
        check_group_free(comm, path, [self.group], force)
        if config.model != "stokes":  # Stokes drag damps every direction
            require_rigid(self.packing, f"md with the {config.model} model")
        self._check_files(resume, force)
        self.eigenvalues, self.vectors = read_modes_for(comm, path, self.packing,
                                                        config.observe)
        self.modes_hessian = read_modes_hessian(comm, path)

    def _check_files(self, resume, force):
        check_checkpoint(self.comm, self.ckpt, resume, force, kind=self.KIND, snapshots=self.snap)
        self.resume = resume
        if self.snap and not resume:
            snap_exists = self.comm.bcast(os.path.exists(self.snap) if self.comm.Get_rank()
                                          == 0 else None, root=0)
            if snap_exists and not force:
                raise InputError(f"snapshot file {self.snap} exists; pass --force to "
                                 "overwrite it")

    # -- set-up

    def prepare(self):
        c, p, log = self.config, self.packing, self.logger
        m = p.attrs["mass"]
        stressed = c.hessian_model == "stressed"
        self.H = (contact_hessian if c.hessian == "contacts" else assemble_hessian)(
            p, stressed=stressed)
        if self.modes_hessian is not None and self.modes_hessian != c.hessian_model \
                and self.eigenvalues is not None:
            log.warning("warning: the stored modes are those of the %s Hessian, this run's H "
                        "is %s: K_l is projected on modes that are not the run's, and the "
                        "relaxation times are estimates (granmpi modes --hessian-model %s "
                        "--force)", self.modes_hessian, c.hessian_model, c.hessian_model)
        self.damping = damping_operator(c.model, self.H, p, eta_s=c.eta_s, eta_n=c.eta_n,
                                        eta_t=c.eta_t)
        lam_max = max(largest_eigenvalue(self.H, "granmpi_stability_hessian_"), 0.0)
        if self.damping.matrix is None:
            limit = limit_from_spectrum(m, lam_max, self.damping.scale,
                                        self.damping.hessian_factor)
        else:
            g_max = max(largest_eigenvalue(self.damping.matrix, "granmpi_stability_damping_"),
                        0.0)
            limit = limit_from_spectrum(m, lam_max, self.damping.scale, gamma_max=g_max)
        self.omega_dt = math.sqrt(lam_max / m) * c.dt
        self.limit = limit
        self.integ = self._integrator(limit)
        if self.omega_dt > INACCURATE_OMEGA_DT:
            log.warning("warning: dt = %g is stable (limit %.4g) but inaccurate: omega_max dt "
                        "= %.3f > %.1f; the stiffest modes are integrated with a large error",
                        c.dt, limit, self.omega_dt, INACCURATE_OMEGA_DT)
        self.taus, self.tau, how = _slowest_time(self.comm, c, p, self.eigenvalues,
                                                 self.vectors, self.damping, self.H, log)
        if c.equil == -1:
            if self.tau is None:
                raise InputError(f"the {c.model} model needs the stored eigenvalues (granmpi "
                                 "modes) to know its slowest relaxation time; or give --equil")
            self.equil = int(math.ceil(EQUIL_TAUS * self.tau / c.dt))
        else:
            self.equil = c.equil
        self.total = self.equil + c.steps
        self.obs = self._observers()
        n_snap = c.steps // c.snapshot_every if c.snapshot_every else 0
        self.n_snap_total, self.n_snap = n_snap, 0
        self.wall = 0.0
        log.info("md: %s model, N = %d, dt = %g (stability limit %.4g, omega_max dt = %.3f), "
                 "B = %g, seed %d", c.model, p.n, c.dt, limit, self.omega_dt, c.B, c.seed)
        if self.tau is not None:
            log.info("  slowest relaxation time %.4g (%s): equilibration %d steps = %.2f of "
                     "it, production %d steps = %.2f", self.tau, how, self.equil,
                     self.equil * c.dt / self.tau, c.steps, c.steps * c.dt / self.tau)
            if self.equil * c.dt < WARN_TAUS * self.tau:
                log.warning("warning: equilibration of %.2f slowest relaxation times is too "
                            "short to equilibrate the slowest computed mode (tau = %.4g); "
                            "results are marked equilibrated = False",
                            self.equil * c.dt / self.tau, self.tau)
        if self.resume:
            self._restore()
        elif self.snap:
            self._create_snapshots()

    def _integrator(self, limit):
        c, p = self.config, self.packing
        return Integrator(self.H, self.damping, p.attrs["mass"], c.dt, c.B, c.seed, p.offset,
                          len(p.positions), c.remove_mean_force, limit=limit)

    def _observers(self):
        c = self.config
        return Observers(self.comm, self.packing, self.vectors, c.observe, c.q_max,
                         c.sv_shells, c.sv_per_bin, (c.sample_every, c.sv_every, c.psi_every),
                         potential=self.H if c.hessian_model == "stressed" else None,
                         extra=self.extra_observables)

    # -- the loop (granmpi.dynamics.runs.Run.loop)

    def position(self):
        return self.integ.step_count

    def advance(self):
        self.integ.step()
        since = self.integ.step_count - self.equil
        if since > 0:
            self.obs.sample(self.integ.u, self.integ.v, since)
            if self.snap and since % self.config.snapshot_every == 0:
                self._write_snapshot()

    def progress_note(self, s):
        return f"(step {s} of {self.total}, " + ("equilibration)" if s <= self.equil
                                                  else "production)")

    def stopped_message(self, why):
        return (f"md: stopped by {why} at step {self.integ.step_count} of {self.total}; "
                f"checkpoint {self.ckpt} written; continue with --resume")

    # -- checkpoints

    def write_checkpoint(self, wall):
        integ, p = self.integ, self.packing
        data, obs_rows = self.obs.state()
        attrs = dict(config=self.config.as_json(), step=integ.step_count, equil=self.equil,
                     wall_seconds=wall, n_snapshots=self.n_snap,
                     n_ranks=self.comm.Get_size())
        n_own = len(p.positions)
        rows = {"u": (integ.u.getArray().reshape(n_own, 3), p.n),
                "v": (integ.v.getArray().reshape(n_own, 3), p.n),
                "f_r": (integ.random_force().reshape(n_own, 3), p.n)}
        rows.update(obs_rows)
        write_group(self.comm, self.ckpt, "checkpoint", data=data, attrs=attrs, rows=rows,
                    new_file=True, command=self.command, kind=self.KIND)

    def _restore(self):
        p, c = self.packing, self.config
        lo, n_own = p.offset, len(p.positions)
        with h5_open(self.comm, self.ckpt, "r") as f:
            g = f["checkpoint"]
            check_same_config(self.ckpt, g.attrs["config"], c.as_json())
            if int(g.attrs["equil"]) != self.equil:
                raise InputError("--resume: the checkpoint's equilibration length differs")
            state = dict(u=g["u"][lo:lo + n_own], v=g["v"][lo:lo + n_own],
                         f_r=g["f_r"][lo:lo + n_own], step=int(g.attrs["step"]))
            data = read_data(g, "observers/")
            obs_rows = self.obs.read_rows(g)
            self.wall = float(g.attrs["wall_seconds"])
            self.n_snap = int(g.attrs["n_snapshots"])
            ranks = int(g.attrs["n_ranks"])
        self.integ.restore(state)
        self.obs.restore(data, obs_rows)
        if ranks != self.comm.Get_size():
            self.logger.warning("note: the checkpoint was written on %d ranks, this run has %d:"
                                " it continues equal to rounding, not bitwise", ranks,
                                self.comm.Get_size())
        self.logger.info("md: resumed at step %d of %d from %s", state["step"], self.total,
                         self.ckpt)

    # -- snapshots

    def _create_snapshots(self):
        n, count = self.packing.n, self.n_snap_total
        with atomic_h5(self.comm, self.snap) as f:
            f.attrs.update(snapshot_attrs(self.KIND))
            f.attrs["source"] = os.path.abspath(self.path)
            f.attrs["config"] = self.config.as_json()
            f.create_dataset("velocity", shape=(count, n, 3), dtype=np.float64)
            f.create_dataset("step", data=self.equil + self.config.snapshot_every
                             * np.arange(1, count + 1, dtype=np.int64))
            if self.obs.align is not None:
                f.create_dataset("psi", shape=(count, n), dtype=np.float64)

    def _write_snapshot(self):
        p, i = self.packing, self.n_snap
        lo, n_own = p.offset, len(p.positions)
        v = self.integ.v.getArray(readonly=True).reshape(n_own, 3)
        psi = self.obs.align.sample(self.integ.v) if self.obs.align is not None else None
        with h5_open(self.comm, self.snap, "r+") as f:
            put_rows(self.comm, f["velocity"], (i, slice(lo, lo + n_own)), v)
            if psi is not None:
                put_rows(self.comm, f["psi"], (i, slice(lo, lo + n_own)), psi)
        self.n_snap += 1

    # -- results

    def results(self):
        c, p, obs = self.config, self.packing, self.obs
        data, attrs, rows = obs.summary()
        if obs.modes is not None:
            data["mode_eigenvalues"] = self.eigenvalues
            if self.taus is not None:
                data["kinetic_energy_relaxation_time"] = self.taus
        u, v = self.integ.u.getArray(), self.integ.v.getArray()
        com = [np.abs(np.array(self.comm.allreduce(x.reshape(-1, 3).sum(axis=0)))).max() / p.n
               for x in (u, v)]
        tau = self.tau if self.tau is not None else float("nan")
        attrs.update({k: v for k, v in asdict(c).items()
                      if k not in ("observe", "remove_mean_force")})
        attrs.update(
            observe=",".join(c.observe), remove_mean_force=bool(self.integ.remove_mean_force),
            mass=p.attrs["mass"], spring_constant=p.attrs["spring_constant"],
            equil_steps=self.equil, production_steps=c.steps,
            relaxation_time=tau, equil_in_relaxation_times=self.equil * c.dt / tau,
            production_in_relaxation_times=c.steps * c.dt / tau,
            equilibrated=bool(self.equil * c.dt >= WARN_TAUS * tau),
            stability_limit=self.limit, omega_max_dt=self.omega_dt,
            center_of_mass_displacement=com[0], center_of_mass_velocity=com[1],
            wall_seconds=self.wall, n_ranks=self.comm.Get_size(),
            products_per_step=self.integ.products_per_step,
            snapshots=self.snap or "", n_snapshots=self.n_snap, command=self.command or "",
            modes_hessian_model=self.modes_hessian or "")
        obs.warn_if_open(self.logger, attrs, c.open_threshold, c.B)
        attrs["warnings"] = self.warnings.text()
        write_group(self.comm, self.path, self.group, data=data, attrs=attrs, rows=rows)
        if self.snap:
            with h5_open(self.comm, self.snap, "r+") as f:
                f.attrs["n_written"] = self.n_snap
        self.remove_checkpoint()
        return dict(data=data, attrs=attrs)

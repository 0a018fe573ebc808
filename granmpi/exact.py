"""``granmpi sample``: the steady state without time steps, and its expected values.

For the commuting models (stokes, normal, mixed), S independent steady-state
samples (u, v) come from :class:`~granmpi.sampling.ExactSampler` (one to three
CG solves each) and go through the same :class:`~granmpi.observables.Observers`
as ``granmpi md``, so ``/results/<model>/exact/`` has the same datasets as
``/results/<model>/md/``. Beside the estimates it writes the expected values:

- ``kinetic_energy_expected``: K_l = B / (2 gamma_l) for each stored mode;
- ``sv_expected`` on the ``sv_q`` grid: Stokes 3 B / (m eta_s); normal
  ``(B k / (m eta_n N)) sum_a w_a^H H^+ w_a`` and mixed ``(B / (m N)) sum_a
  w_a^H Gamma^-1 w_a`` with ``w_a = e_a exp(-i q.R)``, two real CG solves
  (cosine and sine parts) per wave vector and polarisation, averaged over
  each group's vectors (the same vectors the samples use). By default
  (``EXPECTED_SV_DEFAULT`` = 'lowest') only for the lowest shell |n|^2 = 1
  (18 solves in a cube: what the low-q collapse check needs; nan
  elsewhere), because the solves, not the samples, are the cost: every
  group ('all') is 6 solves for each of about 1000 wave vectors at N = 8000
  and q_max = 2 pi (hours on 2 ranks, against seconds for a few samples),
  the exact |n|^2 shells ('shells') 85 vectors there; 'none' skips them.
  The stage logs its own estimate (solves times the cost of one) before
  the rest of its solves run.

With ``snapshot=True`` the last sample's velocities and instantaneous Psi_i
(paper eq. 16) are stored as ``velocity_snapshot`` (N, 3) and
``psi_snapshot`` (N,): one steady-state snapshot, as in the paper's Fig. 2.

For 'tangential' damping Gamma does not commute with H: the stationary
covariance is the solution of the continuous Lyapunov equation, found densely
for small N (``DENSE_LYAPUNOV_N``) on the complement of the translations; the
samples are then drawn from it (a Cholesky factor) and the expected values are
read from it. That is the ground truth the dynamics must reproduce.

The run is a :class:`granmpi.dynamics.runs.Run` whose tick is one sample:
checkpoints (sample index and every accumulator) are written atomically
every ``checkpoint_every`` seconds and on SIGTERM/SIGUSR1; ``resume=True``
continues, bitwise on the same rank count.
"""

import math
import time
from dataclasses import asdict

import numpy as np

from .errors import ConvergenceError, InputError
from .io.hdf5 import (check_checkpoint, check_group_free, check_same_config, h5_open,
                      read_modes_for, read_modes_hessian, read_packing, write_group)
from .log import Progress
from .lyapunov import modal_lyapunov
from .noise import normal_forces
from .config import ExactConfig
from .observables import Observers
from .params import (EXIT_INTERRUPTED, EXPECTED_SV, EXPECTED_SV_DEFAULT, default,
                     checkpoint_path as _checkpoint_path)
from .operators import (assemble_hessian, cg_solver, damping_operator,
                        require_rigid, to_dense)
from .dynamics.runs import Estimate, Run, read_data
from .reduced import ReducedSampler, relative_change
from .sampling import COMMUTING_MODELS, ExactSampler
from .theory import kinetic_energy, kinetic_energy_felt, sv_stokes

__all__ = ["ExactConfig", "ExactRun", "run_exact", "expected_sv", "dense_lyapunov",
           "DENSE_LYAPUNOV_N", "EXIT_INTERRUPTED", "EXPECTED_SV", "EXPECTED_SV_DEFAULT"]

# particles: a dense Lyapunov solve of order 2 (3N - 3), O(N^3) time, 2 x 288 N^2 bytes;
# N = 2000 takes about half an hour and 2.3 GB on one core
DENSE_LYAPUNOV_N = 2000
# particles up to which --stressed-method auto takes the dense Lyapunov solve (N = 500: a
# minute on one core); the reduced method above
DENSE_STRESSED_AUTO = 500
# the reduced method's error estimate: the larger of this times the largest relative change
# of the checked values from n / 2 to n modes, and their largest share carried by the
# complement of V. Were the error to fall as 1/n or faster, the change alone would bound
# it; against the dense solution at N = 1000 it fell unevenly (the change was 0.65 to 0.76
# of the S_v error at n = 64 and 128), so twice the change; and against long DPD-VV at
# N = 16000 the change was 1 % where the error was 30 %: the complement's commuting
# covariance was wrong by 55 to 80 % of its share there (docs/stressed.md), so the share
# itself bounds the error.
ESTIMATE_FACTOR = 2.0


def checked_modes(stored, n):
    """How many of the ``stored`` lowest modes the reduced method's error estimate checks at
    n modes of K: all, unless every one lies in V but some not in the half solution's
    n / 2 (their change from n / 2 to n is the half's error, not the estimate of n's); then
    the lowest n / 2. Stored modes above n lie in both solutions' complement and stay
    checked (their complement share is part of the estimate)."""
    return n // 2 if n >= stored > n // 2 else stored


def checkpoint_path(path, model):
    return _checkpoint_path(path, model, "exact")


# ---------------------------------------------------------------- expected S_v

def _phases(positions, box, n_vec):
    arg = 2.0 * np.pi * (positions / np.asarray(box)) @ np.asarray(n_vec, dtype=np.float64)
    return np.cos(arg), np.sin(arg)


def _wave_columns(positions, box, n_vec):
    """The 6 real plane waves e_a cos(q.R), e_a sin(q.R) of one wave vector (3 n_own x 6)."""
    out = np.zeros((3 * len(positions), 6))
    for p, part in enumerate(_phases(positions, box, n_vec)):
        for a in range(3):
            out[a::3, 3 * p + a] = part
    return out


def expected_sv(packing, H, damping, B, waves, groups, rtol=default("rtol"), logger=None):
    """Exact S_v of each group in ``groups`` (others nan), commuting models (collective)."""
    m, k, n = packing.attrs["mass"], packing.attrs["spring_constant"], packing.n
    out = np.full(len(waves.q), np.nan)
    if damping.model == "stokes":
        out[:] = sv_stokes(B, m, damping.scale)
        return out
    if damping.model == "normal":
        op, scale = H, B * k / (m * damping.hessian_factor * k * n)
    else:  # mixed: Gamma = eta_s I + c H, no null space
        op = H.duplicate(copy=True)
        op.scale(damping.hessian_factor)
        op.shift(damping.scale)
        scale = B / (m * n)
    ksp = cg_solver(op, "granmpi_expected_", rtol)
    rhs, x = H.createVecs()
    done = 0
    total = int(sum(waves.counts[g] for g in groups))
    progress = Progress(logger, "expected S_v wave vectors", total=total) if logger else None
    # the work count: 6 solves per wave vector; the second solve's cost (the first sets
    # up the preconditioner) times the solves left, logged before they run
    estimate = Estimate(packing.comm, logger, "expected S_v", "CG solves")
    solves = 0
    try:
        for g in groups:
            acc = 0.0
            for nv in waves.n[waves.group == g]:
                for part in _phases(packing.positions, packing.box, nv):
                    for a in range(3):
                        w = np.zeros((len(part), 3))
                        w[:, a] = part
                        rhs.setArray(w.ravel())
                        x.set(0.0)
                        if solves == 1:
                            estimate.start()
                        ksp.solve(rhs, x)
                        solves += 1
                        if solves == 2 and 6 * total > 2:
                            estimate.first_done(6 * total - 2, 6 * total)
                        if ksp.getConvergedReason() <= 0:
                            raise ConvergenceError(
                                f"the expected-S_v CG solve did not converge (reason "
                                f"{ksp.getConvergedReason()}); try -granmpi_expected_pc_type")
                        acc += rhs.dot(x)
                done += 1
                if progress:
                    progress.update(done)
            out[g] = scale * acc / waves.counts[g]
    finally:
        for obj in (ksp, rhs, x) + ((op,) if op is not H else ()):
            obj.destroy()
    return out


# ---------------------------------------------------------------- dense Lyapunov

def dense_lyapunov(H_dense, gamma_dense, mass, B):
    """Stationary covariance of (u, v) on the complement of the translations.

    Returns (Q, S): Q (3N, 3N - 3) an orthonormal basis of the complement (the
    eigenvectors of H there, ascending), S (2 (3N - 3)) square the covariance
    of (Q^T u, Q^T v), from ``A S + S A^T + D = 0`` with the noise's mean
    removed (the translations are undamped in the tangential model, as in the
    normal one), solved in H's modes (:func:`granmpi.lyapunov.modal_lyapunov`).
    """
    n3 = len(H_dense)
    t = np.zeros((n3, 3))
    for a in range(3):
        t[a::3, a] = 1.0 / math.sqrt(n3 // 3)
    q_full, _ = np.linalg.qr(np.concatenate([t, np.eye(n3)], axis=1))
    Q = q_full[:, 3:n3]
    kappa, E = np.linalg.eigh(Q.T @ H_dense @ Q)
    Q = Q @ E
    S, _ = modal_lyapunov(kappa, Q.T @ gamma_dense @ Q, mass, B)
    return Q, S


class _DenseSampler:
    """Samples from a dense stationary covariance (tangential model, small N)."""

    def __init__(self, comm, packing, H, damping, B, seed):
        if packing.n > DENSE_LYAPUNOV_N:
            raise InputError(
                f"the {damping.model} model has no exact sampler beyond the dense Lyapunov "
                f"solve, limited to N <= {DENSE_LYAPUNOV_N} particles (this packing has "
                f"{packing.n}); use granmpi md")
        m = packing.attrs["mass"]
        h = to_dense(H)
        g = to_dense(damping.matrix) + damping.scale * np.eye(len(h))
        self.Q, self.S = dense_lyapunov(h, g, m, B)
        self.L = np.linalg.cholesky(self.S + 1e-14 * np.abs(self.S).max() * np.eye(len(self.S)))
        self.seed, self.r = seed, len(self.Q[0])
        # Stokes drag damps the translations: each is a mode of damping eta_s, so every
        # particle shares the velocity of covariance B / (m eta_s N) I along it
        self.v_translation = B / (m * damping.scale * packing.n) if damping.scale else 0.0
        self.u, self.v = H.createVecs()
        lo, hi = H.getOwnershipRange()
        self.rows = slice(lo, hi)
        self.iterations = []

    def sample(self, index):
        z = normal_forces(self.seed, index, np.arange(-(-2 * self.r // 3) + 1)).ravel()
        x = self.L @ z[:2 * self.r]
        v = self.Q @ x[self.r:]
        if self.v_translation:  # one velocity per axis, the same for every particle
            v += np.tile(math.sqrt(self.v_translation) * z[-3:], len(v) // 3)
        self.u.setArray((self.Q @ x[:self.r])[self.rows])
        self.v.setArray(v[self.rows])

    def sigma_vv(self):
        out = self.Q @ self.S[self.r:, self.r:] @ self.Q.T
        if self.v_translation:
            n = len(out) // 3
            out += self.v_translation * np.kron(np.ones((n, n)), np.eye(3))
        return out

    def destroy(self):
        for vec in (self.u, self.v):
            vec.destroy()


# ---------------------------------------------------------------- the run

METHOD_NAMES = {"commuting": "exact sampler (CG)", "dense": "dense Lyapunov",
                "reduced": "reduced Lyapunov"}

class ExactRun(Run):
    """One exact-sampling run on one file (collective).

    The tick is one sample; the loop, checkpoint vote, signals and resume
    are :class:`granmpi.dynamics.runs.Run`'s; ``extra_observables`` as in
    :class:`granmpi.dynamics.md.MDRun`.
    """

    OWNED = ("obs", "sampler", "damping", "H")
    LABEL, TICKS = "sample", "samples"
    PROGRESS = "samples"

    def __init__(self, comm, path, config, logger, resume, force, checkpoint, command,
                 extra_observables=()):
        self.comm, self.path, self.config, self.logger = comm, path, config.check(), logger
        self.command = command
        self.extra_observables = tuple(extra_observables)
        self.group = f"results/{config.model}/exact"
        self.ckpt = checkpoint or checkpoint_path(path, config.model)
        self.packing = read_packing(comm, path)
        check_group_free(comm, path, [self.group], force)
        require_rigid(self.packing, "exact sampling")
        check_checkpoint(comm, self.ckpt, resume, force, kind="exact")
        self.resume = resume
        self.eigenvalues, self.vectors = read_modes_for(comm, path, self.packing,
                                                        config.observe)
        stored = self.stored_hessian = read_modes_hessian(comm, path)
        if "modes" in config.observe and stored != config.hessian_model:
            raise InputError(
                f"{path} stores modes of the {stored} Hessian, and K_l of a "
                f"{config.hessian_model} run must be projected on the modes of its own: run "
                f"'granmpi modes {path} --hessian-model {config.hessian_model} --store-vectors "
                "--force', or leave 'modes' out of --observe")
        self.method = self._method()
        if self.method == "dense" and self.packing.n > DENSE_LYAPUNOV_N:
            raise InputError(
                f"the dense Lyapunov solve is limited to N <= {DENSE_LYAPUNOV_N} particles "
                f"(this packing has {self.packing.n}); use --stressed-method reduced"
                if config.hessian_model == "stressed" else
                f"the {config.model} model has no exact sampler beyond the dense Lyapunov "
                f"solve, limited to N <= {DENSE_LYAPUNOV_N} particles (this packing has "
                f"{self.packing.n}); use granmpi md")
        self.reduced = {}

    def _method(self):
        """'commuting', 'dense' or 'reduced': how this run's steady state is found."""
        c = self.config
        if c.model == "stokes" or (c.model in COMMUTING_MODELS and c.hessian_model != "stressed"):
            return "commuting"
        if c.hessian_model != "stressed":
            return "dense"  # tangential damping with H
        if c.stressed_method == "auto":
            return "dense" if self.packing.n <= DENSE_STRESSED_AUTO else "reduced"
        return c.stressed_method

    def prepare(self):
        c, p = self.config, self.packing
        start = time.perf_counter()
        stressed = c.hessian_model == "stressed"
        self.H = assemble_hessian(p, stressed=stressed)
        self.damping = damping_operator(c.model, self.H, p, eta_s=c.eta_s, eta_n=c.eta_n,
                                        eta_t=c.eta_t)
        self.obs = Observers(self.comm, p, self.vectors, c.observe, c.q_max, c.sv_shells,
                             c.sv_per_bin, (1, 1, 1), potential=self.H if stressed else None,
                             extra=self.extra_observables)
        need_u = self.need_u = bool({"energy", "contacts"} & set(c.observe))  # what reads u
        if self.method == "commuting":
            modes = None
            if stressed and need_u and self.vectors is not None \
                    and self.stored_hessian == "stressed":
                ReducedSampler.check_modes(p, self.eigenvalues)
                modes = (self.eigenvalues, self.vectors)  # K^(-1/2) exact on their span
            self.sampler = ExactSampler(p, self.H, self.damping, c.B, c.seed, c.rtol,
                                        need_u=need_u, modes=modes)
        elif self.method == "dense":
            self.sampler = _DenseSampler(self.comm, p, self.H, self.damping, c.B, c.seed)
        else:
            self.sampler = self._reduced_sampler()
        self.next, self.wall, self.total = 0, 0.0, c.samples
        # the operators and the sampler (the reduced method's modes of K and solves included)
        self.setup_seconds = time.perf_counter() - start
        self.logger.info("sample: %s model, N = %d, %d samples, B = %g, seed %d", c.model, p.n,
                         c.samples, c.B, c.seed)
        if self.resume:
            self._restore()

    def _reduced_sampler(self):
        """The reduced Lyapunov sampler on the fewest K modes (doubling) that meet reduced_tol."""
        from .modes import lowest_modes

        c, p = self.config, self.packing
        n_dofs = 3 * p.n
        gap = c.reduced_gap if c.reduced_relax > 0 else 0.0  # no dynamics, no chain
        stored = 0 if self.vectors is None else len(self.vectors)
        n = min(c.reduced_modes or max(64, 2 * stored), n_dofs - 3)
        columns = self._check_columns()
        while True:
            self._check_memory(n, stored)
            if stored >= n:
                kappa, vectors = self.eigenvalues[:n], self.vectors[:n]
            else:
                found = lowest_modes(self.comm, self.H, n, positions=p.positions, box=p.box,
                                     logger=self.logger)
                kappa, vectors = found.eigenvalues, found.vectors
                found = None
            sampler = ReducedSampler(p, self.H, self.damping, kappa, vectors, c.B, c.seed,
                                     eta_n=c.eta_n, eta_t=c.eta_t, rtol=c.rtol, need_u=self.need_u,
                                     relax_time=c.reduced_relax, relax_gap=gap)
            raw = sampler.quadratic(columns, complement=True)
            full, half, rest = (self._checked_values(x) for x in raw)
            checked = checked_modes(self._n_check_modes, n)
            parts = [max(ESTIMATE_FACTOR * relative_change(full[sel], half[sel]),
                         float(np.max(np.abs(rest[sel] / full[sel]), initial=0.0)))
                     for sel in (slice(0, checked), slice(-1, None))]  # K_l, S_v(q_1)
            estimate = max(parts)
            self.logger.info("sample: reduced Lyapunov on %d modes of K (kappa_n = %.4e): "
                             "estimated error %.2e (K_l of %d modes %.2e, S_v(q_1) %.2e; "
                             "--reduced-tol %g)", n, kappa[-1], estimate, checked, parts[0],
                             parts[1], c.reduced_tol)
            if estimate <= c.reduced_tol or n >= n_dofs - 3:
                break
            sampler.destroy()
            sampler = kappa = vectors = raw = None  # freed before the next n's modes
            if n >= c.reduced_max_modes:
                raise ConvergenceError(
                    f"--reduced-tol {c.reduced_tol:g} cannot be met with at most "
                    f"--reduced-max-modes {c.reduced_max_modes} modes of K: the estimate is "
                    f"{estimate:.3e} at n = {n}; raise --reduced-max-modes or --reduced-tol")
            n = min(2 * n, c.reduced_max_modes, n_dofs - 3)
        m = self._n_check_modes
        self._stored_quadratic = raw[0][:m], raw[1][:m]  # the stored modes': K_l needs them
        if checked < m:
            self.logger.warning("sample: the error estimate covers the lowest %d of the %d "
                                "stored modes (those on both n = %d and n / 2); the K_l of "
                                "the others has no estimate (their *_change is nan): store "
                                "at most n / 2 modes for an estimate of every one", checked,
                                m, n)
        self.reduced = dict(reduced_n=n, reduced_kappa_n=float(kappa[-1]),
                            reduced_checked_modes=checked,
                            reduced_error_estimate=estimate, reduced_tol=c.reduced_tol,
                            reduced_sampling="chain" if gap > 0 else "independent")
        return sampler

    def _check_memory(self, n, stored):
        """Refuse an n whose floor of memory (K's modes, then the sampler's blocks) exceeds
        what this node has free for each of its ranks (collective), before it starts."""
        from .modes import default_method
        from .modes.estimate import memory_floor
        from .parallel import available_bytes

        p, rows = self.packing, 3 * len(self.packing.positions)
        column = 8.0 * rows
        # the sampler: V (the modes' transpose) and G = Gamma^+ V, beside the modes found
        # here; before it the eigensolver, whose floor holds those modes too
        need = 2 * n * column
        if stored < n:
            method = default_method(3 * p.n, self.comm.Get_size(), n, True, True)
            need = max(need + n * column, memory_floor(method, n, 3 * p.n, rows))
        free = available_bytes(self.comm)
        gib = 2.0**30
        self.logger.info("sample: reduced Lyapunov on %d modes of K needs at least %.2f GiB a "
                         "rank; %.2f GiB free a rank", n, need / gib, free / gib)
        if need > free:
            raise InputError(
                f"the reduced method on n = {n} modes of K needs at least {need / gib:.2f} GiB "
                f"a rank (K's modes and the sampler's 3N x n blocks), {free / gib:.2f} GiB is "
                f"free a rank on this node: run on more ranks or nodes, or lower "
                f"--reduced-max-modes (or --reduced-modes)")

    def _check_columns(self):
        """The vectors whose expected values the error estimate follows: the stored modes and
        the plane waves of the lowest shell (this rank's rows, one column each)."""
        p = self.packing
        modes = [] if self.vectors is None else [np.asarray(self.vectors).T]
        self._n_check_modes = 0 if self.vectors is None else len(self.vectors)
        lowest = np.eye(3, dtype=np.int64)  # |n|^2 = 1
        waves = [_wave_columns(p.positions, p.box, nv) for nv in lowest]
        return np.hstack(modes + waves)

    def _checked_values(self, values):
        """(stored modes' values..., the lowest shell's summed S_v)."""
        m = self._n_check_modes
        return np.concatenate([values[:m], [values[m:].sum()]])

    # -- the loop (granmpi.dynamics.runs.Run.loop)

    def position(self):
        return self.next

    def advance(self):
        self.sampler.sample(self.next)
        self.next += 1
        self.obs.sample(self.sampler.u, self.sampler.v, self.next)

    def write_checkpoint(self, wall):
        data, rows = self.obs.state()
        attrs = dict(config=self.config.as_json(), next_sample=self.next, wall_seconds=wall,
                     n_ranks=self.comm.Get_size())
        chain = self.sampler.chain_state() if hasattr(self.sampler, "chain_state") else None
        if chain is not None:  # the chain's trajectory, to continue it bitwise
            n_own, n = len(self.packing.positions), self.packing.n
            rows.update({f"chain_{key}": (chain[key].reshape(n_own, 3), n)
                         for key in ("u", "v", "f_r")})
            attrs.update(chain_step=chain["step"], chain_sample=chain["sample"])
        write_group(self.comm, self.ckpt, "checkpoint", data=data, attrs=attrs, rows=rows,
                    new_file=True, command=self.command, kind="exact")

    def _restore(self):
        with h5_open(self.comm, self.ckpt, "r") as f:
            g = f["checkpoint"]
            check_same_config(self.ckpt, g.attrs["config"], self.config.as_json())
            data = read_data(g, "observers/")
            rows = self.obs.read_rows(g)
            self.next, self.wall = int(g.attrs["next_sample"]), float(g.attrs["wall_seconds"])
            chain = None
            if "chain_step" in g.attrs:
                lo, n_own = self.packing.offset, len(self.packing.positions)
                chain = {key: np.asarray(g[f"chain_{key}"][lo:lo + n_own]).ravel()
                         for key in ("u", "v", "f_r")}
                chain.update(step=int(g.attrs["chain_step"]),
                             sample=int(g.attrs["chain_sample"]))
        self.obs.restore(data, rows)
        if chain is not None:
            self.sampler.restore_chain(chain)
        self.logger.info("sample: resumed after %d samples from %s", self.next, self.ckpt)

    def results(self):
        c, p, obs = self.config, self.packing, self.obs
        data, attrs, rows = obs.summary()
        start = time.perf_counter()
        if obs.modes is not None:
            data["mode_eigenvalues"] = self.eigenvalues
            data["kinetic_energy_expected"] = self._expected_kinetic()
            if c.hessian_model == "stressed":
                data.update(self._theory_lines())
        if obs.sv is not None and c.expected_sv != "none":
            data["sv_expected"] = self._expected_sv()
        if c.snapshot:
            rows.update(self._snapshot())
        its = np.asarray(self.sampler.iterations, dtype=np.int64)
        attrs.update({k: v for k, v in asdict(c).items() if k != "observe"})
        attrs.update(observe=",".join(c.observe), mass=p.attrs["mass"],
                     spring_constant=p.attrs["spring_constant"], wall_seconds=self.wall,
                     expected_seconds=time.perf_counter() - start,
                     setup_seconds=self.setup_seconds,
                     seconds_per_sample=self.wall / c.samples, n_ranks=self.comm.Get_size(),
                     cg_iterations_mean=float(its.mean()) if len(its) else 0.0,
                     cg_iterations_max=int(its.max()) if len(its) else 0,
                     method=METHOD_NAMES[self.method], command=self.command or "")
        for key, value in self.reduced.items():
            (data if isinstance(value, np.ndarray) else attrs)[key] = value
        Observers.warn_if_open(self.logger, attrs, 1e-3, c.B)
        attrs["warnings"] = self.warnings.text()
        write_group(self.comm, self.path, self.group, data=data, attrs=attrs, rows=rows)
        self.remove_checkpoint()
        return dict(data=data, attrs=attrs)

    def _theory_lines(self):
        """The stored modes of K: the damping each feels, e^T Gamma e, and the two laws.

        ``kinetic_energy_felt`` is B / (2 e^T Gamma e), the per-mode law with the damping the
        mode feels; ``kinetic_energy_naive`` the paper's law evaluated with K's eigenvalues
        (B k / (2 eta_n kappa) for normal damping; nan for tangential, which has none).
        """
        c, p = self.config, self.packing
        felt = np.empty(len(self.eigenvalues))
        x, y = self.H.createVecs()
        try:
            for mode, e in enumerate(self.vectors):
                x.setArray(e)
                self.damping.mult(None, x, y)
                felt[mode] = x.dot(y)
        finally:
            x.destroy()
            y.destroy()
        naive = (kinetic_energy(c.model, self.eigenvalues, c.B, c.eta_s, c.eta_n,
                                p.attrs["spring_constant"]) if c.model in COMMUTING_MODELS
                 else np.full(len(felt), np.nan))
        return dict(mode_damping_felt=felt, kinetic_energy_felt=kinetic_energy_felt(felt, c.B),
                    kinetic_energy_naive=naive)

    def _snapshot(self):
        """Rows of the last sample's velocity and instantaneous Psi_i (collective)."""
        from .observables import PsiCalculator

        v, n = self.sampler.v, self.packing.n
        if self.obs.align is not None:
            psi = self.obs.align.sample(v)
        else:
            with PsiCalculator(self.packing) as align:
                psi = align.sample(v)
        velocity = np.array(v.getArray(readonly=True)).reshape(-1, 3)
        return dict(velocity_snapshot=(velocity, n), psi_snapshot=(psi, n))

    def _expected_kinetic(self):
        c, p = self.config, self.packing
        if self.method == "commuting":
            return kinetic_energy(c.model, self.eigenvalues, c.B, c.eta_s, c.eta_n,
                                  p.attrs["spring_constant"])
        if self.method == "reduced":
            full, half = self._stored_quadratic  # computed with the last n's estimate
            change = 0.5 * p.attrs["mass"] * np.abs(full - half)
            change[self.reduced["reduced_checked_modes"]:] = np.nan  # not estimated
            self.reduced["kinetic_energy_expected_change"] = change
            return 0.5 * p.attrs["mass"] * full
        s_vv = self.sampler.sigma_vv()  # dense, on every rank (small N)
        full = np.concatenate(self.comm.allgather(self.vectors), axis=1)
        return 0.5 * p.attrs["mass"] * np.einsum("la,ab,lb->l", full, s_vv, full)

    def _expected_sv(self):
        c, p, w = self.config, self.packing, self.obs.waves
        groups = dict(all=range(len(w.q)), shells=np.flatnonzero(w.exact),
                      lowest=np.flatnonzero(w.exact)[:1])[c.expected_sv]
        if self.method == "commuting":
            return expected_sv(p, self.H, self.damping, c.B, w, groups, c.rtol, self.logger)
        if self.method == "reduced":
            out, change = np.full(len(w.q), np.nan), np.full(len(w.q), np.nan)
            for g in groups:
                acc = np.zeros(2)
                for nv in w.n[w.group == g]:
                    full, half = self.sampler.quadratic(_wave_columns(p.positions, p.box, nv))
                    acc += full.sum(), half.sum()
                out[g], change[g] = acc / (p.n * w.counts[g])
            self.reduced["sv_expected_change"] = np.abs(out - change)
            return out
        s_vv = self.sampler.sigma_vv()
        x = np.concatenate(self.comm.allgather(p.positions))
        out = np.empty(len(w.q))
        for g in range(len(w.q)):
            acc = 0.0
            for nv in w.n[w.group == g]:
                for part in _phases(x, p.box, nv):
                    for a in range(3):
                        acc += part @ s_vv[a::3, a::3] @ part
            out[g] = acc / (p.n * w.counts[g])
        return out


def run_exact(comm, path, config, logger, resume=False, force=False, checkpoint=None,
              checkpoint_every=default("checkpoint_every"), command=None, stop_at=None,
              extra_observables=()):
    """Run (or resume) exact sampling on ``path``; the results, or None if interrupted."""
    run = ExactRun(comm, path, config, logger, resume, force, checkpoint, command,
                   extra_observables)
    return run.drive(checkpoint_every, stop_at)

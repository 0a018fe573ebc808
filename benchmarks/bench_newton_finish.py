#!/usr/bin/env python3
"""Does a Newton-CG finish make packings faster? FIRE alone against FIRE + Newton, over seeds.

    .venv/bin/python benchmarks/bench_newton_finish.py -n 8000 --seeds 1 2 3 \
        --switch 1e-4 1e-5 1e-6 --json docs/benchmarks/newton-finish.jsonl

First lever: FIRE converges linearly near the minimum, so finish
with Newton's method once the contact network has settled. For each seed,
from the random start of ``granmpi pack`` (phi = 0.74), this runs FIRE alone
to 1e-13 k sigma, then for each ``--switch`` force FIRE to it and a
trust-region Newton-CG (below) to 1e-13, timing both and counting FIRE
iterations and Hessian products; it also reports the lowest eigenvalue of
the stressed Hessian K at the switch (scipy eigsh on the product), which says
whether the state is already in the convex basin of a minimum.

The Newton-CG (kept here, not in the package, because it does not pay: see
docs/benchmarks/packing.md): K is applied matrix-free from the contacts with
granmpi.kernels.contact_product, CG is preconditioned by K's inverse 3 x 3
diagonal blocks and stops on negative curvature or at the trust radius
(Steihaug-Toint); rattlers (fewer than 4 contacts among the others) are held;
while the largest force is above 1e-5 a step is judged by the energy gained
against the model's prediction, below it by |F|^2; every sum is exact_sum,
so it is rank-invariant like FIRE.
"""

import argparse
import json
import time

import numpy as np
import scipy.sparse.linalg as sla
from mpi4py import MPI

from granmpi.minimize import LocalForces, fire
from granmpi.packing import box_for, random_start

from dataclasses import dataclass

import numpy as np

from granmpi import kernels
from granmpi.parallel import exact_sum, global_max



@dataclass(frozen=True)
class NewtonParameters:
    """Newton-CG settings (forces in k sigma)."""

    eta: float = 1e-4          # CG residual / force (largest component) of each step
    max_cg: int = 2000         # CG iterations per Newton step
    max_steps: int = 60        # Newton steps before giving up
    radius: float = 0.02       # initial trust radius / sqrt(N), sigma
    min_radius: float = 1e-7   # a radius below this / sqrt(N) gives up
    fine: float = 1e-5         # below this largest force steps are judged by |F|^2


@dataclass
class NewtonResult:
    x: np.ndarray
    converged: bool
    steps: int
    products: int
    max_force: float
    reason: str


class PairHessian:
    """Products with the stressed Hessian K of the contacts at own positions ``x``.

    ``forces``: a :class:`granmpi.minimize.LocalForces` whose pair list holds
    every pair within the contact distance of ``x`` (collective: one ghost
    exchange).
    """

    def __init__(self, forces, x, sigma, k, min_contacts=4):
        pairs = forces.pairs
        self.halo, self.n_own = forces.halo, len(x)
        d, r = pairs.separations(forces.local_displacements(x - forces.x_built))
        c = r < sigma
        self.alive = _rigid(forces.halo, pairs.a, pairs.b, c, self.n_own, min_contacts)
        alive_l = _with_ghosts(forces.halo, self.alive)
        c = np.flatnonzero(c & alive_l[pairs.a] & alive_l[pairs.b])
        a, b, d, r = pairs.a[c], pairs.b[c], d[c], r[c]
        n = d / r[:, None]
        beta = -k * (sigma - r) / r
        # each pair is an entry of the rows of its owned partners, ordered by the
        # partner's global index within a row (the same on any number of ranks)
        own_a, own_b = a < self.n_own, b < self.n_own
        row = np.concatenate([a[own_a], b[own_b]])
        partner = np.concatenate([b[own_a], a[own_b]])
        partner_gid = np.concatenate([pairs.gid_b[c][own_a], pairs.gid_a[c][own_b]])
        order = np.lexsort((partner_gid, row))
        row, partner = row[order], partner[order]
        self.nrm = np.ascontiguousarray(np.concatenate([n[own_a], n[own_b]])[order])
        self.b = np.ascontiguousarray(np.concatenate([beta[own_a], beta[own_b]])[order])
        self.partner = partner.astype(np.int64)
        self.indptr = np.zeros(self.n_own + 1, dtype=np.int64)
        np.cumsum(np.bincount(row, minlength=self.n_own), out=self.indptr[1:])
        self.k = float(k)
        self.rows = np.arange(self.n_own)
        self.products = 0
        # the inverse 3 x 3 diagonal blocks (identity where a particle has no contact)
        nn = self.nrm[:, :, None] * self.nrm[:, None, :]
        blocks = self.k * nn + self.b[:, None, None] * (np.eye(3) - nn)
        diag = np.zeros((self.n_own, 3, 3))
        np.add.at(diag, row, blocks)
        lonely = np.diff(self.indptr) == 0
        diag[lonely] = np.eye(3)
        self.inverse_diagonal = np.linalg.inv(diag)

    def __call__(self, v):
        """K v for own rows ``v`` (n_own, 3) (collective)."""
        ghosts = self.halo.exchange(v)
        out = np.empty_like(v)
        kernels.contact_product(self.indptr, self.partner, self.nrm, self.k, self.b,
                                np.ascontiguousarray(v), ghosts, None, self.rows, out)
        self.products += 1
        return out

    def precondition(self, r):
        return np.einsum("nij,nj->ni", self.inverse_diagonal, r)


def _with_ghosts(halo, mask):
    return np.concatenate([mask, halo.exchange(mask.astype(np.int8)) != 0])


def _rigid(halo, a, b, in_contact, n_own, min_contacts):
    """Own particles left when those with fewer than ``min_contacts`` contacts among the
    others are taken away, repeatedly (the rattlers, whose rows of K are not positive)."""
    alive = np.ones(n_own, dtype=bool)
    comm = halo.comm
    while True:
        alive_l = _with_ghosts(halo, alive)
        live = in_contact & alive_l[a] & alive_l[b]
        count = (np.bincount(a[live & (a < n_own)], minlength=n_own)
                 + np.bincount(b[live & (b < n_own)], minlength=n_own))[:n_own]
        drop = alive & (count < min_contacts)
        if comm.allreduce(int(drop.sum())) == 0:
            return alive
        alive &= ~drop


def _dot(comm, a, b):
    return float(exact_sum(comm, (a * b).sum(axis=1))[0])


def _max_norm(comm, f):
    return float(np.sqrt(global_max(comm, [float((f * f).sum(axis=1).max(initial=0.0))])[0]))


def _without_mean(comm, v, n):
    """v minus its mean over all particles (the translations, K's null space)."""
    return v - exact_sum(comm, v) / n


def _energy(comm, forces, x, sigma, k):
    """Total harmonic energy at own positions ``x`` (pairs counted by the rank owning a)."""
    d, r = forces.pairs.separations(forces.local_displacements(x - forces.x_built))
    mine = (r < sigma) & (forces.pairs.a < len(x))
    s = sigma - r[mine]
    return 0.5 * k * float(exact_sum(comm, s * s)[0])


def _to_boundary(comm, x, p, radius):
    """tau >= 0 with |x + tau p| = radius."""
    pp, xp, xx = _dot(comm, p, p), _dot(comm, x, p), _dot(comm, x, x)
    return (-xp + np.sqrt(max(xp * xp + pp * (radius * radius - xx), 0.0))) / pp


def steihaug_cg(comm, K, f, n, target, max_iter, radius=np.inf):
    """Approximately minimise the model -f.dx + dx.K dx / 2 within |dx| <= radius (collective).

    Preconditioned CG from dx = 0 until the largest residual component is
    below ``target``; a direction of negative curvature, or a step leaving
    the radius, ends it on the boundary (Steihaug-Toint). Returns (dx,
    iterations, ended on the boundary)."""
    x = np.zeros_like(f)
    r = _without_mean(comm, f, n)
    z = K.precondition(r)
    p = z.copy()
    rz = _dot(comm, r, z)
    for it in range(max_iter):
        q = K(p)
        pq = _dot(comm, p, q)
        if not pq > 0.0:
            if not np.isfinite(radius):
                return (x if it else z), it, True
            return x + _to_boundary(comm, x, p, radius) * p, it + 1, True
        alpha = rz / pq
        if np.isfinite(radius) and _dot(comm, x + alpha * p, x + alpha * p) >= radius * radius:
            return x + _to_boundary(comm, x, p, radius) * p, it + 1, True
        x += alpha * p
        r -= alpha * q
        if _max_norm(comm, r) <= target:
            return x, it + 1, False
        z = K.precondition(r)
        rz_new = _dot(comm, r, z)
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x, max_iter, False


def newton(comm, forces, x, ftol, n, sigma=1.0, k=1.0, params=NewtonParameters(), logger=None,
           min_contacts=4):
    """Trust-region Newton-CG from own positions ``x`` until the largest force is below ``ftol``.

    ``forces`` is the :class:`~granmpi.minimize.LocalForces` of ``x`` (its
    pair list is rebuilt as particles move), ``n`` the global particle count.
    Particles with fewer than ``min_contacts`` contacts among the others
    (rattlers, found again at every step) are held in place: the largest
    force is that on the others. While the forces are large a step is judged
    by the energy it gains against the quadratic model's prediction (the
    trust radius grows and shrinks with their ratio); once the largest force
    is below ``params.fine`` the energy differences are at its rounding, and
    a step must lower |F|^2 instead. Returns a :class:`NewtonResult`;
    ``converged`` False (with the reason) when the radius collapses or the
    steps run out: the positions are then those of the last accepted step,
    for FIRE to continue from.
    """
    x = x.copy()
    f = forces(x - forces.x_built)
    products = 0
    radius = params.radius * np.sqrt(n)
    energy = _energy(comm, forces, x, sigma, k)
    for step in range(params.max_steps + 1):
        K = PairHessian(forces, x, sigma, k, min_contacts)
        alive = K.alive[:, None]
        f_rigid = np.where(alive, f, 0.0)
        fmax = _max_norm(comm, f_rigid)
        if fmax < ftol:
            return NewtonResult(x, True, step, products, fmax, "converged")
        if step == params.max_steps:
            break
        fine = fmax < params.fine
        target = max(params.eta * fmax, 0.1 * ftol)
        dx, iters, boundary = steihaug_cg(comm, K, f_rigid, n, target, params.max_cg,
                                          np.inf if fine else radius)
        dx = np.where(alive, dx, 0.0)
        kdx = K(dx)
        products += K.products
        predicted = _dot(comm, f_rigid, dx) - 0.5 * _dot(comm, dx, kdx)
        trial = x + dx
        moved = trial - forces.x_built
        rebuilt = forces.needs_rebuild(float((moved * moved).sum(axis=1).max(initial=0.0)))
        if rebuilt:
            trial = forces.rebuild(trial)
        f_trial = forces(trial - forces.x_built)
        e_trial = _energy(comm, forces, trial, sigma, k)
        if fine:
            merit, m_trial = _dot(comm, f_rigid, f_rigid), _dot(
                comm, np.where(alive, f_trial, 0.0), np.where(alive, f_trial, 0.0))
            accepted = m_trial < merit
            rho = np.nan
        else:
            rho = (energy - e_trial) / predicted if predicted > 0 else -1.0
            accepted = rho > 0.1
            step_norm = np.sqrt(_dot(comm, dx, dx))
            if rho < 0.25:
                radius = 0.25 * step_norm
            elif rho > 0.75 and boundary:
                radius = 2.0 * radius
        if logger:
            logger.debug("Newton step %d: %d CG iterations%s, rho %.3g, %s, largest force "
                         "%.3e", step + 1, iters, " (to the trust radius)" if boundary else "",
                         rho, "accepted" if accepted else "rejected", fmax)
        if accepted:
            x, f, energy = trial, f_trial, e_trial
            continue
        if rebuilt:  # the pair list of x again
            x = forces.rebuild(x)
        if fine or radius < params.min_radius * np.sqrt(n):
            return NewtonResult(x, False, step, products, fmax,
                                "a step did not lower |F|^2" if fine else
                                "the trust radius collapsed")
    return NewtonResult(x, False, params.max_steps, products, fmax,
                        f"{params.max_steps} steps did not reach the tolerance")


def lowest_eigenvalue(K, n_own):
    """The lowest eigenvalue of K other than the translations (one rank)."""
    op = sla.LinearOperator((3 * n_own, 3 * n_own), dtype=float,
                            matvec=lambda v: K(v.reshape(-1, 3)).ravel())
    w = sla.eigsh(op, k=5, which="SA", return_eigenvectors=False, maxiter=20000, tol=1e-6)
    w = np.sort(w)
    return float(w[0]) if w[0] < -1e-10 else float(w[3])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", type=int, default=8000)
    ap.add_argument("--phi", type=float, default=0.74)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--switch", type=float, nargs="+", default=[1e-4, 1e-5, 1e-6])
    ap.add_argument("--ftol", type=float, default=1e-13)
    ap.add_argument("--json")
    args = ap.parse_args()
    comm = MPI.COMM_WORLD
    n = args.n
    box = np.full(3, box_for(n, args.phi, 1.0))
    for seed in args.seeds:
        gid, x0 = random_start(comm, n, box, seed)
        t = time.perf_counter()
        alone = fire(comm, gid, x0.copy(), box, args.ftol)
        t_alone = time.perf_counter() - t
        rec = dict(N=n, seed=seed, ranks=comm.Get_size(), fire_iterations=alone.iterations,
                   fire_seconds=t_alone, runs=[])
        for switch in args.switch:
            t = time.perf_counter()
            head = fire(comm, gid, x0.copy(), box, switch)
            t_head = time.perf_counter() - t
            forces = LocalForces(comm, gid, head.x, box, 1.0, 1.0, 0.3)
            x = forces.x_built.copy()
            low = (lowest_eigenvalue(PairHessian(forces, x, 1.0, 1.0), len(x))
                   if comm.Get_size() == 1 else None)
            t = time.perf_counter()
            res = newton(comm, forces, x, args.ftol, n)
            t_newton = time.perf_counter() - t
            d = res.x - alone.x
            d -= box * np.rint(d / box)
            rec["runs"].append(dict(
                switch=switch, fire_iterations=head.iterations, fire_seconds=t_head,
                lowest_eigenvalue=low, newton_steps=res.steps, products=res.products,
                newton_seconds=t_newton, converged=res.converged, reason=res.reason,
                ratio=(t_head + t_newton) / t_alone,
                max_distance_to_fire_minimum=float(np.abs(d).max())))
            if comm.Get_rank() == 0:
                r = rec["runs"][-1]
                print(f"N={n} seed {seed}: FIRE alone {alone.iterations} its {t_alone:.2f} s; "
                      f"FIRE to {switch:g} {head.iterations} its {t_head:.2f} s (lowest "
                      f"eigenvalue of K {low}), Newton {res.steps} steps {res.products} "
                      f"products {t_newton:.2f} s ({res.reason}); ratio {r['ratio']:.2f}; "
                      f"max |x - x_FIRE| {r['max_distance_to_fire_minimum']:.1e}", flush=True)
        if args.json and comm.Get_rank() == 0:
            with open(args.json, "a") as f:
                f.write(json.dumps(rec) + "\n")


if __name__ == "__main__":
    main()

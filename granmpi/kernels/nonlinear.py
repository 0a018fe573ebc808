"""The loops of eq. 1's DPD-VV step: contact forces and dashpots over a pair list, and kicks.

A pass over the listed pairs streams per pair the local indices (int32) and
the reference separation ``c = (R_a - R_b) + shift`` (float64 rows, fixed at
the pair list's build), the separation then being ``c + (u_a - u_b)``
(``docs/benchmarks/nonlinear.md`` has the measurements behind that layout).
When the pairs are damped, the pairs in contact and their normals are
recorded (:class:`ActivePairs`), so the damping-only pass of DPD-VV (step 5,
at the same u) visits only them, with the same normals. Each particle's
terms are added in pair order, in the compiled loops and their numpy twins
alike. The integrator is :class:`granmpi.dynamics.NonlinearIntegrator`.
"""

import numpy as np

from .forces import add_pair
from .registry import compiled, kernel

__all__ = ["ActivePairs", "contact_forces", "kick", "kick_drift"]


class ActivePairs:
    """The pairs in contact at the last full pass, and their normals (capacity: the list)."""

    def __init__(self, capacity):
        self.index = np.zeros(capacity, dtype=np.int64)
        self.normal = np.zeros((capacity, 3))
        self.count = -1  # no pass yet


def _contact_pass_numpy(u, v, a, b, c, n_own, sigma, k, eta_n, eta_t, conservative, damped,
               fc, fd, act, nrm):
    d = c + (u[a] - u[b])
    r2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]
    sigma2 = (sigma * (1.0 + 1e-14)) ** 2
    keep = np.flatnonzero(r2 < sigma2)
    r = np.sqrt(r2[keep])
    inside = r < sigma
    keep, r = keep[inside], r[inside]
    d = d[keep]
    inv = 1.0 / r
    if damped:
        act[:len(keep)] = keep
        nrm[:len(keep)] = d * inv[:, None]
    fc[:] = 0.0
    if conservative:
        g = k * (sigma - r) * inv
        _scatter(a[keep], b[keep], n_own, d * g[:, None], fc)
    _damping_pass_numpy(v, a, b, act, nrm, len(keep), n_own, eta_n, eta_t, damped, fd)
    return len(keep)


def _scatter(pa, pb, n_own, w, out):
    """out[a] += w, out[b] -= w in pair order (x - w == x + (-w) exactly)."""
    idx = np.empty(2 * len(pa), dtype=np.int64)
    idx[0::2], idx[1::2] = pa, pb
    use = idx < n_own
    vals = np.empty((2 * len(pa), 3))
    vals[0::2], vals[1::2] = w, -w
    np.add.at(out, idx[use], vals[use])


def _damping_pass_numpy(v, a, b, act, nrm, count, n_own, eta_n, eta_t, damped, fd):
    fd[:] = 0.0
    if not damped:
        return
    keep, normal = act[:count], nrm[:count]
    pa, pb = a[keep], b[keep]
    e = v[pa] - v[pb]
    t = normal[:, 0] * e[:, 0] + normal[:, 1] * e[:, 1] + normal[:, 2] * e[:, 2]
    g = (eta_n * t)[:, None] * normal
    if eta_t != 0.0:
        g = g + eta_t * (e - normal * t[:, None])
    _scatter(pa, pb, n_own, -g, fd)


@kernel(twin=_damping_pass_numpy)
def _damping_pass(v, a, b, act, nrm, count, n_own, eta_n, eta_t, damped, fd):
    fd[:, :] = 0.0
    if not damped:
        return
    for q in range(count):
        p = act[q]
        i, j = a[p], b[p]
        n0, n1, n2 = nrm[q, 0], nrm[q, 1], nrm[q, 2]
        e0, e1, e2 = v[i, 0] - v[j, 0], v[i, 1] - v[j, 1], v[i, 2] - v[j, 2]
        t = n0 * e0 + n1 * e1 + n2 * e2
        et = eta_n * t
        g0, g1, g2 = et * n0, et * n1, et * n2
        if eta_t != 0.0:
            g0 = g0 + eta_t * (e0 - n0 * t)
            g1 = g1 + eta_t * (e1 - n1 * t)
            g2 = g2 + eta_t * (e2 - n2 * t)
        add_pair(fd, i, j, n_own, -g0, -g1, -g2)  # x - g is x + (-g) exactly


_damping_pass_compiled = _damping_pass.compiled  # called by _contact_pass's compiled loop


@kernel(twin=_contact_pass_numpy)
def _contact_pass(u, v, a, b, c, n_own, sigma, k, eta_n, eta_t, conservative, damped,
                  fc, fd, act, nrm):
    sigma2 = (sigma * (1.0 + 1e-14)) ** 2
    fc[:, :] = 0.0
    count = 0
    for p in range(a.shape[0]):
        i, j = a[p], b[p]
        d0 = c[p, 0] + (u[i, 0] - u[j, 0])
        d1 = c[p, 1] + (u[i, 1] - u[j, 1])
        d2 = c[p, 2] + (u[i, 2] - u[j, 2])
        r2 = d0 * d0 + d1 * d1 + d2 * d2
        if r2 >= sigma2:
            continue
        r = np.sqrt(r2)
        if r >= sigma:
            continue
        inv = 1.0 / r
        if damped:
            act[count] = p
            nrm[count, 0] = d0 * inv
            nrm[count, 1] = d1 * inv
            nrm[count, 2] = d2 * inv
        count += 1
        if conservative:
            g = k * (sigma - r) * inv
            add_pair(fc, i, j, n_own, d0 * g, d1 * g, d2 * g)
    _damping_pass_compiled(v, a, b, act, nrm, count, n_own, eta_n, eta_t, damped, fd)
    return count


def contact_forces(u, v, pairs, n_own, sigma, k, eta_n, eta_t, conservative, damped, fc, fd,
                   active):
    """Contact forces on the owned particles into fc and the contact damping into fd.

    ``u``, ``v`` (n_local, 3): displacements and velocities, own rows then
    ghosts; ``pairs`` = (a, b, c): the pairs' local indices and reference
    separations (P, 3), so that ``d = c + (u_a - u_b)``; only pairs with ``|d| < sigma``
    act: ``fc_a += k (sigma - r) n``, ``fd_a -= eta_n n (n . (v_a - v_b)) +
    eta_t (I - n n^T)(v_a - v_b)``, the opposite on b, for the partners that
    are owned (index < n_own). ``conservative``: a full pass over the pairs,
    forces and damping, recording (when ``damped``) the pairs in contact and
    their normals in ``active`` (:class:`ActivePairs`); otherwise only fd, over the recorded
    pairs (the same u as the last full pass: DPD-VV's step 5), or over all
    pairs if none is recorded. ``damped`` False leaves fd at zero; fc is
    zero after a damping-only call.
    """
    a, b, c = pairs
    if conservative or active.count < 0:
        active.count = int(_contact_pass(u, v, a, b, c, int(n_own), float(sigma), float(k),
                                         float(eta_n), float(eta_t), bool(conservative),
                                         bool(damped), fc, fd, active.index, active.normal))
    else:
        fc[:] = 0.0
        _damping_pass(v, a, b, active.index, active.normal, active.count, int(n_own),
                      float(eta_n), float(eta_t), bool(damped), fd)


# ---------------------------------------------------------------- the kicks

def _total(fc, fd, fr, zero_fd, zero_fr):
    """fc + fd + fr in that order, leaving out the terms known to be zero."""
    if zero_fd:
        return fc if zero_fr else fc + fr
    return fc + fd if zero_fr else (fc + fd) + fr


@compiled
def _force(fc, fd, fr, i, x, zero_fd, zero_fr):
    """fc + fd + fr at (i, x), the order of :func:`_total`."""
    if zero_fd:
        return fc[i, x] if zero_fr else fc[i, x] + fr[i, x]
    return fc[i, x] + fd[i, x] if zero_fr else (fc[i, x] + fd[i, x]) + fr[i, x]


def _kick_drift_numpy(u, v, fc, fd, fr, h, dt, u_built, zero_fd, zero_fr):
    v += h * _total(fc, fd, fr, zero_fd, zero_fr)
    u += dt * v
    moved = u - u_built
    m2 = float(np.max((moved * moved).sum(axis=1), initial=0.0))
    v2 = float(np.max((v * v).sum(axis=1), initial=0.0))
    return m2, v2, bool(np.all(np.isfinite(v)))


@kernel(twin=_kick_drift_numpy)
def _kick_drift(u, v, fc, fd, fr, h, dt, u_built, zero_fd, zero_fr):
    # the update in a loop of its own, the maxima in another: without the
    # branches of the checks the update loop vectorises; the sum of the |v|^2
    # flags a non-finite v, then looked for
    n = u.shape[0]
    for i in range(n):
        for x in range(3):
            v[i, x] += h * _force(fc, fd, fr, i, x, zero_fd, zero_fr)
            u[i, x] += dt * v[i, x]
    m2, v2, total = 0.0, 0.0, 0.0
    for i in range(n):
        w = v[i, 0] * v[i, 0] + v[i, 1] * v[i, 1] + v[i, 2] * v[i, 2]
        total += w
        v2 = max(v2, w)
        m0, m1, mm2 = u[i, 0] - u_built[i, 0], u[i, 1] - u_built[i, 1], u[i, 2] - u_built[i, 2]
        m2 = max(m2, m0 * m0 + m1 * m1 + mm2 * mm2)
    finite = True
    if not np.isfinite(total):  # an overflow of finite terms, or a non-finite v
        for i in range(n):
            for x in range(3):
                if not np.isfinite(v[i, x]):
                    finite = False
    return m2, v2, finite


def _kick_numpy(v, fc, fd, fr, h, zero_fd, zero_fr):
    v += h * _total(fc, fd, fr, zero_fd, zero_fr)


@kernel(twin=_kick_numpy)
def _kick(v, fc, fd, fr, h, zero_fd, zero_fr):
    for i in range(v.shape[0]):
        for x in range(3):
            v[i, x] += h * _force(fc, fd, fr, i, x, zero_fd, zero_fr)


def kick(v, fc, fd, fr, h, zero_fd=False, zero_fr=False):
    """DPD-VV step 4 on the owned rows: v += h (fc + fd + fr), the terms known to be zero
    left out (bitwise the same either way)."""
    _kick(v, fc, fd, fr, float(h), bool(zero_fd), bool(zero_fr))


def kick_drift(u, v, fc, fd, fr, h, dt, u_built, zero_fd=False, zero_fr=False):
    """DPD-VV steps 1 and 2 on the owned rows: v += h (fc + fd + fr); u += dt v.

    ``zero_fd``, ``zero_fr``: fd or fr is known to be zero (no damping, no
    noise) and is not read. Returns (max |u - u_built|^2, max |v|^2, whether
    every v is finite), for the rebuild and stability checks; u and v are
    bitwise the same either way.
    """
    m2, v2, finite = _kick_drift(u, v, fc, fd, fr, float(h), float(dt), u_built,
                                 bool(zero_fd), bool(zero_fr))
    return float(m2), float(v2), bool(finite)

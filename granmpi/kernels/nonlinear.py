"""The loops of eq. 1's DPD-VV step: contact forces and dashpots over a pair list, and kicks.

A contact's force on its first partner is one vector, ``n s - g`` with ``n``
the unit normal, ``s = k (sigma - r)`` and ``g = eta_n n (n . e) + eta_t (e -
n (n . e))`` the dashpots on the relative velocity ``e = v_a - v_b``, so a
pass scatters one vector a contact (F^C + F^D together: each scattered array
costs about as much as the rest of the pass). A full pass runs in three
loops: the listed pairs whose ``r^2`` is below ``sigma^2`` (a branch-free
compaction: the contact test is data-dependent, and mispredicted branches
cost more than the unconditional stores), their normals and ``s`` (the
square roots and divisions, apart from the gathers), and the scatter. Per
pair the first streams the local indices (int32) and the reference
separation ``c = (R_a - R_b) + shift`` (float64 rows, fixed at the pair
list's build), the separation then being ``c + (u_a - u_b)``. The contacts,
their normals and ``s`` stay in :class:`ActivePairs`, so DPD-VV's step 5 (new
v, the same u) is the scatter alone over them. Each particle's terms are
added in pair order, in the compiled loops and their numpy twins alike
(``docs/benchmarks/nonlinear.md`` has the measurements behind the layout).
The integrator is :class:`granmpi.dynamics.NonlinearIntegrator`.
"""

import numpy as np

from .forces import add_pair
from .registry import compiled, kernel

__all__ = ["ActivePairs", "contact_forces", "recorded_forces", "kick", "kick_drift"]


class ActivePairs:
    """The pairs in contact at the last full pass (capacity: the pair list's length).

    ``i``, ``j`` (int32): their local partners; ``normal`` (capacity, 3): the unit
    normals ``d / r``; ``push``: ``k (sigma - r)``; ``count``: how many (-1 before
    any pass). A full pass uses the same arrays for its candidates first.
    """

    def __init__(self, capacity):
        self.i = np.zeros(capacity, dtype=np.int32)
        self.j = np.zeros(capacity, dtype=np.int32)
        self.normal = np.zeros((capacity, 3))
        self.push = np.zeros(capacity)
        self.count = -1  # no pass yet


def _sigma2(sigma):
    """The candidates' bound on r^2, just above sigma^2: r < sigma decides after it."""
    return (sigma * (1.0 + 1e-14)) ** 2


def _candidates_numpy(u, a, b, c, sigma, ci, cj, cd):
    d = c + (u[a] - u[b])
    r2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]
    keep = np.flatnonzero(r2 < _sigma2(sigma))
    n = len(keep)
    ci[:n], cj[:n], cd[:n] = a[keep], b[keep], d[keep]
    if n < len(a) and (n == 0 or keep[-1] < len(a) - 1):  # the loop's last store at n
        ci[n], cj[n], cd[n] = a[-1], b[-1], d[-1]
    return n


@kernel(twin=_candidates_numpy)
def _candidates(u, a, b, c, sigma, ci, cj, cd):
    """The pairs with r^2 below sigma^2 (1 + 1e-14)^2 compacted into (ci, cj, cd): their
    partners and separations; returns how many. Branch-free: every pair is stored at the
    next free row, which only a candidate keeps."""
    sigma2 = (sigma * (1.0 + 1e-14)) ** 2
    count = 0
    for p in range(a.shape[0]):
        i, j = a[p], b[p]
        d0 = c[p, 0] + (u[i, 0] - u[j, 0])
        d1 = c[p, 1] + (u[i, 1] - u[j, 1])
        d2 = c[p, 2] + (u[i, 2] - u[j, 2])
        ci[count] = i
        cj[count] = j
        cd[count, 0] = d0
        cd[count, 1] = d1
        cd[count, 2] = d2
        count += (d0 * d0 + d1 * d1 + d2 * d2) < sigma2
    return count


def _contact_geometry_numpy(i, j, nd, count, sigma, k, push):
    d = nd[:count].copy()
    r = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
    inv = 1.0 / r
    keep = np.flatnonzero(r < sigma)
    m = len(keep)
    last = count - 1  # the loop's last store at m, from the last candidate
    tail = m < count and (m == 0 or keep[-1] < last)
    if tail:
        i_last, j_last = i[last], j[last]
    i[:m], j[:m] = i[keep], j[keep]
    nd[:m] = d[keep] * inv[keep, None]
    push[:m] = k * (sigma - r[keep])
    if tail:
        i[m], j[m] = i_last, j_last
        nd[m] = d[last] * inv[last]
        push[m] = k * (sigma - r[last])
    return m


@kernel(twin=_contact_geometry_numpy)
def _contact_geometry(i, j, nd, count, sigma, k, push):
    """In place over the first ``count`` candidates (i, j, separations nd): those with
    r < sigma compacted, nd becoming their unit normals d / r and push k (sigma - r);
    returns how many."""
    m = 0
    for q in range(count):
        d0, d1, d2 = nd[q, 0], nd[q, 1], nd[q, 2]
        r = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        inv = 1.0 / r
        i[m] = i[q]
        j[m] = j[q]
        nd[m, 0] = d0 * inv
        nd[m, 1] = d1 * inv
        nd[m, 2] = d2 * inv
        push[m] = k * (sigma - r)
        m += r < sigma
    return m


def _terms_numpy(v, i, j, normal, push, count, eta_n, eta_t, damped):
    """Each contact's force on its first partner (count, 3), as the loop computes it."""
    n, s = normal[:count], push[:count]
    if not damped:
        return n * s[:, None]
    e = v[i[:count]] - v[j[:count]]
    t = n[:, 0] * e[:, 0] + n[:, 1] * e[:, 1] + n[:, 2] * e[:, 2]
    w = n * (s - eta_n * t)[:, None]
    if eta_t != 0.0:
        w = w - eta_t * (e - n * t[:, None])
    return w


def _pair_sum_numpy(v, i, j, normal, push, count, n_own, eta_n, eta_t, damped, out):
    w = _terms_numpy(v, i, j, normal, push, count, eta_n, eta_t, damped)
    pa, pb = i[:count], j[:count]
    idx = np.empty(2 * count, dtype=np.int64)
    idx[0::2], idx[1::2] = pa, pb
    use = idx < n_own
    vals = np.empty((2 * count, 3))
    vals[0::2], vals[1::2] = w, -w  # out[b] - w is out[b] + (-w) exactly
    out[:] = 0.0
    np.add.at(out, idx[use], vals[use])


@kernel(twin=_pair_sum_numpy)
def _pair_sum(v, i, j, normal, push, count, n_own, eta_n, eta_t, damped, out):
    """out = the contacts' forces on the owned particles, in pair order: ``w = n (s -
    eta_n t) - eta_t (e - n t)`` on the first partner, -w on the second (``damped``
    False: ``w = n s``, v not read)."""
    out[:, :] = 0.0
    for q in range(count):
        a, b = i[q], j[q]
        n0, n1, n2 = normal[q, 0], normal[q, 1], normal[q, 2]
        s = push[q]
        if damped:
            e0, e1, e2 = v[a, 0] - v[b, 0], v[a, 1] - v[b, 1], v[a, 2] - v[b, 2]
            t = n0 * e0 + n1 * e1 + n2 * e2
            m = s - eta_n * t
            w0, w1, w2 = n0 * m, n1 * m, n2 * m
            if eta_t != 0.0:
                w0 = w0 - eta_t * (e0 - n0 * t)
                w1 = w1 - eta_t * (e1 - n1 * t)
                w2 = w2 - eta_t * (e2 - n2 * t)
        else:
            w0, w1, w2 = n0 * s, n1 * s, n2 * s
        add_pair(out, a, b, n_own, w0, w1, w2)


def contact_forces(u, v, pairs, n_own, sigma, k, eta_n, eta_t, damped, out, active):
    """The contact forces and dashpots on the owned particles into ``out`` (a full pass).

    ``u``, ``v`` (n_local, 3): displacements and velocities, own rows then
    ghosts; ``pairs`` = (a, b, c): the pairs' local indices and reference
    separations (P, 3), so that ``d = c + (u_a - u_b)``; only pairs with
    ``r = |d| < sigma`` act, on a with ``n s - eta_n n (n . e) - eta_t (I - n
    n^T) e`` (``n = d / r``, ``s = k (sigma - r)``, ``e = v_a - v_b``) and the
    opposite on b, for the partners that are owned (index < n_own);
    ``damped`` False: ``n s`` alone (v not read). The contacts, normals and
    ``s`` are recorded in ``active`` (:class:`ActivePairs` of the list's length)
    for :func:`recorded_forces`. Returns the number of contacts.
    """
    a, b, c = pairs
    n = int(_candidates(u, a, b, c, float(sigma), active.i, active.j, active.normal))
    active.count = int(_contact_geometry(active.i, active.j, active.normal, n, float(sigma),
                                         float(k), active.push))
    recorded_forces(v, n_own, eta_n, eta_t, damped, out, active)
    return active.count


def recorded_forces(v, n_own, eta_n, eta_t, damped, out, active):
    """:func:`contact_forces` at new velocities ``v`` over the contacts, normals and
    ``s`` that ``active`` recorded (DPD-VV's step 5: the same u)."""
    if active.count < 0:
        raise ValueError("recorded_forces before a full pass (contact_forces) on these pairs")
    _pair_sum(v, active.i, active.j, active.normal, active.push, active.count, int(n_own),
              float(eta_n), float(eta_t), bool(damped), out)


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

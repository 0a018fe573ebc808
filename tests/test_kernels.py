"""Every compiled kernel against its numpy twin, and the kernels against brute force.

:func:`test_kernel_equals_its_numpy_twin` runs each kernel of the registry
(``granmpi.kernels.KERNELS``) and its twin on a small input and compares the
results and every array argument after the call (the in-place outputs) bit
for bit where the kernel is registered bitwise. One is not: the Box-Muller
transform (``box_muller``), whose ln and sqrt come from the C library in the
compiled loop and from numpy's own (on some processors SIMD) loops in the
twin; it is held to 1e-15 of ``NORMAL_BOUND``. The other tests check the
kernels against O(N^2) references (pair lists, forces, halo sends, the
contact Hessian), the three-pass force form against the fused one, and a
whole packing with and without numba.
"""

import contextlib
import copy
import math

import numpy as np
import pytest

from granmpi import kernels
from granmpi.contacts import PairList, brute_force
from granmpi.decomposition import wrap
from granmpi.kernels import KERNELS, forces, numba_enabled, numpy_twins
from granmpi.kernels.noise import TURNS_HIGH, TURNS_LOW
from granmpi.noise import NORMAL_BOUND
from granmpi.packing import make_packing

jit = pytest.mark.skipif(not numba_enabled(), reason="numba is not in use")


def _cloud(n, phi, seed, n_own=None, box_aspect=(1.0, 1.1, 0.9)):
    rng = np.random.default_rng(seed)
    box = np.array(box_aspect) * (n * np.pi / (6 * phi)) ** (1 / 3)
    x = rng.random((n, 3)) * box
    gid = rng.permutation(n) * 3 + 7  # global indices: not 0..n-1, not sorted
    return x, gid, (n if n_own is None else n_own), box


def _loops(compiled):
    """The compiled loops (as in use), or the numpy twins."""
    return contextlib.nullcontext() if compiled else numpy_twins()


def _brute_pairs(x, gid, n_own, box, cutoff):
    d = x[:, None, :] - x[None, :, :]
    d -= box * np.rint(d / box)
    r = np.sqrt((d * d).sum(-1))
    a, b = np.nonzero((r <= cutoff) & (gid[:, None] < gid[None, :]))
    keep = (a < n_own) | (b < n_own)
    a, b = a[keep], b[keep]
    order = np.lexsort((gid[b], gid[a]))
    return a[order], b[order]


# ---------------------------------------------------------------- every kernel and its twin

def _pairs(n=300, phi=0.7, cutoff=1.4, n_own=220, seed=3):
    """Wrapped positions with ghosts, and their pair list (local indices, int64)."""
    x, gid, n_own, box = _cloud(n, phi, seed, n_own)
    xw = wrap(x, box)
    a, b = kernels.pair_list(xw, gid, n_own, box, cutoff)
    return xw, np.ascontiguousarray(gid, np.int64), n_own, box, cutoff, a, b


def _sfc_ranks(n, size, cutoff, seed):
    """``size`` simulated ranks owning SFC ranges of a cloud: (x, box, ncell, cid, ranges,
    each rank's cells, every rank's cells sorted and their owners)."""
    from granmpi.decomposition import ownership_range, sfc_order

    x, _, _, box = _cloud(n, 0.7, seed)
    x = wrap(x[sfc_order(x, box, np.arange(n))], box)
    ncell = np.maximum(1, np.floor(box / cutoff)).astype(np.int64)
    c = np.minimum(np.floor(x / box * ncell).astype(np.int64), ncell - 1)
    cid = (c[:, 0] * ncell[1] + c[:, 1]) * ncell[2] + c[:, 2]
    ranges = [ownership_range(n, size, r) for r in range(size)]
    mines = [np.unique(cid[lo:hi]) for lo, hi in ranges]
    all_cells = np.concatenate(mines)
    owner = np.repeat(np.arange(size), [len(m) for m in mines])
    srt = np.argsort(all_cells, kind="stable")
    return x, box, ncell, cid, ranges, mines, all_cells[srt], owner[srt]


def _halo_input(size=3, rank=1):
    _, _, ncell, cid, ranges, mines, all_cells, owner = _sfc_ranks(400, size, 1.4, 4)
    lo, hi = ranges[rank]
    return np.ascontiguousarray(cid[lo:hi]), mines[rank], all_cells, owner, ncell, rank, size


def _nonlinear_input(rng, n_own=40, n_ghost=15):
    """u, v with ghosts, pairs (a, b, c) of which about half are in contact."""
    n = n_own + n_ghost
    a = rng.integers(0, n_own, 160)
    b = rng.integers(0, n, 160)
    keep = a != b
    a, b = a[keep].astype(np.int32), b[keep].astype(np.int32)
    c = rng.normal(size=(len(a), 3))
    c *= (rng.uniform(0.8, 1.15, len(a)) / np.linalg.norm(c, axis=1))[:, None]
    u, v = 0.01 * rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    return u, v, a, b, np.ascontiguousarray(c), n_own


def _inputs(name):
    """Arguments of kernel ``name`` on a small input (fresh arrays at every call)."""
    rng = np.random.default_rng(7)
    f, v = rng.standard_normal((2, 200, 3))
    if name in ("pair_list_full", "pair_list_half"):
        cut = 1.3 if name == "pair_list_half" else 2.2  # >= 3 cells a side, or fewer
        xw, gid, n_own, box, cutoff, _, _ = _pairs(cutoff=cut)
        extra = (kernels.pairs._HALF_SHELL,) if name == "pair_list_half" else ()
        return (np.ascontiguousarray(xw), gid, n_own, box, cutoff) + extra
    if name == "image_shifts":
        xw, _, _, box, _, a, b = _pairs()
        return xw + rng.integers(-2, 3, xw.shape) * box, a, b, box
    if name == "incidence":
        _, _, n_own, _, _, a, b = _pairs()
        return a, b, n_own
    if name == "halo_sends":
        return _halo_input()
    if name == "pair_forces":
        xw, _, n_own, box, _, a, b = _pairs()
        x = xw + rng.uniform(-0.05, 0.05, xw.shape)
        x[a[5]] = x[b[5]]  # coincident: r = 0 contributes nothing
        return x, a, b, kernels.image_shifts(x, a, b, box), n_own, 1.1, 2.5
    if name == "fire_terms":
        return f, v
    if name == "fire_terms_max":
        return f, v, np.empty_like(f)
    if name == "fire_move":
        return rng.uniform(-0.1, 0.1, (200, 3)), v, f, 0.07, True, 0.9, 0.013, 0.11
    if name == "column_absmax":
        return (f * 1e-3,)
    if name in ("scaled_int_sum", "scaled_int_sum3"):
        terms, scale = f * 1e-3, np.ldexp(1.0, np.array([0, 40, 47]))  # all below 2**51
        terms[:3, 0] = [0.5, -2.5, 3.5]  # ties to even
        extra = (kernels.reductions._ROUNDER_BITS,) if name == "scaled_int_sum3" else ()
        return (terms, scale) + extra
    if name == "contact_rows":
        n_own, n_ghost = 50, 20
        p = np.repeat(np.arange(n_own), rng.integers(0, 9, n_own))
        q = rng.integers(0, n_own + n_ghost, len(p))
        order = np.lexsort((q, p))
        p, q = p[order], q[order]
        nrm = rng.normal(size=(len(p), 3))
        nrm /= np.linalg.norm(nrm, axis=1)[:, None]
        indptr = np.zeros(n_own + 1, np.int64)
        np.cumsum(np.bincount(p, minlength=n_own), out=indptr[1:])
        x = rng.normal(size=(n_own + n_ghost, 3))
        add = rng.normal(size=(n_own, 3))
        return (indptr, q.astype(np.int32), nrm, 1.7, rng.normal(size=len(p)), x[:n_own],
                x[n_own:], add, True, np.arange(n_own)[1::2], np.full((n_own, 3), np.nan))
    if name == "candidates":
        u, _, a, b, c, _ = _nonlinear_input(rng)
        ci, cj = np.full(len(a), -5, np.int32), np.full(len(a), -5, np.int32)
        return u, a, b, c, 1.0, ci, cj, np.ones((len(a), 3))
    if name == "contact_geometry":
        u, _, a, b, c, _ = _nonlinear_input(rng)
        nd = c + (u[a] - u[b])
        return a.copy(), b.copy(), nd, len(a) - 3, 1.0, 1.3, np.full(len(a), 7.0)
    if name == "pair_sum":
        _, vv, a, b, _, n_own = _nonlinear_input(rng)
        count = len(a) // 2
        nrm = rng.normal(size=(len(a), 3))
        return (vv, a, b, nrm, rng.normal(size=len(a)), count, n_own, 0.4, 0.15, True,
                np.full((n_own, 3), 7.0))
    if name in ("kick_drift", "kick"):
        fc, fd, fr, ub = (rng.normal(size=(50, 3)) for _ in range(4))
        if name == "kick":
            return rng.normal(size=(50, 3)), fc, fd, fr, 0.0025, False, False
        return (rng.normal(size=(50, 3)), rng.normal(size=(50, 3)), fc, fd, fr, 0.0025, 0.005,
                ub, False, False)
    if name == "box_muller":
        words = rng.integers(0, 2**64, 70_000, dtype=np.uint64)  # 2 chunks of the twin
        words[:4] = [0, 2**64 - 1, 2**40 - 1, 2**40]  # u1 = 1 and the smallest u1, b = 0, 1
        return words, np.empty(2 * len(words)), TURNS_HIGH, TURNS_LOW
    raise KeyError(f"no test input for kernel {name}: add one to _inputs")


def _same(x, y, bitwise):
    if isinstance(x, tuple):
        return len(x) == len(y) and all(_same(p, q, bitwise) for p, q in zip(x, y))
    x, y = np.asarray(x), np.asarray(y)
    if x.shape != y.shape or x.dtype != y.dtype:
        return False
    if bitwise:
        return x.tobytes() == y.tobytes()  # signed zeros and NaNs too
    return bool(np.abs(x - y).max(initial=0.0) <= 1e-15 * NORMAL_BOUND)


@jit
@pytest.mark.parametrize("name", sorted(KERNELS))
def test_kernel_equals_its_numpy_twin(name):
    """The compiled loop and its twin: the same result and the same arrays after the call."""
    k = KERNELS[name]
    args = _inputs(name)
    runs = []
    for fn in (k.compiled, k.twin):
        mine = copy.deepcopy(args)
        out = fn(*mine)
        runs.append((out, [a for a in mine if isinstance(a, np.ndarray)]))
    (out_c, arrays_c), (out_t, arrays_t) = runs
    if out_c is not None or out_t is not None:
        assert _same(tuple(out_c) if isinstance(out_c, tuple) else out_c,
                     tuple(out_t) if isinstance(out_t, tuple) else out_t, k.bitwise), "result"
    for i, (x, y) in enumerate(zip(arrays_c, arrays_t)):
        assert _same(x, y, k.bitwise), f"array argument {i}"


@jit
@pytest.mark.parametrize("last_touches", [True, False])
@pytest.mark.parametrize("name", ["candidates", "contact_geometry"])
def test_compactions_equal_their_twins_whether_or_not_the_last_pair_is_kept(name, last_touches):
    """The branch-free compactions store every pair at the next free row: the twin
    reproduces the row after the kept ones in both cases (and with none kept)."""
    k = KERNELS[name]
    for none_kept in (False, True):
        args = list(_inputs(name))
        sep = 3 if name == "candidates" else 2  # the pairs' separations (c, or nd)
        if name == "candidates":
            args[0] = np.zeros_like(args[0])  # u = 0: the separation is c
        d = args[sep]
        last = len(d) - 1 if name == "candidates" else args[3] - 1
        if none_kept:
            d *= 2.0 / np.linalg.norm(d, axis=1)[:, None]
        else:
            d[last] *= (0.9 if last_touches else 1.1) / np.linalg.norm(d[last])
        runs = []
        for fn in (k.compiled, k.twin):
            mine = copy.deepcopy(args)
            runs.append((fn(*mine), [a for a in mine if isinstance(a, np.ndarray)]))
        assert runs[0][0] == runs[1][0] == (0 if none_kept else runs[0][0]) >= 0
        for x, y in zip(runs[0][1], runs[1][1]):
            assert _same(x, y, True)


def test_every_kernel_is_registered_once_with_its_bitwise_flag():
    assert all(k.twin is not None and k.name == name for name, k in KERNELS.items())
    assert [name for name, k in KERNELS.items() if not k.bitwise] == ["box_muller"]
    assert all((k.compiled is None) == (kernels.registry.numba is None) for k in KERNELS.values())


# ---------------------------------------------------------------- against brute force

@pytest.mark.parametrize("n,phi,cutoff,n_own", [
    (600, 0.7, 1.3, None),   # at least 3 cells per side: half-shell search
    (600, 0.7, 1.6, 400),    # with 200 ghosts: no ghost-ghost pairs
    (40, 0.6, 1.3, 30),      # fewer than 3 cells per side: full search
    (12, 0.3, 1.5, None),    # a single cell in some direction
])
def test_pair_list_matches_brute_force(n, phi, cutoff, n_own):
    x, gid, n_own, box = _cloud(n, phi, n + 1, n_own)
    xw = wrap(x, box)
    ra, rb = _brute_pairs(xw, gid, n_own, box, cutoff)
    for compiled in (True, False):
        with _loops(compiled):
            a, b = kernels.pair_list(xw, gid, n_own, box, cutoff)
        assert np.array_equal(a, ra) and np.array_equal(b, rb)


@jit
@pytest.mark.parametrize("n_own", [500, 350])
def test_pair_list_forces_equal_numpy_bitwise_and_brute_force(n_own):
    x, gid, n_own, box = _cloud(500, 0.8, 5, n_own)
    x = x + np.random.default_rng(6).uniform(-0.05, 0.05, x.shape)  # not wrapped
    sigma, k = 1.1, 2.5
    pl = PairList(x, gid, n_own, box, sigma + 0.3)
    f_jit = pl.forces(x, sigma, k)
    rows = pl.incidence_rows
    csr_jit = (rows.indptr.copy(), rows.indices.copy(), rows.data.copy())
    shift_jit = pl._shift_t.copy()
    with numpy_twins():  # the twin's forces through its D^T
        ref = PairList(x, gid, n_own, box, sigma + 0.3)
        assert np.array_equal(shift_jit, ref._shift_t)
        want_rows = ref.incidence_rows
        for got, want in zip(csr_jit, (want_rows.indptr, want_rows.indices, want_rows.data)):
            assert np.array_equal(got, want)
        assert np.array_equal(f_jit, ref.forces(x, sigma, k))
    if n_own == len(x):  # no ghosts: all forces are there, check the physics
        f_bf, _ = brute_force(wrap(x, box), box, sigma, k)
        assert np.abs(f_jit - f_bf).max() < 1e-12 * np.abs(f_bf).max()


@jit
@pytest.mark.parametrize("n_own,k", [(500, 1.0), (350, 2.5)])
def test_three_pass_forces_equal_the_fused_pass_bitwise(monkeypatch, n_own, k):
    """The three-pass form (separations, vectorised force factors, scatter) gives the fused
    kernel's forces bit for bit: with ghosts, k != 1, a pair at distance 0 and pairs out of
    contact; above THREE_PASS_MAX_PAIRS PairList uses the fused kernel, with the same
    result."""
    x, gid, n_own, box = _cloud(500, 0.8, 5, n_own)
    x = x + np.random.default_rng(8).uniform(-0.05, 0.05, x.shape)
    x[7] = x[3]  # coincident: r = 0 contributes nothing
    sigma = 1.1
    pl = PairList(x, gid, n_own, box, sigma + 0.3)
    a, b, shift = pl.a, pl.b, pl._shift_t
    assert np.any((a == 3) & (b == 7) | (a == 7) & (b == 3))
    fused = kernels.pair_forces(x, a, b, shift, None, sigma, k, n_own)
    three = kernels.pair_forces(x, a, b, shift, None, sigma, k, n_own,
                                kernels.pair_scratch(len(a)))
    assert np.array_equal(fused, three) and np.all(np.isfinite(three))
    assert np.array_equal(pl.forces(x, sigma, k), fused) and pl._scratch  # PairList's form
    monkeypatch.setattr(forces, "THREE_PASS_MAX_PAIRS", len(a) - 1)
    assert kernels.pair_scratch(len(a)) is None
    above = PairList(x, gid, n_own, box, sigma + 0.3)
    assert np.array_equal(above.forces(x, sigma, k), fused) and above._scratch == ()


def test_fire_step_kernels_equal_the_formulas():
    rng = np.random.default_rng(11)
    f, v = rng.standard_normal((2, 1000, 3))
    f[3] = 0.0
    u0 = rng.uniform(-0.1, 0.1, (1000, 3))
    terms = rng.standard_normal((1000, 3)) * 1e-3
    scale = np.ldexp(1.0, np.array([50, 52, 47]))
    assert np.array_equal(kernels.fire_terms(f, v), np.stack(
        [(f * v).sum(axis=1), (v * v).sum(axis=1), (f * f).sum(axis=1)], axis=1))
    assert np.array_equal(kernels.column_absmax(terms), np.abs(terms).max(axis=0))
    assert np.array_equal(kernels.scaled_int_sum(terms, scale),
                          np.rint(terms * scale).astype(np.int64).sum(axis=0))
    u, vv = u0.copy(), v.copy()
    moved = kernels.fire_move(u, vv, f, 0.07, True, 0.9, 0.013, 0.11)
    w = (v + 0.07 * f) * 0.9 + 0.013 * f
    assert np.array_equal(vv, w) and np.array_equal(u, u0 + 0.11 * w)
    assert moved == np.max((u * u).sum(axis=1))


def test_fused_fire_sums_equal_the_separate_kernels_bitwise():
    """fire_terms_max (terms and maxima in one pass, the maxima by bit patterns) and the
    branch-free 3-column scaled_int_sum give exactly the separate kernels' numbers,
    including signed zeros, ties at .5 (rint rounds them to even), and NaN."""
    rng = np.random.default_rng(5)
    f, v = rng.standard_normal((2, 999, 3))
    f[7] = -0.0
    v[7] = [np.inf, 0.0, 1.0]  # F.v = -0 * inf: NaN; v.v: inf
    out = np.empty_like(f)
    for compiled in (True, False):
        with _loops(compiled):
            terms, top = kernels.fire_terms_max(f, v, out)
            assert terms is out and np.array_equal(out, kernels.fire_terms(f, v), equal_nan=True)
        want = np.abs(out).max(axis=0)  # column 0 has inf*0 = NaN, column 1 an inf
        assert np.isnan(top[0]) and np.isnan(want[0]) and top[1] == want[1] == np.inf
        assert top[2] == want[2]
    g = np.abs(rng.standard_normal((5000, 3))) * np.array([1e-3, 1.0, 1e5])
    g[:, 0] *= np.sign(rng.standard_normal(5000))
    for terms in (g, np.array([[0.5, 1.5, 2.5], [-0.5, -1.5, -2.5], [3.5, -0.0, -7.5]])):
        top = np.abs(terms).max(axis=0)
        for scale in (np.ldexp(1.0, np.array([38 - math.frexp(t)[1] for t in top])),
                      np.ones(3), np.ldexp(1.0, np.array([50, 49, 51 - math.frexp(top[2])[1]]))):
            want = np.rint(terms * scale).astype(np.int64).sum(axis=0)
            assert np.array_equal(kernels.scaled_int_sum(terms, scale, top), want)
            assert np.array_equal(kernels.scaled_int_sum(terms, scale), want)
    # beyond 2**51 the bound sends it to the rint path, which stays exact
    big = np.array([[2.0 ** 52 + 2.0, 1.0, 1.0], [1.0, 1.0, 1.0]])
    assert np.array_equal(kernels.scaled_int_sum(big, np.ones(3), np.abs(big).max(axis=0)),
                          np.array([2 ** 52 + 3, 2, 2]))


def test_column_absmax_propagates_nan():
    terms = np.ones((5, 2))
    terms[2, 1] = np.nan
    got = kernels.column_absmax(terms)
    assert got[0] == 1.0 and np.isnan(got[1])


@jit
def test_packing_is_bitwise_the_same_without_numba(comm):
    with_jit = make_packing(comm, 250, 0.74, 3)
    with numpy_twins():
        without = make_packing(comm, 250, 0.74, 3)
    for attrs in (with_jit.attrs, without.attrs):
        attrs.pop("minimization_seconds")
    assert with_jit.attrs == without.attrs  # iterations, energy, z, max force, ...
    assert np.array_equal(with_jit.positions, without.positions)
    assert np.array_equal(with_jit.contacts, without.contacts)


@pytest.mark.parametrize("size,n,cutoff", [(4, 800, 1.4), (3, 60, 1.3), (5, 2000, 1.6)])
def test_halo_sends_cover_every_close_pair(size, n, cutoff):
    """Simulate ``size`` ranks owning SFC ranges; each ghost set must hold every
    other-rank particle within the cutoff of an own one (O(N^2) check)."""
    x, box, ncell, cid, ranges, mines, all_cells, owner = _sfc_ranks(n, size, cutoff, size)
    received = [set() for _ in range(size)]
    for r, (lo, hi) in enumerate(ranges):
        send, counts = kernels.halo_sends(cid[lo:hi], mines[r], all_cells, owner, ncell, r, size)
        for dest, part in zip(range(size), np.split(send, np.cumsum(counts)[:-1])):
            received[dest].update((lo + part).tolist())
    d = x[:, None, :] - x[None, :, :]
    d -= box * np.rint(d / box)
    close = np.sqrt((d * d).sum(-1)) < cutoff
    for s, (lo, hi) in enumerate(ranges):
        needed = set(np.flatnonzero(close[lo:hi].any(axis=0)).tolist()) - set(range(lo, hi))
        assert needed <= received[s]


@pytest.mark.parametrize("transverse", [False, True])
@pytest.mark.parametrize("add", ["none", "other", "same"])
def test_contact_product_equals_the_dense_blocks(transverse, add):
    """Rows of H x from incidences, with ghost partners, in two passes: the dense blocks."""
    rng = np.random.default_rng(11)
    n_own, n_ghost, k = 50, 20, 1.7
    p = np.repeat(np.arange(n_own), rng.integers(0, 9, n_own))  # rows, some empty
    q = rng.integers(0, n_own + n_ghost, len(p))
    order = np.lexsort((q, p))
    p, q = p[order], q[order]
    nrm = rng.normal(size=(len(p), 3))
    nrm /= np.linalg.norm(nrm, axis=1)[:, None]
    b = rng.normal(size=len(p)) if transverse else np.zeros(0)
    indptr = np.zeros(n_own + 1, np.int64)
    np.cumsum(np.bincount(p, minlength=n_own), out=indptr[1:])
    partner = q.astype(np.int32)
    x = rng.normal(size=(n_own + n_ghost, 3))
    w = rng.normal(size=(n_own, 3))
    # dense reference: blocks -(k n n^T + b (I - n n^T)) at (p, q), minus them at (p, p)
    ref = np.zeros((n_own, 3))
    for e in range(len(p)):
        nn = np.outer(nrm[e], nrm[e])
        blk = -(k * nn + (b[e] * (np.eye(3) - nn) if transverse else 0.0))
        ref[p[e]] += blk @ x[q[e]] - blk @ x[p[e]]
    if add != "none":
        ref += w
    rows_all = np.arange(n_own)
    results = []
    for compiled in (True, False):
        out = w.copy() if add == "same" else np.full((n_own, 3), np.nan)
        extra = {"none": None, "other": w, "same": out}[add]
        for rows in (rows_all[::2], rows_all[1::2]):  # in two passes, as the operator does
            with _loops(compiled):
                kernels.contact_product(indptr, partner, nrm, k, b, x[:n_own], x[n_own:],
                                    extra, rows, out)
        results.append(out)
    assert np.array_equal(results[0], results[1])
    assert np.abs(results[0] - ref).max() <= 1e-13 * np.abs(ref).max()

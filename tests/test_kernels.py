"""Compiled kernels against their numpy twins and against brute force.

The numpy twin of each kernel is the reference: a packing must be bitwise the
same with or without numba. The pair list is also checked against an O(N^2)
search, and the forces against the O(N^2) sum of ``contacts.brute_force``.
"""

import math
import numpy as np
import pytest

from granmpi import kernels
from granmpi.contacts import PairList, brute_force
from granmpi.decomposition import wrap
from granmpi.packing import make_packing

jit = pytest.mark.skipif(not kernels.JIT, reason="numba is not installed")


def _cloud(n, phi, seed, n_own=None, box_aspect=(1.0, 1.1, 0.9)):
    rng = np.random.default_rng(seed)
    box = np.array(box_aspect) * (n * np.pi / (6 * phi)) ** (1 / 3)
    x = rng.random((n, 3)) * box
    gid = rng.permutation(n) * 3 + 7  # global indices: not 0..n-1, not sorted
    return x, gid, (n if n_own is None else n_own), box


def _brute_pairs(x, gid, n_own, box, cutoff):
    d = x[:, None, :] - x[None, :, :]
    d -= box * np.rint(d / box)
    r = np.sqrt((d * d).sum(-1))
    a, b = np.nonzero((r <= cutoff) & (gid[:, None] < gid[None, :]))
    keep = (a < n_own) | (b < n_own)
    a, b = a[keep], b[keep]
    order = np.lexsort((gid[b], gid[a]))
    return a[order], b[order]


def _numpy_twin(monkeypatch):
    monkeypatch.setattr(kernels, "JIT", False)


@jit
@pytest.mark.parametrize("n,phi,cutoff,n_own", [
    (600, 0.7, 1.3, None),   # at least 3 cells per side: half-shell search
    (600, 0.7, 1.6, 400),    # with 200 ghosts: no ghost-ghost pairs
    (40, 0.6, 1.3, 30),      # fewer than 3 cells per side: full search
    (12, 0.3, 1.5, None),    # a single cell in some direction
])
def test_pair_list_matches_brute_force_and_numpy(monkeypatch, n, phi, cutoff, n_own):
    x, gid, n_own, box = _cloud(n, phi, n + 1, n_own)
    xw = wrap(x, box)
    a, b = kernels.pair_list(xw, gid, n_own, box, cutoff)
    ra, rb = _brute_pairs(xw, gid, n_own, box, cutoff)
    assert np.array_equal(a, ra) and np.array_equal(b, rb)
    _numpy_twin(monkeypatch)
    na, nb = kernels.pair_list(xw, gid, n_own, box, cutoff)
    assert np.array_equal(a, na) and np.array_equal(b, nb)


@jit
@pytest.mark.parametrize("n_own", [500, 350])
def test_incidence_and_forces_equal_numpy_bitwise(monkeypatch, n_own):
    x, gid, n_own, box = _cloud(500, 0.8, 5, n_own)
    x = x + np.random.default_rng(6).uniform(-0.05, 0.05, x.shape)  # not wrapped
    sigma, k = 1.1, 2.5
    pl = PairList(x, gid, n_own, box, sigma + 0.3)
    f_jit = pl.forces(x, sigma, k)
    csr_jit = (pl.Dt.indptr.copy(), pl.Dt.indices.copy(), pl.Dt.data.copy())
    shift_jit = pl._shift_t.copy()
    _numpy_twin(monkeypatch)
    ref = PairList(x, gid, n_own, box, sigma + 0.3)
    assert np.array_equal(shift_jit, ref._shift_t)
    for got, want in zip(csr_jit, (ref.Dt.indptr, ref.Dt.indices, ref.Dt.data)):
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
    monkeypatch.setattr(kernels, "THREE_PASS_MAX_PAIRS", len(a) - 1)
    assert kernels.pair_scratch(len(a)) is None
    above = PairList(x, gid, n_own, box, sigma + 0.3)
    assert np.array_equal(above.forces(x, sigma, k), fused) and above._scratch == ()


@jit
def test_fire_step_kernels_equal_numpy_bitwise(monkeypatch):
    rng = np.random.default_rng(11)
    f, v = rng.standard_normal((2, 1000, 3))
    f[3] = 0.0
    u0 = rng.uniform(-0.1, 0.1, (1000, 3))
    terms = rng.standard_normal((1000, 3)) * 1e-3
    scale = np.ldexp(1.0, np.array([50, 52, 47]))
    results = []
    for use_jit in (True, False):
        monkeypatch.setattr(kernels, "JIT", use_jit)
        out = {"terms": kernels.fire_terms(f, v), "absmax": kernels.column_absmax(terms),
               "sum": kernels.scaled_int_sum(terms, scale)}
        for mix in (True, False):
            u, vv = u0.copy(), v.copy()
            out[f"moved{mix}"] = kernels.fire_move(u, vv, f, 0.07, mix, 0.9, 0.013, 0.11)
            out[f"u{mix}"], out[f"v{mix}"] = u, vv
        results.append(out)
    for key in results[0]:
        assert np.array_equal(results[0][key], results[1][key]), key
    # and against the formulas written out
    assert np.array_equal(results[0]["absmax"], np.abs(terms).max(axis=0))
    assert np.array_equal(results[0]["sum"], np.rint(terms * scale).astype(np.int64).sum(axis=0))
    d = results[0]["uTrue"]
    assert results[0]["movedTrue"] == np.max((d * d).sum(axis=1))
    w = (v + 0.07 * f) * 0.9 + 0.013 * f
    assert np.array_equal(results[0]["vTrue"], w)
    assert np.array_equal(results[0]["uTrue"], u0 + 0.11 * w)


@jit
def test_fused_fire_sums_equal_the_separate_kernels_bitwise(monkeypatch):
    """fire_terms_max (terms and maxima in one pass, the maxima by bit patterns) and the
    branch-free 3-column scaled_int_sum give exactly the separate kernels' numbers,
    including signed zeros, ties at .5 (rint rounds them to even), and NaN."""
    rng = np.random.default_rng(5)
    f, v = rng.standard_normal((2, 999, 3))
    f[7] = -0.0
    v[7] = [np.inf, 0.0, 1.0]  # F.v = -0 * inf: NaN; v.v: inf
    out = np.empty_like(f)
    for use_jit in (True, False):
        monkeypatch.setattr(kernels, "JIT", use_jit)
        terms, top = kernels.fire_terms_max(f, v, out)
        assert terms is out and np.array_equal(out, kernels.fire_terms(f, v), equal_nan=True)
        want = np.abs(out).max(axis=0)  # column 0 has inf*0 = NaN, column 1 an inf
        assert np.isnan(top[0]) and np.isnan(want[0]) and top[1] == want[1] == np.inf
        assert top[2] == want[2]
    monkeypatch.setattr(kernels, "JIT", True)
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


@jit
def test_column_absmax_propagates_nan():
    terms = np.ones((5, 2))
    terms[2, 1] = np.nan
    got = kernels.column_absmax(terms)
    assert got[0] == 1.0 and np.isnan(got[1])


@jit
def test_packing_is_bitwise_the_same_without_numba(comm, monkeypatch):
    with_jit = make_packing(comm, 250, 0.74, 3)
    _numpy_twin(monkeypatch)
    without = make_packing(comm, 250, 0.74, 3)
    for attrs in (with_jit.attrs, without.attrs):
        attrs.pop("minimization_seconds")
    assert with_jit.attrs == without.attrs  # iterations, energy, z, max force, ...
    assert np.array_equal(with_jit.positions, without.positions)
    assert np.array_equal(with_jit.contacts, without.contacts)


@jit
@pytest.mark.parametrize("size,n,cutoff", [(4, 800, 1.4), (3, 60, 1.3), (5, 2000, 1.6)])
def test_halo_sends_equal_numpy_and_cover_every_close_pair(monkeypatch, size, n, cutoff):
    """Simulate ``size`` ranks owning SFC ranges; each ghost set must hold every
    other-rank particle within the cutoff of an own one (O(N^2) check)."""
    from granmpi.decomposition import ownership_range, sfc_order

    x, _, _, box = _cloud(n, 0.7, size)
    x = wrap(x[sfc_order(x, box, np.arange(n))], box)
    ncell = np.maximum(1, np.floor(box / cutoff)).astype(np.int64)
    c = np.minimum(np.floor(x / box * ncell).astype(np.int64), ncell - 1)
    cid = (c[:, 0] * ncell[1] + c[:, 1]) * ncell[2] + c[:, 2]
    ranges = [ownership_range(n, size, r) for r in range(size)]
    mines = [np.unique(cid[lo:hi]) for lo, hi in ranges]
    all_cells = np.concatenate(mines)
    owner = np.repeat(np.arange(size), [len(m) for m in mines])
    srt = np.argsort(all_cells, kind="stable")
    all_cells, owner = all_cells[srt], owner[srt]
    received = [set() for _ in range(size)]
    for r, (lo, hi) in enumerate(ranges):
        monkeypatch.setattr(kernels, "JIT", True)
        send, counts = kernels.halo_sends(cid[lo:hi], mines[r], all_cells, owner, ncell, r, size)
        monkeypatch.setattr(kernels, "JIT", False)
        ref_send, ref_counts = kernels.halo_sends(cid[lo:hi], mines[r], all_cells, owner, ncell, r, size)
        assert np.array_equal(send, ref_send) and np.array_equal(counts, ref_counts)
        for dest, part in zip(range(size), np.split(send, np.cumsum(counts)[:-1])):
            received[dest].update((lo + part).tolist())
    d = x[:, None, :] - x[None, :, :]
    d -= box * np.rint(d / box)
    close = np.sqrt((d * d).sum(-1)) < cutoff
    for s, (lo, hi) in enumerate(ranges):
        needed = set(np.flatnonzero(close[lo:hi].any(axis=0)).tolist()) - set(range(lo, hi))
        assert needed <= received[s]


@jit
@pytest.mark.parametrize("transverse", [False, True])
@pytest.mark.parametrize("add", ["none", "other", "same"])
def test_contact_product_equals_numpy_bitwise_and_dense(monkeypatch, transverse, add):
    """Rows of H x from incidences, with ghost partners: compiled = twin, = dense blocks."""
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
        monkeypatch.setattr(kernels, "JIT", compiled)
        out = w.copy() if add == "same" else np.full((n_own, 3), np.nan)
        extra = {"none": None, "other": w, "same": out}[add]
        for rows in (rows_all[::2], rows_all[1::2]):  # in two passes, as the operator does
            kernels.contact_product(indptr, partner, nrm, k, b, x[:n_own], x[n_own:],
                                    extra, rows, out)
        results.append(out)
    assert np.array_equal(results[0], results[1])
    assert np.abs(results[0] - ref).max() <= 1e-13 * np.abs(ref).max()

"""Observables against independent references written here, on 1, 2 and 3 ranks.

References: exact AR(1) statistics and hand-made blocks for BlockAverage; the
eigenvectors of the dense Hessian for ModeKineticEnergyCalculator; brute-force
lattice enumeration for WaveVectors; the O(N M) sum of complex exponentials for
StructureFactorCalculator; loops over the gathered contacts and minimum-image
distances for PsiCalculator and ContactStrainCalculator. Every rank gathers what
it needs, so assertions are on values all ranks share.
"""

import io

import h5py
import numpy as np
import pytest
from mpi4py import MPI

from granmpi.errors import InputError
from granmpi.observables import (BlockAverage, ContactStrainCalculator,
                                 ModeKineticEnergyCalculator, PsiCalculator,
                                 StructureFactorCalculator, WaveVectors)
from granmpi.operators import contact_laplacian, destroying, to_dense
from granmpi.packing import make_packing

from conftest import gather_rows

N, PHI, SEED, K_SPRING, MASS = 80, 0.74, 1, 1.7, 1.3


@pytest.fixture(scope="module")
def packing():
    return make_packing(MPI.COMM_WORLD, N, PHI, seed=SEED, spring_constant=K_SPRING)


@pytest.fixture(scope="module")
def geometry(packing):
    """Gathered positions and contacts, minimum-image unit vectors, distances, overlaps."""
    x = gather_rows(packing.comm, packing.positions)
    ij = gather_rows(packing.comm, packing.contacts).reshape(-1, 2)
    d = x[ij[:, 0]] - x[ij[:, 1]]
    d -= packing.box * np.rint(d / packing.box)
    r = np.linalg.norm(d, axis=1)
    return dict(x=x, i=ij[:, 0], j=ij[:, 1], d=d, n=d / r[:, None], r=r,
                h=packing.attrs["diameter"] - r)


def _mine(packing, full):
    """This rank's rows of a full (N, 3) or (3N,) array."""
    lo, hi = packing.offset, packing.offset + len(packing.positions)
    return np.asarray(full).reshape(-1, 3)[lo:hi].ravel()


def _vec(mat, packing, full):
    vec = mat.createVecRight()
    vec.setArray(_mine(packing, full))
    return vec


def _split(comm, full):
    """This rank's contiguous share of rows of an array every rank holds."""
    return np.array_split(full, comm.Get_size())[comm.Get_rank()]


# ------------------------------------------------------------------ BlockAverage

def test_block_average_levels_against_hand_made_blocks():
    """Every level's blocks, errors and lag-one correlations as numpy makes them."""
    x = np.random.default_rng(3).standard_normal((1000, 2)) + 5.0
    acc = BlockAverage(2)
    for t in range(31):
        acc.add(x[t])
    early = acc.result()
    assert acc.count == 31 and np.allclose(early["mean"], x[:31].mean(axis=0), rtol=1e-14)
    assert np.all(np.isnan(early["err"])) and not early["reliable"].any()  # one usable level
    for t in range(31, 1000):
        acc.add(x[t])
    lengths, counts, e, rho = acc.levels_table()
    assert list(lengths) == [1, 2, 4, 8, 16, 32] and list(counts) == [1000, 500, 250, 125, 62, 31]
    for b, n_b, e_b, rho_b in zip(lengths, counts, e, rho):
        means = x[:n_b * b].reshape(n_b, b, 2).mean(axis=1)
        assert np.allclose(e_b, means.std(axis=0) / np.sqrt(n_b - 1), rtol=1e-10)
        d = means - means.mean(axis=0)
        lag = (d[1:] * d[:-1]).sum(axis=0) / (n_b - 1) / means.var(axis=0)
        assert np.allclose(rho_b, lag, rtol=1e-9, atol=1e-12)
    out = acc.result()
    assert np.allclose(out["mean"], x.mean(axis=0), rtol=1e-14)
    # uncorrelated: the first level passes, and the error is the plain standard error
    assert np.allclose(out["err"], x.std(axis=0, ddof=1) / np.sqrt(1000), rtol=0.15)
    assert np.all(np.abs(out["tau"] - 0.5) < 0.15) and out["reliable"].all()
    with pytest.raises(InputError):
        BlockAverage(2, levels=1)
    with pytest.raises(ValueError):
        acc.add(np.zeros(3))


def test_block_average_ar1_statistics():
    """AR(1) x_t = rho x_{t-1} + sqrt(1 - rho^2) e_t: unit variance,
    tau = (1 + rho) / (2 (1 - rho))."""
    rho = np.repeat([0.0, 0.5, 0.8, 0.9], 6).reshape(4, 6)  # 6 independent series each
    n = 2**17 + 12345
    rng = np.random.default_rng(11)
    noise = rng.standard_normal((n, 4, 6)) * np.sqrt(1 - rho**2)
    acc = BlockAverage((4, 6))
    x = rng.standard_normal((4, 6))
    for t in range(n):
        x = rho * x + noise[t]
        acc.add(x)
    out = acc.result()
    tau = (1 + rho) / (2 * (1 - rho))
    err = np.sqrt(((1 + rho) / (1 - rho) - 2 * rho * (1 - rho**n) / (n * (1 - rho) ** 2)) / n)
    assert np.all(np.abs(out["mean"]) < 5 * err)
    assert np.all(np.abs(out["err"] / err - 1) < 0.3)
    assert np.all(np.abs(out["tau"] / tau - 1) < 0.3)
    assert np.all(np.abs(out["tau"].mean(axis=1) / tau[:, 0] - 1) < 0.12)
    assert np.all(np.abs(out["tau"][0] - 0.5) < 0.1)  # uncorrelated
    assert out["reliable"].all()  # n >= 100 tau


def test_block_average_short_correlated_series_is_unreliable():
    rng = np.random.default_rng(4)
    acc, x = BlockAverage(()), 0.0
    for _ in range(1000):  # rho = 0.95: tau = 19.5 samples, 26 independent samples
        x = 0.95 * x + rng.standard_normal()
        acc.add(x)
    out = acc.result()
    assert np.isfinite(out["err"]) and not out["reliable"]


@pytest.mark.parametrize("shape, cut", [((), 377), ((3,), 377), ((2, 2), 377), ((3,), 0)])
def test_block_average_restart_is_bitwise(shape, cut):
    """Stopped (mid-block after merges, or before any sample), written to HDF5 and read back."""
    rng = np.random.default_rng(5)
    x = np.cumsum(rng.standard_normal((1000,) + shape), axis=0) * 1e-3 + 7.0
    whole = BlockAverage(shape)
    for sample in x:
        whole.add(sample)
    first = BlockAverage(shape)
    for sample in x[:cut]:
        first.add(sample)
    buffer = io.BytesIO()
    with h5py.File(buffer, "w") as f:
        for key, value in first.state().items():
            f[key] = value
    with h5py.File(buffer, "r") as f:
        second = BlockAverage.from_state({key: f[key][()] for key in f})
    assert second.count == cut
    for sample in x[cut:]:
        second.add(sample)
    a, b = whole.result(), second.result()
    assert all(np.array_equal(a[key], b[key], equal_nan=True) for key in ("mean", "err", "tau"))
    assert np.array_equal(a["reliable"], b["reliable"]) and np.all(np.isfinite(a["err"]))
    broken = dict(first.state(), count=np.int64(cut + 1))
    with pytest.raises(InputError):
        BlockAverage.from_state(broken)


# ------------------------------------------------------------------ modes

@pytest.mark.invariance
def test_mode_projection_against_dense_eigenvectors(comm, packing, dense_h):
    _, e = np.linalg.eigh(dense_h)
    modes = np.r_[0, 3, 4, 17, np.arange(100, 110), 3 * N - 1]
    v = np.random.default_rng(6).standard_normal(3 * N)
    rows = slice(3 * packing.offset, 3 * (packing.offset + len(packing.positions)))
    projection = ModeKineticEnergyCalculator(comm, e[rows, modes].T, MASS)
    energies = projection.sample(v[rows])
    expected = 0.5 * MASS * (e[:, modes].T @ v) ** 2
    assert energies.shape == (len(modes),)
    assert np.allclose(energies, expected, rtol=1e-11, atol=1e-14)
    assert np.array_equal(np.concatenate(comm.allgather(energies)),
                          np.tile(energies, comm.Get_size()))
    with pytest.raises(InputError):
        ModeKineticEnergyCalculator(comm, e[rows, modes].T, 0.0)


# ------------------------------------------------------------------ wave vectors

def _half_lattice(nmax):
    """Every integer vector of [-nmax, nmax]^3 in the half space n_x > 0 or (0, >0, .)
    or (0, 0, >0)."""
    n = np.stack(np.meshgrid(*[np.arange(-m, m + 1) for m in nmax], indexing="ij"),
                 -1).reshape(-1, 3)
    upper = (n[:, 0] > 0) | ((n[:, 0] == 0) & ((n[:, 1] > 0) | ((n[:, 1] == 0) & (n[:, 2] > 0))))
    return n[upper]


def _check_selection(waves, full, full_bin, n_exact, per_bin):
    """waves' bins against the brute-force vectors ``full`` with their bin indices."""
    mine = {tuple(m) for m in waves.n}
    assert len(mine) == len(waves.n) and not mine & {tuple(-m) for m in waves.n}
    bins = np.unique(full_bin)
    assert np.array_equal(waves.total[n_exact:], [np.sum(full_bin == b) for b in bins])
    assert np.array_equal(waves.counts[n_exact:], np.minimum(waves.total[n_exact:], per_bin))
    assert not waves.exact[n_exact:].any()
    for g, b in enumerate(bins, start=n_exact):
        pool, chosen = full[full_bin == b], waves.n[waves.group == g]
        assert {tuple(m) for m in chosen} <= {tuple(m) for m in pool}
        # a random subset, not the first ones: n_x spread like the bin's
        if len(pool) > 4 * per_bin:
            spread = pool[:, 0].std() / np.sqrt(per_bin)
            assert abs(chosen[:, 0].mean() - pool[:, 0].mean()) < 5 * spread


def test_wave_vectors_cube_shells_and_bins():
    L = 10.0
    waves = WaveVectors([L, L, L], 2 * np.pi * 12 / L, shells=10, per_bin=40)
    # half of the representations of m as a sum of three squares
    assert np.array_equal(waves.counts[:10], [3, 6, 4, 3, 12, 12, 6, 15, 12, 12])
    assert waves.exact[:10].all()
    full = _half_lattice([12, 12, 12])
    m = (full**2).sum(axis=1)
    full, m = full[m <= 144], m[m <= 144]
    for g, shell in enumerate([1, 2, 3, 4, 5, 6, 8, 9, 10, 11]):
        assert {tuple(a) for a in waves.n[waves.group == g]} == {tuple(a) for a in full[m == shell]}
        assert np.isclose(waves.q[g], 2 * np.pi * np.sqrt(shell) / L, rtol=1e-14)
    beyond = m > 11
    bins = np.floor(np.sqrt(m[beyond]) - np.sqrt(11)).astype(int)  # width 2 pi / L in |q|
    _check_selection(waves, full[beyond], bins, 10, 40)  # the totals count |q| = q_max too
    q = 2 * np.pi * np.linalg.norm(waves.n, axis=1) / L
    assert np.allclose(waves.q, np.bincount(waves.group, weights=q) / waves.counts, rtol=1e-13)
    again = WaveVectors([L, L, L], 2 * np.pi * 12 / L, shells=10, per_bin=40)
    assert np.array_equal(again.n, waves.n)  # reproducible
    assert np.all(np.diff(waves.group) >= 0)


def test_wave_vectors_orthorhombic_box():
    box = np.array([4.0, 5.5, 7.25])
    q_max, shells, per_bin = 9.0, 6, 20
    waves = WaveVectors(box, q_max, shells=shells, per_bin=per_bin)
    full = _half_lattice(np.floor(q_max * box / (2 * np.pi)).astype(int))
    q = np.linalg.norm(2 * np.pi * full / box, axis=1)
    full, q = full[q <= q_max], q[q <= q_max]
    values, shell = np.unique(np.round(q, 9), return_inverse=True)
    for g in range(shells):
        assert {tuple(a) for a in waves.n[waves.group == g]} == {tuple(a) for a in full[shell == g]}
    beyond = shell >= shells
    bins = np.floor((q[beyond] - values[shells - 1]) / (2 * np.pi / box.min())).astype(int)
    _check_selection(waves, full[beyond], bins, shells, per_bin)
    assert waves.exact.sum() == shells and waves.counts[shells:].max() == per_bin


@pytest.mark.parametrize("q_max", [0.5 * 2 * np.pi / 7.0, 0.0, -1.0, np.nan, np.inf, "1"])
def test_wave_vectors_reject_bad_q_max(q_max):
    with pytest.raises(InputError):
        WaveVectors([5.0, 6.0, 7.0], q_max)


def test_wave_vectors_reject_absurd_sizes():
    with pytest.raises(InputError, match="kept"):
        WaveVectors([10.0] * 3, 2 * np.pi * 80 / 10, per_bin=10**7)
    with pytest.raises(InputError, match="grid points"):
        WaveVectors([100.0] * 3, 1e3)
    with pytest.raises(InputError):
        WaveVectors([10.0, 10.0], 1.0)


# ------------------------------------------------------------------ S_v(q)

@pytest.mark.invariance
def test_velocity_structure_against_direct_sum(comm):
    rng = np.random.default_rng(7)
    box, n_total = np.array([10.0, 10.0, 11.0]), 700  # several blocks of particles
    x, v = rng.random((n_total, 3)) * box, rng.standard_normal((n_total, 3))
    # chunks of > 512 one n_x
    waves = WaveVectors(box, 2 * np.pi * 15 / 10.0, shells=4, per_bin=600)
    assert np.bincount(waves.n[:, 0]).max() > 512
    sv = StructureFactorCalculator(comm, _split(comm, x), box, waves, n_total)
    q = 2 * np.pi * waves.n / box
    a = np.exp(-1j * (x @ q.T)).T @ v  # (M, 3)
    power = (np.abs(a) ** 2).sum(axis=1) / n_total
    expected = np.bincount(waves.group, weights=power) / waves.counts
    out = sv.sample(_split(comm, v))
    assert np.allclose(out, expected, rtol=1e-10)
    assert np.array_equal(sv.sample(_split(comm, v).ravel()), out)
    assert np.array_equal(np.concatenate(comm.allgather(out)), np.tile(out, comm.Get_size()))
    with pytest.raises(InputError):
        StructureFactorCalculator(comm, _split(comm, x), box + 1.0, waves, n_total)


def test_velocity_structure_flat_for_independent_velocities(comm):
    """v_i i.i.d. normal, variance s^2 per component: S_v(q) = 3 s^2 at every q."""
    rng = np.random.default_rng(8)
    box, n_total, s, n_samples = np.full(3, 12.0), 2000, 0.7, 30
    x = rng.random((n_total, 3)) * box
    waves = WaveVectors(box, 2 * np.pi * 8 / 12.0, shells=6, per_bin=24)
    sv = StructureFactorCalculator(comm, _split(comm, x), box, waves, n_total)
    mean = np.mean([sv.sample(_split(comm, s * rng.standard_normal((n_total, 3))))
                    for _ in range(n_samples)], axis=0)
    # each vector and sample: a sum of 3 near-exponential numbers of mean s^2
    sigma = np.sqrt(3.0) * s**2 / np.sqrt(waves.counts * n_samples)
    assert np.all(np.abs(mean - 3 * s**2) < 5 * sigma)
    overall = np.average(mean, weights=waves.counts)
    assert (abs(overall - 3 * s**2)
            < 4 * np.sqrt(3.0) * s**2 / np.sqrt(waves.counts.sum() * n_samples))


# ------------------------------------------------------------------ alignment

@pytest.mark.invariance
def test_contact_laplacian_is_the_contact_graph(packing, geometry):
    with destroying(contact_laplacian(packing)) as lap:
        dense = to_dense(lap)
    graph = np.zeros((N, N))
    np.add.at(graph, (geometry["i"], geometry["j"]), -1.0)
    np.add.at(graph, (geometry["j"], geometry["i"]), -1.0)
    graph[np.diag_indices(N)] = -graph.sum(axis=1)
    assert np.allclose(dense, np.kron(graph, np.eye(3)), rtol=0, atol=1e-15)


@pytest.mark.invariance
def test_alignment_against_contact_loop(comm, packing, geometry):
    rng = np.random.default_rng(9)
    v = rng.standard_normal((N, 3))
    v[[0, 5, 17]] = 0.0  # zero velocities contribute 0
    norm = np.linalg.norm(v, axis=1)
    vhat = np.divide(v, norm[:, None], out=np.zeros_like(v), where=norm[:, None] > 0)
    psi, count = np.zeros(N), np.zeros(N)
    for i, j in zip(geometry["i"], geometry["j"]):
        c = vhat[i] @ vhat[j]
        psi[i] += c
        psi[j] += c
        count[i] += 1
        count[j] += 1
    psi /= count
    with PsiCalculator(packing) as alignment:
        assert np.array_equal(gather_rows(comm, alignment.contact_counts), count)
        with destroying(_vec(alignment.laplacian, packing, v)) as vec:
            got = gather_rows(comm, alignment.sample(vec))
        with destroying(_vec(alignment.laplacian, packing,
                             np.tile([0.3, -1.0, 2.0], (N, 1)))) as vec:
            uniform = gather_rows(comm, alignment.sample(vec))
    assert np.allclose(got, psi, rtol=0, atol=1e-13)
    assert np.all(got[[0, 5, 17]] == 0.0)
    assert np.allclose(uniform, 1.0, rtol=0, atol=1e-13)


# ------------------------------------------------------------------ contact strain

def _true_stretch(geometry, u):
    """|x_i + u_i - (x_j + u_j)| - r, minimum image, of every contact."""
    u = u.reshape(-1, 3)
    d = geometry["d"] + u[geometry["i"]] - u[geometry["j"]]
    return np.linalg.norm(d, axis=1) - geometry["r"]


@pytest.mark.invariance
def test_contact_strain_potential_and_first_order_stretch(comm, packing, hessian, dense_h,
                                                          geometry):
    rng = np.random.default_rng(10)
    u = 1e-3 * rng.standard_normal(3 * N)
    tiny = 1e-7 * rng.standard_normal(3 * N)
    with ContactStrainCalculator(packing) as strain:
        with destroying(_vec(hessian, packing, u)) as vec:
            out = strain.sample(vec)
        with destroying(_vec(hessian, packing, tiny)) as vec:
            small = strain.sample(vec)
    assert np.isclose(out["potential"], u @ dense_h @ u / (2 * N), rtol=1e-10)
    stretch = _true_stretch(geometry, tiny)
    assert np.isclose(small["max_ratio"], np.max(stretch / geometry["h"]), rtol=1e-5)
    assert np.isclose(small["potential"], 0.5 * K_SPRING * np.sum(stretch**2) / N, rtol=1e-5)
    linear = np.einsum("ca,ca->c", geometry["n"], (u.reshape(-1, 3)[geometry["i"]]
                                                   - u.reshape(-1, 3)[geometry["j"]]))
    assert out["n_open"] == np.sum(linear > geometry["h"]) and small["n_open"] == 0
    assert comm.allgather((out, small)) == [(out, small)] * comm.Get_size()


def _opening(geometry, u, ks=range(3, 10)):
    """A scale of u that opens a few contacts (first order), chosen in a wide gap of ratios."""
    u = u.reshape(-1, 3)
    s = np.einsum("ca,ca->c", geometry["n"], u[geometry["i"]] - u[geometry["j"]])
    ratio = np.sort(s / geometry["h"])[::-1]
    k = max(ks, key=lambda k: ratio[k - 1] / ratio[k])
    return 2.0 / (ratio[k - 1] + ratio[k]), k


@pytest.mark.invariance
def test_contact_strain_opening_and_restart(comm, packing, hessian, geometry):
    rng = np.random.default_rng(12)
    u1, u2 = rng.standard_normal(3 * N), rng.standard_normal(3 * N)
    a1, k1 = _opening(geometry, u1)
    a2, k2 = _opening(geometry, u2)
    states = [a1 * u1, a2 * u2, np.zeros(3 * N)]
    opened = [_true_stretch(geometry, w) > geometry["h"] for w in states]
    assert [o.sum() for o in opened] == [k1, k2, 0]  # first order and true distances agree
    ever = opened[0] | opened[1]
    vecs = [_vec(hessian, packing, w) for w in states]
    with destroying(*vecs), ContactStrainCalculator(packing) as whole, \
            ContactStrainCalculator(packing) as first, ContactStrainCalculator(packing) as second:
        outs = [whole.sample(vec) for vec in vecs]
        first.sample(vecs[0])
        second.restore(first.state())
        for vec in vecs[1:]:
            second.sample(vec)
        assert [o["n_open"] for o in outs] == [k1, k2, 0]
        assert outs[0]["max_ratio"] > 1 and outs[2]["max_ratio"] == 0.0
        assert whole.max_ratio_seen == max(o["max_ratio"] for o in outs)
        assert np.array_equal(gather_rows(comm, whole.ever_opened), ever)
        assert whole.opened_fraction() == ever.sum() / packing.n_contacts
        assert second.opened_fraction() == whole.opened_fraction()
        assert second.max_ratio_seen == whole.max_ratio_seen
        assert np.array_equal(gather_rows(comm, second.ever_opened), ever)
        with pytest.raises(InputError):
            second.restore(dict(ever_opened=np.zeros(len(second.ever_opened) + 1, np.uint8),
                                max_ratio_seen=np.float64(0.0)))

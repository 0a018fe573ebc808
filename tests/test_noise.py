"""Philox against the Random123 known answers; the documented mapping; the normals' statistics.

No MPI: every rank computes the same numbers, which is the point.
"""

import contextlib
import math

import numpy as np
import pytest

from granmpi.errors import InputError
from granmpi.kernels import box_muller, numba_enabled, numpy_twins
from granmpi.noise import NORMAL_BOUND, normal_forces, philox4x32, philox4x64

# Random123 kat_vectors, philox4x32_10: (counter, key, result)
KAT = [
    ((0, 0, 0, 0), (0, 0), (0x6627E8D5, 0xE169C58D, 0xBC57AC4C, 0x9B00DBD8)),
    ((0xFFFFFFFF,) * 4, (0xFFFFFFFF,) * 2, (0x408F276D, 0x41C83B0E, 0xA20BC7C6, 0x6D5451FD)),
    ((0x243F6A88, 0x85A308D3, 0x13198A2E, 0x03707344), (0xA4093822, 0x299F31D0),
     (0xD16CFE09, 0x94FDCCEB, 0x5001E420, 0x24126EA1)),
]

# Random123 kat_vectors, philox4x64_10: (counter, key, result)
KAT64 = [
    ((0, 0, 0, 0), (0, 0),
     (0x16554D9ECA36314C, 0xDB20FE9D672D0FDC, 0xD7E772CEE186176B, 0x7E68B68AEC7BA23B)),
    ((2**64 - 1,) * 4, (2**64 - 1,) * 2,
     (0x87B092C3013FE90B, 0x438C3C67BE8D0224, 0x9CC7D7C69CD777B6, 0xA09CAEBF594F0BA0)),
    ((0x243F6A8885A308D3, 0x13198A2E03707344, 0xA4093822299F31D0, 0x082EFA98EC4E6C89),
     (0x452821E638D01377, 0xBE5466CF34E90C6C),
     (0xA528F45403E61D95, 0x38C72DBD566E9788, 0xA5A1610E72FD18B5, 0x57BD43B5E52B7FE6)),
]

N_SAMPLES = 100_000
_M64 = 2**64 - 1


def _philox4x64_python(counter, key):
    """Philox4x64-10 with Python integers, from the SC 2011 paper: the reference."""
    c, k = list(counter), list(key)
    for r in range(10):
        if r:
            k = [(k[0] + 0x9E3779B97F4A7C15) & _M64, (k[1] + 0xBB67AE8584CAA73B) & _M64]
        p0, p1 = 0xD2E7470EE14C6C93 * c[0], 0xCA5A826395121157 * c[2]
        c = [(p1 >> 64) ^ c[1] ^ k[0], p1 & _M64, (p0 >> 64) ^ c[3] ^ k[1], p0 & _M64]
    return c


def _documented_row(seed, step, g):
    """One particle's normals from the mapping in the module doc, in Python integers."""
    row = []
    for j in range(3 * g, 3 * g + 3):
        x = _philox4x64_python((j // 8, step, 0, 0), (seed, 0))[(j % 8) // 2]
        u1 = 1.0 - (x % 2**40) * 2.0**-40
        u2 = (x >> 40) * 2.0**-24
        r, theta = math.sqrt(-2.0 * math.log(u1)), 2.0 * math.pi * u2
        row.append(r * math.cos(theta) if j % 2 == 0 else r * math.sin(theta))
    return row


# ---------------------------------------------------------------- generators

@pytest.mark.parametrize("counter, key, expected", KAT)
def test_philox_known_answers(counter, key, expected):
    got = philox4x32(np.array([counter], dtype=np.uint32), np.array(key, dtype=np.uint32))
    assert got.dtype == np.uint32 and got.shape == (1, 4)
    assert tuple(int(x) for x in got[0]) == expected


def test_philox_vectorised_with_one_key_per_row():
    counters = np.array([c for c, _, _ in KAT], dtype=np.uint32)
    keys = np.array([k for _, k, _ in KAT], dtype=np.uint32)
    assert np.array_equal(philox4x32(counters, keys), np.array([e for _, _, e in KAT]))
    # one key for all rows: row 0 with key (0, 0) as above
    assert np.array_equal(philox4x32(np.zeros((5, 4), np.uint32), np.zeros(2, np.uint32)),
                          np.tile(np.array(KAT[0][2], dtype=np.uint32), (5, 1)))


def test_philox_refuses_words_beyond_32_bits():
    with pytest.raises(InputError, match="32-bit"):
        philox4x32(np.array([[2**32, 0, 0, 0]]), np.zeros(2, np.uint32))
    with pytest.raises(InputError, match="shape"):
        philox4x32(np.zeros((2, 3), np.uint32), np.zeros(2, np.uint32))


@pytest.mark.parametrize("counter, key, expected", KAT64)
def test_philox4x64_known_answers(counter, key, expected):
    """numpy's C Philox (what normal_forces uses) and the Python reference both."""
    got = philox4x64(np.array([counter], dtype=np.uint64), np.array(key, dtype=np.uint64))
    assert got.dtype == np.uint64 and got.shape == (1, 4)
    assert tuple(int(x) for x in got[0]) == expected
    assert tuple(_philox4x64_python(counter, key)) == expected


def test_numpy_philox_counter_semantics():
    """numpy increments the 256-bit counter (with carries) before each block."""
    rng = np.random.default_rng(3)
    key = rng.integers(0, 2**64, 2, dtype=np.uint64)
    for start in (0, 5, 2**64 - 2, 2**128 - 1, 2**256 - 1):
        words = [(start >> (64 * i)) & _M64 for i in range(4)]
        bitgen = np.random.Philox(counter=np.array(words, dtype=np.uint64), key=key)
        got = bitgen.random_raw(12).reshape(3, 4)
        for b in range(3):
            c = (start + 1 + b) % 2**256
            expected = _philox4x64_python([(c >> (64 * i)) & _M64 for i in range(4)],
                                          [int(k) for k in key])
            assert [int(x) for x in got[b]] == expected


def test_philox4x64_vectorised_and_checked():
    rng = np.random.default_rng(4)
    counters = rng.integers(0, 2**64, (6, 4), dtype=np.uint64)
    keys = rng.integers(0, 2**64, (6, 2), dtype=np.uint64)
    got = philox4x64(counters, keys)
    for c, k, row in zip(counters, keys, got):
        assert [int(x) for x in row] == _philox4x64_python([int(x) for x in c],
                                                            [int(x) for x in k])
    with pytest.raises(InputError, match="shape"):
        philox4x64(np.zeros((2, 3), np.uint64), np.zeros(2, np.uint64))
    with pytest.raises(InputError, match="64-bit"):
        philox4x64(np.array([[-1, 0, 0, 0]]), np.zeros(2, np.uint64))


# ---------------------------------------------------------------- the mapping

@pytest.mark.parametrize("seed, step, gid", [
    (0, 0, list(range(12))),  # step 0 and block 0: the counter before it wraps around
    (2**40 + 17, 2**33 + 9, [2**35 + 3, 2**35 + 4, 7, 0]),
    (2**64 - 1, 2**63 - 1, [2**63 - 1, 2**63 - 2, 2**62 + 5]),  # the largest of everything
    (12345, 7, list(range(99_990, 100_010))),
])
def test_exact_mapping(seed, step, gid):
    """The documented mapping, recomputed from a Python Philox4x64, for whole rows."""
    expected = np.array([_documented_row(seed, step, g) for g in gid])
    for g in (np.array(gid, dtype=np.int64), np.array(gid, dtype=np.uint64)):
        got = normal_forces(seed, step, g)
        assert got.shape == (len(gid), 3) and got.dtype == np.float64
        # the bits are exact; ln, sqrt, cos and sin may differ by an ulp or two
        assert np.abs(got - expected).max() <= 1e-14


def test_box_muller_bounds_and_grid():
    """The extreme words: |n| reaches NORMAL_BOUND and no further; u1 = 1 gives 0."""
    a_max, b = 2**40 - 1, np.array([0, 2**22, 2**23, 2**24 - 1], dtype=np.uint64)
    words = np.concatenate([(b << np.uint64(40)) | np.uint64(a_max), b << np.uint64(40)])
    out = np.empty(2 * len(words))
    box_muller(words.copy(), out)
    theta = 2 * np.pi * b.astype(float) / 2**24
    r = math.sqrt(-2 * math.log(2.0**-40))
    assert math.isclose(r, NORMAL_BOUND, rel_tol=1e-15) and NORMAL_BOUND < 16
    assert np.allclose(out[:8:2], r * np.cos(theta), rtol=0, atol=1e-14)
    assert np.allclose(out[1:8:2], r * np.sin(theta), rtol=0, atol=1e-14)
    assert np.array_equal(out[8:], np.zeros(8))  # a = 0: u1 = 1, r = 0
    assert np.abs(out).max() <= NORMAL_BOUND


@pytest.mark.parametrize("compiled", [True, False])
def test_box_muller_is_the_documented_transform(compiled):
    """The compiled transform and its numpy twin (against each other in
    tests/test_kernels.py) are both the documented r cos(theta), r sin(theta) (the angle
    tables) to 1e-14."""
    if compiled and not numba_enabled():
        pytest.skip("numba not in use")
    words = np.random.default_rng(5).integers(0, 2**64, 70_000, dtype=np.uint64,
                                              endpoint=False)
    words[:4] = [0, 2**64 - 1, 2**40 - 1, np.uint64(2**23) << np.uint64(40)]
    out = [np.full(2 * len(words), np.nan)]
    with contextlib.nullcontext() if compiled else numpy_twins():
        box_muller(words, out[0])
    a = (words & np.uint64(2**40 - 1)).astype(float)
    b = (words >> np.uint64(40)).astype(float)
    r = np.sqrt(-2.0 * np.log(1.0 - a * 2.0**-40))
    theta = 2.0 * np.pi * b * 2.0**-24
    for got in out:
        assert np.abs(got[0::2] - r * np.cos(theta)).max() <= 1e-14
        assert np.abs(got[1::2] - r * np.sin(theta)).max() <= 1e-14


# ---------------------------------------------------------------- statistics

@pytest.fixture(scope="module")
def samples():
    gid = np.arange(N_SAMPLES)
    return normal_forces(12345, 7, gid), normal_forces(12345, 8, gid)


def test_moments(samples):
    z, _ = samples
    n = len(z)
    assert z.shape == (N_SAMPLES, 3) and z.dtype == np.float64
    assert np.all(np.abs(z.mean(axis=0)) < 5 / np.sqrt(n))
    assert np.all(np.abs(z.var(axis=0) - 1) < 5 * np.sqrt(2 / n))
    # Gaussian, not just unit variance: skewness 0 and kurtosis 3
    assert np.all(np.abs((z**3).mean(axis=0)) < 5 * np.sqrt(15 / n))
    assert np.all(np.abs((z**4).mean(axis=0) - 3) < 5 * np.sqrt(96 / n))
    assert np.abs(z).max() <= NORMAL_BOUND


def test_distribution(samples):
    """The whole distribution: the fraction beyond each threshold, all components."""
    z = np.concatenate(samples).ravel()
    for t in (0.5, 1.0, 2.0, 3.0):
        p = math.erfc(t / math.sqrt(2))
        assert abs(np.mean(np.abs(z) > t) - p) < 5 * math.sqrt(p * (1 - p) / len(z))


def test_no_correlations(samples):
    z, z_next = samples
    limit = 5 / np.sqrt(len(z))
    pairs = [(z[:, 0], z[:, 1]), (z[:, 0], z[:, 2]), (z[:, 1], z[:, 2])]  # components
    pairs += [(z[:, a], z_next[:, a]) for a in range(3)]  # consecutive steps
    pairs += [(z[:-1, a], z[1:, a]) for a in range(3)]  # neighbouring particles
    pairs += [(z[:-1, 2], z[1:, 0]), (z[:, 0], z_next[:, 2]), (z[:, 2], z_next[:, 0])]
    flat = z.ravel()
    pairs += [(flat[0:-8:2], flat[8::2]), (flat[:-1], flat[1:])]  # neighbouring blocks, words
    for x, y in pairs:
        assert abs(np.corrcoef(x, y)[0, 1]) < limit
        # the two normals of a Box-Muller pair share a radius: their squares must not
        # correlate either (they would if the radius were reused or the bits overlapped)
        assert abs(np.corrcoef(x**2, y**2)[0, 1]) < limit
    # same particle, steps 2**32 apart, and seeds that differ in the top bit only
    far = normal_forces(12345, 7 + 2**32, np.arange(N_SAMPLES))
    assert abs(np.corrcoef(z.ravel(), far.ravel())[0, 1]) < limit
    top = normal_forces(12345 + 2**63, 7, np.arange(N_SAMPLES))
    assert abs(np.corrcoef(z.ravel(), top.ravel())[0, 1]) < limit


def test_rows_do_not_depend_on_the_other_particles():
    gid = np.arange(0, 50_000, 3, dtype=np.int64)
    full = normal_forces(99, 4, gid)
    rng = np.random.default_rng(0)
    subset = np.sort(rng.choice(len(gid), 200, replace=False))
    assert np.array_equal(normal_forces(99, 4, gid[subset]), full[subset])
    shuffled = rng.permutation(len(gid))
    assert np.array_equal(normal_forces(99, 4, gid[shuffled]), full[shuffled])
    # split as two ranks would hold them
    assert np.array_equal(np.concatenate([normal_forces(99, 4, gid[:777]),
                                          normal_forces(99, 4, gid[777:])]), full)


def test_contiguous_ranges_match_single_particles():
    """The fast path (one run of blocks, any alignment) against one particle at a time."""
    full = normal_forces(5, 11, np.arange(1000, 1200))
    rows = np.array([normal_forces(5, 11, np.array([g]))[0] for g in range(1000, 1200)])
    assert np.array_equal(full, rows)
    for start in range(8):  # every offset of 3 g in a block of 8 normals
        for length in (1, 2, 3, 7, 8, 9, 17):
            part = normal_forces(5, 11, np.arange(1000 + start, 1000 + start + length))
            assert np.array_equal(part, full[start:start + length])
    # other integer types, repeated and unsorted particles, a far one
    g = np.array([1100, 1003, 1100, 1199, 1004], dtype=np.int32)
    assert np.array_equal(normal_forces(5, 11, g), full[g - 1000])
    far = np.array([1003, 2**62 + 1, 1004])
    got = normal_forces(5, 11, far)
    assert np.array_equal(got[[0, 2]], full[[3, 4]])
    assert np.array_equal(got[1], normal_forces(5, 11, far[1:2])[0])
    assert normal_forces(5, 11, np.array([], dtype=np.int64)).shape == (0, 3)


def test_keys_and_counters_all_matter():
    gid = np.array([0, 1, 2**32, 2**40 + 5])
    base = normal_forces(1, 3, gid)
    assert len({tuple(row) for row in base}) == 4
    for other in (normal_forces(2, 3, gid), normal_forces(1 + 2**32, 3, gid),
                  normal_forces(1 + 2**63, 3, gid), normal_forces(1, 4, gid),
                  normal_forces(1, 3 + 2**32, gid), normal_forces(1, 3 + 2**62, gid)):
        assert not np.any(other == base)
    # the particle index in full: rows 2**61 apart differ
    assert not np.any(normal_forces(1, 3, gid + 2**61) == base)


@pytest.mark.parametrize("kwargs", [dict(seed=-1), dict(seed=2**64), dict(step=-1),
                                    dict(step=2**63), dict(step=1.5),
                                    dict(gid=np.array([-1])), dict(gid=np.array([2, -1])),
                                    dict(gid=np.array([2**63], dtype=np.uint64)),
                                    dict(gid=np.array([5, 2**63], dtype=np.uint64)),
                                    dict(gid=np.zeros((2, 2), int)),
                                    dict(gid=np.array([0.5]))])
def test_bad_arguments(kwargs):
    args = dict(seed=0, step=0, gid=np.arange(3))
    args.update(kwargs)
    with pytest.raises(InputError):
        normal_forces(**args)

"""Philox4x32-10 against the Random123 known answers; the normal numbers' statistics.

No MPI: every rank computes the same numbers, which is the point.
"""

import numpy as np
import pytest

from granmpi.errors import InputError
from granmpi.noise import NORMAL_BOUND, normal_forces, philox4x32

# Random123 kat_vectors, philox4x32_10: (counter, key, result)
KAT = [
    ((0, 0, 0, 0), (0, 0), (0x6627E8D5, 0xE169C58D, 0xBC57AC4C, 0x9B00DBD8)),
    ((0xFFFFFFFF,) * 4, (0xFFFFFFFF,) * 2, (0x408F276D, 0x41C83B0E, 0xA20BC7C6, 0x6D5451FD)),
    ((0x243F6A88, 0x85A308D3, 0x13198A2E, 0x03707344), (0xA4093822, 0x299F31D0),
     (0xD16CFE09, 0x94FDCCEB, 0x5001E420, 0x24126EA1)),
]

N_SAMPLES = 100_000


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


def test_no_correlations(samples):
    z, z_next = samples
    limit = 5 / np.sqrt(len(z))
    pairs = [(z[:, 0], z[:, 1]), (z[:, 0], z[:, 2]), (z[:, 1], z[:, 2])]  # components
    pairs += [(z[:, a], z_next[:, a]) for a in range(3)]  # consecutive steps
    pairs += [(z[:-1, a], z[1:, a]) for a in range(3)]  # neighbouring particles
    pairs += [(z[:, 0], z_next[:, 2]), (z[:, 2], z_next[:, 0])]  # block 1 vs block 0
    for x, y in pairs:
        assert abs(np.corrcoef(x, y)[0, 1]) < limit
    # same particle, steps 2**32 apart: the high word of the step is used
    far = normal_forces(12345, 7 + 2**32, np.arange(N_SAMPLES))
    assert abs(np.corrcoef(z.ravel(), far.ravel())[0, 1]) < limit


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


def test_keys_and_counters_all_matter():
    gid = np.array([0, 1, 2**32, 2**40 + 5])
    base = normal_forces(1, 3, gid)
    assert len({tuple(row) for row in base}) == 4  # high word of gid used
    for other in (normal_forces(2, 3, gid), normal_forces(1 + 2**32, 3, gid),
                  normal_forces(1, 4, gid), normal_forces(1, 3 + 2**32, gid)):
        assert not np.any(other == base)


def test_exact_mapping_of_the_first_block():
    """The documented mapping, recomputed from philox4x32 for one particle."""
    seed, step, g = 2**40 + 17, 2**33 + 9, 2**35 + 3
    key = np.array([seed & 0xFFFFFFFF, seed >> 32], dtype=np.uint32)
    blocks = [philox4x32(np.array([[g & 0xFFFFFFFF, g >> 32, step & 0xFFFFFFFF,
                                    (step >> 32) | (b << 31)]], dtype=np.uint32), key)[0]
              for b in (0, 1)]
    normals = []
    for x in blocks:
        x = [int(w) for w in x]
        u1 = (((x[0] >> 5) * 2**26 + (x[1] >> 6)) + 1) / 2.0**53
        u2 = ((x[2] >> 5) * 2**26 + (x[3] >> 6)) / 2.0**53
        r = np.sqrt(-2 * np.log(u1))
        normals += [r * np.cos(2 * np.pi * u2), r * np.sin(2 * np.pi * u2)]
    got = normal_forces(seed, step, np.array([g]))[0]
    assert np.allclose(got, [normals[0], normals[1], normals[2]], rtol=1e-15, atol=1e-15)


@pytest.mark.parametrize("kwargs", [dict(seed=-1), dict(seed=2**64), dict(step=-1),
                                    dict(step=2**63), dict(step=1.5),
                                    dict(gid=np.array([-1])), dict(gid=np.zeros((2, 2), int)),
                                    dict(gid=np.array([0.5]))])
def test_bad_arguments(kwargs):
    args = dict(seed=0, step=0, gid=np.arange(3))
    args.update(kwargs)
    with pytest.raises(InputError):
        normal_forces(**args)

"""The Box-Muller transform of the random force: 64-bit words to pairs of normal numbers.

Word ``x`` gives ``a = x mod 2**40`` and ``b = x >> 40`` (24 bits),
``u1 = 1 - a 2**-40`` in (0, 1] and ``u2 = b 2**-24`` in [0, 1) (both exact
doubles), ``r = sqrt(-2 ln u1)``, ``theta = 2 pi u2``, and the pair
``(r cos theta, r sin theta)`` (:mod:`granmpi.noise` has the whole mapping).
cos and sin of the 2**24 angles are the product of two 4096-entry tables of
unit complex numbers, ``exp(2 pi i hi 2**-12) exp(2 pi i lo 2**-24)`` for
``b = 2**12 hi + lo``: the same numbers to an ulp or two, at a fraction of
the cost of cos and sin without numpy's SIMD versions of them.

Not bitwise: the compiled loop takes ln and sqrt from the C library (through
LLVM), numpy from its own loops, which on some processors are SIMD versions
that differ from the C library's by an ulp. The two agree to 1e-15 of
:data:`~granmpi.noise.NORMAL_BOUND`; every rank of a run takes the same path,
so the random force stays rank-independent.
"""

import numpy as np

from .registry import kernel

__all__ = ["box_muller", "RADIUS_BITS", "ANGLE_BITS", "CHUNK"]

RADIUS_BITS, ANGLE_BITS = 40, 24
CHUNK = 32768  # words (Box-Muller pairs) per chunk of the numpy twin and of noise's draws

_EXPONENT = np.uint64(0x3FF0000000000000)  # the bits of 1.0
_RADIUS_MASK = np.uint64(2**RADIUS_BITS - 1)
_ANGLE_SHIFT = np.uint64(RADIUS_BITS)
_SPLIT = ANGLE_BITS // 2
_LOW_MASK = np.uint64(2**_SPLIT - 1)
_HIGH_SHIFT = np.uint64(_SPLIT)
TURNS_HIGH = np.exp(2j * np.pi * (np.arange(2**_SPLIT) / 2.0**_SPLIT))
TURNS_LOW = np.exp(2j * np.pi * (np.arange(2**_SPLIT) / 2.0**ANGLE_BITS))
# u1 = 1 - a 2**-40 = 4097 - 4096 (1 + a 2**-52): both steps exact (a < 2**40)
_RADIUS_SCALE = float(2 ** (52 - RADIUS_BITS))


def _box_muller_numpy(words, out, turns_high, turns_low):
    """On chunks of CHUNK words through scratch arrays that stay in cache."""
    m = len(words)
    size = min(m, CHUNK)
    radius_bits, angle_bits = np.empty(size, dtype=np.uint64), np.empty(size, dtype=np.uint64)
    high = np.empty(size, dtype=np.intp)
    turn, low_turn = np.empty(size, dtype=np.complex128), np.empty(size, dtype=np.complex128)
    pairs = out.reshape(-1, 2)
    for start in range(0, m, CHUNK):
        stop = min(start + CHUNK, m)
        k = stop - start
        w, rb, ab, hi = words[start:stop], radius_bits[:k], angle_bits[:k], high[:k]
        e, e_low = turn[:k], low_turn[:k]
        r = rb.view(np.float64)
        # radius: 1 + a 2**-52 -> u1 = 4097 - 4096 (1 + a 2**-52) = 1 - a 2**-40
        np.bitwise_and(w, _RADIUS_MASK, out=rb)
        rb |= _EXPONENT
        r *= -_RADIUS_SCALE
        r += _RADIUS_SCALE + 1.0
        np.log(r, out=r)
        r *= -2.0
        np.sqrt(r, out=r)
        # angle: b = w >> 40, then its two halves through the tables
        np.right_shift(w, _ANGLE_SHIFT, out=ab)
        np.right_shift(ab, _HIGH_SHIFT, out=hi, casting="unsafe")
        np.take(turns_high, hi, out=e, mode="wrap")  # "raise" would copy
        np.bitwise_and(ab, _LOW_MASK, out=ab)
        np.take(turns_low, ab.view(np.intp), out=e_low, mode="wrap")
        e *= e_low
        np.multiply(e.view(np.float64).reshape(k, 2), r[:, None], out=pairs[start:stop])


@kernel(twin=_box_muller_numpy, bitwise=False)
def _box_muller(words, out, turns_high, turns_low):
    for q in range(words.shape[0]):
        w = words[q]
        u1 = 1.0 - np.float64(w & _RADIUS_MASK) * 2.0**-RADIUS_BITS  # exact
        r = np.sqrt(-2.0 * np.log(u1))
        b = w >> _ANGLE_SHIFT
        e = turns_high[np.intp(b >> _HIGH_SHIFT)] * turns_low[np.intp(b & _LOW_MASK)]
        out[2 * q] = e.real * r
        out[2 * q + 1] = e.imag * r


def box_muller(words, out):
    """Normal pairs of 64-bit ``words`` (m,) into ``out`` (2m,), as the module doc says."""
    _box_muller(words, out, TURNS_HIGH, TURNS_LOW)

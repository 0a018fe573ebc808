"""Counter-based random numbers keyed by (seed, step, particle, component), never by rank.

The random force on a particle must not depend on which rank owns it, nor on
which other particles are drawn with it, nor on how many steps were taken in
one call: a counter-based generator gives exactly that. Each number is a pure
function of a 128-bit counter and a 64-bit key, evaluated here with
Philox4x32-10 (Salmon, Moraes, Dror, Shaw, "Parallel random numbers: as easy
as 1, 2, 3", SC 2011), vectorised in numpy. The 32 x 32 -> 64-bit products
are done in uint64 and split into high and low words. :func:`philox4x32`
reproduces the Random123 known-answer vectors of ``philox4x32_10``.

Mapping used by :func:`normal_forces` (the exact bits, so that any other
implementation can reproduce a run). For particle ``g`` (global index,
0 <= g < 2**63), step ``s`` (0 <= s < 2**63) and seed ``S`` (0 <= S < 2**64):

- key = (S mod 2**32, S >> 32);
- two counters per particle, block b = 0 and b = 1:
  ``(g mod 2**32, g >> 32, s mod 2**32, (s >> 32) | (b << 31))``
  (bit 31 of the last word, the top bit of the step, marks the second block);
- each block gives four 32-bit words x0, x1, x2, x3 and two 53-bit integers
  ``k1 = (x0 >> 5) * 2**26 + (x1 >> 6)``, ``k2 = (x2 >> 5) * 2**26 + (x3 >> 6)``;
- uniforms ``u1 = (k1 + 1) * 2**-53`` in (0, 1] and ``u2 = k2 * 2**-53`` in
  [0, 1). Both are exact doubles with 53 random bits. (A grid (k + 1/2) * 2**-53
  strictly inside (0, 1) does not exist in double precision: its top point
  would round to 1. What matters, u1 > 0 for the logarithm, holds.)
- Box-Muller: ``r = sqrt(-2 ln u1)``, ``n0 = r cos(2 pi u2)``, ``n1 = r sin(2 pi u2)``;
- components: x = n0 of block 0, y = n1 of block 0, z = n0 of block 1 (n1 of
  block 1 is not used).

Every normal number is bounded: ``|n| <= sqrt(-2 ln 2**-53) < 8.58``
(:data:`NORMAL_BOUND`).
"""

import math
import numbers

import numpy as np

from .errors import InputError

__all__ = ["philox4x32", "normal_forces", "NORMAL_BOUND"]

_MASK = np.uint64(0xFFFFFFFF)
_SHIFT = np.uint64(32)
_M0, _M1 = np.uint64(0xD2511F53), np.uint64(0xCD9E8D57)
_W0, _W1 = np.uint64(0x9E3779B9), np.uint64(0xBB67AE85)
ROUNDS = 10
_CHUNK = 8192  # particles per block of work (2 * 8192 counters)

NORMAL_BOUND = math.sqrt(-2.0 * math.log(2.0**-53))
_TWO_PI = 2.0 * math.pi


def _rounds(c0, c1, c2, c3, k0, k1, rounds=ROUNDS):
    """Philox4x32 on uint64 arrays holding 32-bit words (the words are not checked).

    Works in place on copies of the counter words, with two product buffers:
    about twice as fast as building new arrays every round.
    """
    c0, c1, c2, c3 = (np.array(c, dtype=np.uint64) for c in np.broadcast_arrays(c0, c1, c2, c3))
    p0, p1 = np.empty_like(c0), np.empty_like(c0)
    for r in range(rounds):
        if r:  # the key is bumped before every round but the first
            k0 = (k0 + _W0) & _MASK
            k1 = (k1 + _W1) & _MASK
        np.multiply(c0, _M0, out=p0)  # < 2**64: exact in uint64
        np.multiply(c2, _M1, out=p1)
        # (c0, c1, c2, c3) <- (hi(p1) ^ c1 ^ k0, lo(p1), hi(p0) ^ c3 ^ k1, lo(p0))
        np.right_shift(p1, _SHIFT, out=c0)
        c0 ^= c1
        c0 ^= k0
        np.bitwise_and(p1, _MASK, out=c1)
        np.right_shift(p0, _SHIFT, out=c2)
        c2 ^= c3
        c2 ^= k1
        np.bitwise_and(p0, _MASK, out=c3)
    return c0, c1, c2, c3


def _words(array, name, width):
    a = np.asarray(array)
    if a.dtype.kind not in "ui" or a.shape[-1:] != (width,):
        raise InputError(f"{name} must be an integer array of shape (..., {width}), "
                         f"got {a.dtype} {a.shape}")
    if a.size and (a.min() < 0 or a.max() > 0xFFFFFFFF):
        raise InputError(f"{name} must hold 32-bit unsigned words (0 .. 2**32 - 1)")
    return a.astype(np.uint64)


def philox4x32(counter, key):
    """Philox4x32-10 of ``counter`` (n, 4) under ``key`` (2,) or (n, 2); (n, 4) uint32."""
    c = _words(counter, "counter", 4).reshape(-1, 4)
    k = _words(key, "key", 2)
    if k.ndim == 2 and k.shape[0] != c.shape[0]:
        raise InputError(f"key must have shape (2,) or ({c.shape[0]}, 2), got {k.shape}")
    out = _rounds(c[:, 0], c[:, 1], c[:, 2], c[:, 3], k[..., 0], k[..., 1])
    return np.stack(out, axis=1).astype(np.uint32)


def _check_int(name, value, limit):
    if (not isinstance(value, numbers.Integral) or isinstance(value, bool)
            or not 0 <= int(value) < limit):
        raise InputError(f"{name} must be an integer in [0, 2**{limit.bit_length() - 1}), "
                         f"got {value!r}")
    return int(value)


def normal_forces(seed, step, gid):
    """Standard normal numbers (n, 3) for the particles ``gid`` at ``step`` (see module doc).

    A pure function of (seed, step, gid[i]) for each row: the rows do not
    depend on which or how many other particles are asked for.
    """
    seed = _check_int("seed", seed, 2**64)
    step = _check_int("step", step, 2**63)
    g = np.asarray(gid)
    if g.ndim != 1 or (g.size and g.dtype.kind not in "ui"):
        raise InputError(f"gid must be a 1-D integer array, got {g.dtype} {g.shape}")
    if g.size and g.min() < 0:
        raise InputError("gid must be non-negative")
    out = np.empty((len(g), 3))
    for start in range(0, len(g), _CHUNK):  # chunks that stay in cache: twice as fast
        _normal_block(seed, step, g[start:start + _CHUNK].astype(np.uint64),
                      out[start:start + _CHUNK])
    return out


def _normal_block(seed, step, g, out):
    n = len(g)
    g = np.tile(g, 2)  # block 0, then block 1
    c2 = np.full(2 * n, step & 0xFFFFFFFF, dtype=np.uint64)
    c3 = np.full(2 * n, step >> 32, dtype=np.uint64)
    c3[n:] |= np.uint64(1 << 31)
    k0, k1 = np.uint64(seed & 0xFFFFFFFF), np.uint64(seed >> 32)
    x0, x1, x2, x3 = _rounds(g & _MASK, g >> _SHIFT, c2, c3, k0, k1)
    # 53-bit integers; below 2**53, so the conversion to double is exact
    k1 = ((x0 >> np.uint64(5)) << np.uint64(26)) | (x1 >> np.uint64(6))
    k2 = ((x2 >> np.uint64(5)) << np.uint64(26)) | (x3 >> np.uint64(6))
    u1 = np.ldexp(k1.astype(np.float64) + 1.0, -53)  # (0, 1]
    angle = _TWO_PI * np.ldexp(k2.astype(np.float64), -53)  # 2 pi [0, 1)
    r = np.sqrt(-2.0 * np.log(u1))
    out[:, 0] = r[:n] * np.cos(angle[:n])
    out[:, 1] = r[:n] * np.sin(angle[:n])
    out[:, 2] = r[n:] * np.cos(angle[n:])

"""Counter-based random numbers keyed by (seed, step, particle, component), never by rank.

The random force on a particle must not depend on which rank owns it, nor on
which other particles are drawn with it, nor on how many steps were taken in
one call: a counter-based generator gives exactly that. Each number is a pure
function of a 256-bit counter and a 128-bit key, evaluated with
Philox4x64-10 (Salmon, Moraes, Dror, Shaw, "Parallel random numbers: as easy
as 1, 2, 3", SC 2011) as numpy implements it in C (``numpy.random.Philox``;
:func:`philox4x64` and the tests check it against the Random123 known-answer
vectors of ``philox4x64_10``). :func:`philox4x32` (Philox4x32-10 vectorised in
numpy, also checked against Random123) is kept for other uses; the random
force no longer uses it.

Mapping used by :func:`normal_forces` (the exact bits, so that any other
implementation can reproduce a run). For seed ``S`` (0 <= S < 2**64), step
``s`` (0 <= s < 2**63) and particle ``g`` (global index, 0 <= g < 2**63):

- the normal numbers of one (S, s) form a stream n_0, n_1, ...; particle g
  takes ``x, y, z = n_{3g}, n_{3g+1}, n_{3g+2}``;
- n_j comes from Philox4x64-10 block ``c = j // 8`` with key ``(S, 0)`` and
  counter ``(c, s, 0, 0)`` (words in Random123 order, ``ctr.v[0]`` first);
  the block's 64-bit output words are x_0, x_1, x_2, x_3;
- word ``x = x_w`` with ``w = (j mod 8) // 2`` gives one Box-Muller pair:
  ``a = x mod 2**40`` and ``b = x >> 40`` (24 bits),
  ``u1 = 1 - a * 2**-40`` in (0, 1] and ``u2 = b * 2**-24`` in [0, 1) (both
  exact doubles), ``r = sqrt(-2 ln u1)``, ``theta = 2 pi u2``;
- ``n_j = r cos(theta)`` for even j, ``n_j = r sin(theta)`` for odd j.

So one block serves 8/3 particles and every generated number is used: a
particle costs 1.5 words, 3/8 of a block. The bits are exact; the normal
numbers agree with another implementation to the accuracy of its ln, sqrt,
cos and sin (a few ulp). 40 bits for the radius bound every normal number:
``|n| <= sqrt(-2 ln 2**-40) < 7.45`` (:data:`NORMAL_BOUND`); the Gaussian tail
beyond it has probability 1e-13. 24 bits of angle put a pair on one of 2**24
rays (2 pi / 2**24 = 3.7e-7 rad apart); over that uniform grid of angles every
moment of (cos, sin) of order below 2**24 is that of the continuous circle.

Speed. numpy's Philox fills the words of a contiguous range of counters at C
speed, so a contiguous range of particles (what a rank owns) costs one
generator set-up, and its words are transformed chunk by chunk while in
cache by the Box-Muller kernel (:mod:`granmpi.kernels.noise`: a compiled
loop, cos and sin from two tables). Any other set of particles is served
from the runs of blocks it needs. Measurements of the draw and of the
previous mapping: ``docs/benchmarks/md.md``.
"""

import math
import numbers
import threading

import numpy as np

from .errors import InputError
from .kernels import box_muller
from .kernels.noise import ANGLE_BITS, CHUNK, RADIUS_BITS

__all__ = ["philox4x32", "philox4x64", "normal_forces", "NORMAL_BOUND", "RADIUS_BITS",
           "ANGLE_BITS"]

_MASK = np.uint64(0xFFFFFFFF)
_SHIFT = np.uint64(32)
_M0, _M1 = np.uint64(0xD2511F53), np.uint64(0xCD9E8D57)
_W0, _W1 = np.uint64(0x9E3779B9), np.uint64(0xBB67AE85)
ROUNDS = 10

NORMAL_BOUND = math.sqrt(-2.0 * math.log(2.0**-RADIUS_BITS))
_NORMALS_PER_BLOCK = 8
_GAP = 4  # blocks: runs of needed blocks closer than this are generated as one run
_U64 = 2**64
_LOCAL = threading.local()  # one numpy Philox per thread, repositioned at every use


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


def _words(array, name, width, bits=32):
    a = np.asarray(array)
    if a.dtype.kind not in "ui" or a.shape[-1:] != (width,):
        raise InputError(f"{name} must be an integer array of shape (..., {width}), "
                         f"got {a.dtype} {a.shape}")
    if a.size and (a.min() < 0 or (bits < 64 and a.max() > 2**bits - 1)):
        raise InputError(f"{name} must hold {bits}-bit unsigned words (0 .. 2**{bits} - 1)")
    return a.astype(np.uint64)


def philox4x32(counter, key):
    """Philox4x32-10 of ``counter`` (n, 4) under ``key`` (2,) or (n, 2); (n, 4) uint32."""
    c = _words(counter, "counter", 4).reshape(-1, 4)
    k = _words(key, "key", 2)
    if k.ndim == 2 and k.shape[0] != c.shape[0]:
        raise InputError(f"key must have shape (2,) or ({c.shape[0]}, 2), got {k.shape}")
    out = _rounds(c[:, 0], c[:, 1], c[:, 2], c[:, 3], k[..., 0], k[..., 1])
    return np.stack(out, axis=1).astype(np.uint32)


def _position(bitgen, key, counter):
    """Make the next block of ``bitgen`` (numpy Philox) the one of ``counter`` (an int).

    numpy increments the 256-bit counter before it computes a block, so the
    state holds counter - 1 (mod 2**256) and an exhausted buffer.
    """
    before = (counter - 1) % 2**256
    bitgen.state = {
        "bit_generator": "Philox",
        "state": {"counter": np.array([(before >> (64 * i)) % _U64 for i in range(4)],
                                      dtype=np.uint64),
                  "key": key},
        "buffer": np.zeros(4, dtype=np.uint64), "buffer_pos": 4, "has_uint32": 0,
        "uinteger": 0}


def philox4x64(counter, key):
    """Philox4x64-10 of ``counter`` (n, 4) under ``key`` (2,) or (n, 2); (n, 4) uint64.

    Evaluated by numpy's C implementation (``numpy.random.Philox``), one block
    per row: for checking, not for speed.
    """
    c = _words(counter, "counter", 4, bits=64).reshape(-1, 4)
    k = _words(key, "key", 2, bits=64)
    if k.ndim == 2 and k.shape[0] != c.shape[0]:
        raise InputError(f"key must have shape (2,) or ({c.shape[0]}, 2), got {k.shape}")
    keys = np.broadcast_to(k, (len(c), 2))
    bitgen = np.random.Philox(key=0)
    out = np.empty((len(c), 4), dtype=np.uint64)
    for row, (words, key_words) in enumerate(zip(c, keys)):
        _position(bitgen, np.array(key_words, dtype=np.uint64),
                  sum(int(w) << (64 * i) for i, w in enumerate(words)))
        out[row] = bitgen.random_raw(4)
    return out


def _check_int(name, value, limit):
    if (not isinstance(value, numbers.Integral) or isinstance(value, bool)
            or not 0 <= int(value) < limit):
        raise InputError(f"{name} must be an integer in [0, 2**{limit.bit_length() - 1}), "
                         f"got {value!r}")
    return int(value)


def _block_range(g0, g1):
    """First block and number of blocks holding the normals of particles [g0, g1)."""
    first = 3 * g0 // _NORMALS_PER_BLOCK
    return first, -(-3 * g1 // _NORMALS_PER_BLOCK) - first


def _contiguous(bitgen, key, step, g0, n):
    """Rows of particles g0 .. g0 + n - 1: a view into a slightly longer buffer."""
    first, n_blocks = _block_range(g0, g0 + n)
    per_block = _NORMALS_PER_BLOCK
    flat = np.empty(per_block * n_blocks)
    _position(bitgen, key, first + (step << 64))
    per_chunk = CHUNK // 4  # blocks
    for b in range(0, n_blocks, per_chunk):  # generate a chunk, transform it while in cache
        k = min(per_chunk, n_blocks - b)
        box_muller(bitgen.random_raw(4 * k), flat[per_block * b:per_block * (b + k)])
    skip = 3 * g0 - _NORMALS_PER_BLOCK * first
    return flat[skip:skip + 3 * n].reshape(n, 3)


def _scattered(bitgen, key, step, g):
    """Rows of any particles: the blocks they need, in runs, then a gather."""
    # j = 3 g + a = 24 (g >> 3) + (3 (g & 7) + a), without overflow for g < 2**63
    g = g.astype(np.uint64)
    low = np.uint64(3) * (g & np.uint64(7))[:, None] + np.arange(3, dtype=np.uint64)  # < 24
    blocks = np.uint64(3) * (g >> np.uint64(3))[:, None] + low // np.uint64(8)
    within = low % np.uint64(8)
    needed = np.unique(blocks)
    # runs of blocks, bridging gaps shorter than _GAP (cheaper than one more run)
    breaks = np.flatnonzero(np.diff(needed) > _GAP) + 1
    starts = needed[np.concatenate([[0], breaks])]
    ends = needed[np.concatenate([breaks - 1, [len(needed) - 1]])] + np.uint64(1)
    lengths = (ends - starts).astype(np.int64)
    words = np.empty(4 * int(lengths.sum()), dtype=np.uint64)
    pos = 0
    for start, length in zip(starts.tolist(), lengths.tolist()):
        _position(bitgen, key, start + (step << 64))
        words[pos:pos + 4 * length] = bitgen.random_raw(4 * length)
        pos += 4 * length
    normals = np.empty(2 * len(words))
    box_muller(words, normals)
    # index of each needed normal: block's place in the concatenated runs
    run = np.searchsorted(starts, blocks, side="right") - 1
    first_block = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.uint64)
    place = first_block[run] + (blocks - starts[run])
    index = np.uint64(_NORMALS_PER_BLOCK) * place + within
    return normals[index.astype(np.int64)]


def normal_forces(seed, step, gid):
    """Standard normal numbers (n, 3) for the particles ``gid`` at ``step`` (see module doc).

    A pure function of (seed, step, gid[i]) for each row: the rows do not
    depend on which or how many other particles are asked for. Fastest for a
    contiguous increasing range of gid (what a rank owns); the result is then
    a C-contiguous view into a buffer a few numbers longer.
    """
    seed = _check_int("seed", seed, 2**64)
    step = _check_int("step", step, 2**63)
    g = np.asarray(gid)
    if g.ndim != 1 or (g.size and g.dtype.kind not in "ui"):
        raise InputError(f"gid must be a 1-D integer array, got {g.dtype} {g.shape}")
    n = len(g)
    if n == 0:
        return np.empty((0, 3))
    g0, g_last = int(g[0]), int(g[-1])
    contiguous = g_last - g0 == n - 1 and (n == 1 or bool(np.all(np.diff(g) == 1)))
    low, high = (g0, g_last) if contiguous else (int(g.min()), int(g.max()))
    if low < 0:
        raise InputError("gid must be non-negative")
    if high >= 2**63:
        raise InputError("gid must be below 2**63")
    key = np.array([seed, 0], dtype=np.uint64)
    bitgen = getattr(_LOCAL, "philox", None)
    if bitgen is None:
        bitgen = _LOCAL.philox = np.random.Philox(key=key)
    if contiguous:
        return _contiguous(bitgen, key, step, g0, n)
    return _scattered(bitgen, key, step, g)

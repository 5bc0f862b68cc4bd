"""Counter-based random streams, one per ray.

The normal drawn for a ray's ``c``-th value depends only on the ray's key
and ``c``, not on which other rays share its batch or when finished rays
leave the working set. So rays may be marched in batches of any size and
grouped in any way (several render tiles at once) with the same result.

Each ray has a 64-bit key; the ``j``-th 64-bit word of its stream is
``mix(key + j * G)``, with ``mix`` the SplitMix64 finaliser and ``G`` the
64-bit golden-ratio increment (Steele, Lea and Flood, "Fast splittable
pseudorandom number generators", OOPSLA 2014). Keys are themselves SplitMix64
outputs of the seed and the ray's index, so two rays' words coincide only if
their keys differ by a multiple of ``G`` within the counters used, which for
random 64-bit keys has probability below ``rays^2 * words / 2^64``.

Standard normals are made from pairs of words by Box-Muller: with ``u1``
in (0, 1] and ``u2`` in [0, 1) taken from the top 53 bits, ``r = sqrt(-2 ln
u1)`` and ``theta = 2 pi u2 - pi``, ``r cos theta`` and ``r sin theta`` are
two independent exact N(0, 1) for uniform ``u1``, ``u2`` (tails reach 8.6
sigma at 53 bits). ``u1 = (k + 1) 2^-53`` is exact, so ``ln`` needs no
``log1p``. The cosine and sine come from ``t = tan(theta / 4)``, whose
argument stays in [-pi/4, pi/4) (no range reduction): with ``a = 1 - t^2``
and ``b = 2 t``, ``cos theta = (a^2 - b^2) / (1 + t^2)^2`` and ``sin theta =
2 a b / (1 + t^2)^2`` (the half-angle formulas twice).

Words are addressed by ``(stream, counter, j)``: ``stream`` (< 256) names
what the normal is for (a marcher's value draws, its bridge draws, the
gradient at a hit), ``counter`` the ray's draw number and ``j`` the word of
that draw. A ``p``-vector draw takes ``ceil(p / 2)`` pairs, words ``j <
2 ceil(p / 2)`` (``u1`` of every pair, then ``u2``), and returns the cosines
then the sines; a scalar draw takes the cosine of one pair.
"""

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = (np.uint64(s) for s in (30, 27, 31, 11))
_STREAM_SHIFT = np.uint64(56)
# The offsets (j + 1) * golden of a draw's words, wrapped once here: a product
# of two numpy scalars that overflows warns, a product of arrays does not.
with np.errstate(over="ignore"):
    _WORD_OFFSETS = [np.uint64(j + 1) * _GOLDEN for j in range(8)]

VALUES, BRIDGES, START, START_KNOWN, GRADIENT, BACKWARD = range(6)


def _mix(x):
    """SplitMix64 finaliser of a uint64 array (wrapping arithmetic), in place."""
    x ^= x >> _S30
    x *= _M1
    x ^= x >> _S27
    x *= _M2
    x ^= x >> _S31
    return x


def ray_keys(seed, n, first=0):
    """Keys of rays ``first .. first + n - 1`` of the stream family ``seed`` (an int >= 0)."""
    base = _mix(np.array([int(seed) % 2**64], dtype=np.uint64))
    index = np.arange(first + 1, first + n + 1, dtype=np.uint64)
    with np.errstate(over="ignore"):
        return _mix(base + index * _GOLDEN)


class RayStreams:
    """The random streams of a batch of rays, given their keys ((R,) uint64)."""

    def __init__(self, keys):
        self.keys = np.asarray(keys, dtype=np.uint64)

    def subset(self, rows):
        return RayStreams(self.keys[rows])

    def normal(self, rows, counter, stream=VALUES, p=None):
        """Standard normals of rays ``rows`` at their draw numbers ``counter``.

        Shape ``(len(rows),)``, or ``(p, len(rows))`` for a ``p``-vector draw.
        ``rows`` may be ``slice(None)`` for every ray; ``counter`` is an int or
        an int array of the rows' shape.
        """
        keys = self.keys[rows]
        width = 1 if p is None else int(p)
        pairs = (width + 1) // 2
        counter = np.asarray(counter, dtype=np.int64).astype(np.uint64)
        # uint64 arrays wrap without a warning, so no ``errstate`` is needed here.
        base = np.empty(keys.shape, dtype=np.uint64)
        np.multiply(counter, np.uint64(2 * pairs), out=base)
        base += np.uint64(stream) << _STREAM_SHIFT
        base *= _GOLDEN
        base += keys
        words = np.empty((2 * pairs,) + keys.shape, dtype=np.uint64)
        for j in range(2 * pairs):
            np.add(base, _WORD_OFFSETS[j], out=words[j])
        _mix(words)
        words >>= _S11
        u = words.view(np.int64).astype(np.float64)
        u1 = u[:pairs]
        u1 += 1.0
        u1 *= 2.0**-53
        radius = np.log(u1)
        radius *= -2.0
        np.sqrt(radius, out=radius)
        u2 = u[pairs:]
        u2 *= 0.5 * np.pi * 2.0**-53
        u2 -= 0.25 * np.pi
        t = np.tan(u2)
        b = t + t
        t *= t
        a = 1.0 - t
        t += 1.0
        t *= t
        radius /= t
        if p is None:
            z = (a[0] - b[0]) * (a[0] + b[0])
            z *= radius[0]
            return z
        z = np.empty((2 * pairs,) + keys.shape)
        np.multiply(a - b, a + b, out=z[:pairs])
        z[:pairs] *= radius
        np.multiply(a, b, out=z[pairs:])
        z[pairs:] *= 2.0 * radius
        return z[:width]

"""The passes of a render, as one table, and the film that accumulates them.

Each camera ray adds per-pixel float64 sums; a pass is finalised from its
sums, the pixel's hit count ``h`` and the number ``S`` of camera samples
finished:

| pass | channels | sums per ray | final value |
|---|---|---|---|
| Alpha | 1 | (the hit count) | ``h / S`` |
| Depth | 1 | planar camera depth of the hit | mean over the hits; ``BACKGROUND_DEPTH`` without hit |
| Normal | 3 | world normal of the hit | mean over the hits (not renormalised); 0 without hit |
| Position | 3 | world position of the hit | mean over the hits; 0 without hit |
| Samples | 1 | GP samples drawn | the sum |
| Combined | 4 | radiance (RGB) | ``sum / S`` and ``A = h / S`` |
| CombinedError | 3 | radiance squared | ``sqrt(s^2 / S)``, ``s^2`` the unbiased variance (0 while ``S < 2``) |

Adding a pass is one row of ``PASS_TABLE``.
"""

from dataclasses import dataclass

import numpy as np

from ..validation import ArgumentError

BACKGROUND_DEPTH = 1e10


@dataclass(frozen=True)
class RayValues:
    """What a run of camera rays gives the passes: ``hit`` (n,) bool, the
    nearest hit's ``depth``, ``position`` and ``normal`` (0 without hit),
    ``gp_samples`` (n,) and, with a shading, ``radiance`` (n, 3)."""

    hit: np.ndarray
    depth: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    gp_samples: np.ndarray
    radiance: np.ndarray = None


def _hit_mean(sums, hits, samples_done):
    hit = hits > 0
    value = np.zeros_like(sums)
    value[hit] = sums[hit] / hits[hit, None]
    return value


def _depth(sums, hits, samples_done):
    value = _hit_mean(sums, hits, samples_done)
    value[hits <= 0] = BACKGROUND_DEPTH
    return value


def _alpha(sums, hits, samples_done):
    return hits[:, None] / samples_done if samples_done else np.zeros((hits.size, 1))


def _combined(sums, hits, samples_done):
    value = np.zeros((hits.size, 4))
    if samples_done:
        value[:, :3] = sums / samples_done
        value[:, 3] = hits / samples_done
    return value


def _combined_error(sums, hits, samples_done, combined):
    if samples_done < 2:
        return np.zeros((hits.size, 3))
    mean = combined / samples_done
    var = (sums - samples_done * mean * mean) / (samples_done - 1)
    return np.sqrt(np.maximum(var, 0.0) / samples_done)


@dataclass(frozen=True)
class Pass:
    """One pass: ``channels`` of output, ``summed`` float64 sums per pixel
    (0: the hit count alone), ``per_ray(values)`` the (n, summed) sums a run
    of rays adds, ``final(sums, hits, samples_done[, sums of needs])`` the
    (n, channels) value; ``needs`` passes whose sums it also reads;
    ``shaded`` needs a shading; ``color`` is colour data (the others are
    Non-Color in Blender); ``file_name`` the pass's name in the EXR file;
    ``label``, ``description`` and ``default`` describe its switch."""

    name: str
    channels: int
    summed: int
    per_ray: object
    final: object
    label: str
    description: str
    default: bool = False
    needs: tuple = ()
    shaded: bool = False
    color: bool = False
    file_name: str = None

    @property
    def exr_name(self):
        return self.file_name or self.name

    @property
    def property_name(self):
        """The pass's switch in Blender's GPIS render settings."""
        snake = "".join("_" + c.lower() if c.isupper() else c for c in self.name).lstrip("_")
        return "pass_" + snake


PASS_TABLE = (
    Pass("Alpha", 1, 0, None, _alpha, "Alpha", "Fraction of samples that hit",
         default=True, color=True),
    Pass("Depth", 1, 1, lambda v: v.depth[:, None], _depth, "Depth",
         "Camera-space depth of the hits", default=True),
    Pass("Normal", 3, 3, lambda v: v.normal, _hit_mean, "Normal",
         "World-space normal of the hits", default=True),
    Pass("Position", 3, 3, lambda v: v.position, _hit_mean, "Position",
         "World-space position of the hits"),
    Pass("Samples", 1, 1, lambda v: v.gp_samples[:, None], lambda s, h, n: s, "Samples",
         "Gaussian process values drawn per pixel", file_name="GPISSamples"),
    Pass("Combined", 4, 3, lambda v: v.radiance, _combined, "Combined",
         "Shaded image under the scene's lights and world (premultiplied RGBA)",
         shaded=True, color=True),
    Pass("CombinedError", 3, 3, lambda v: v.radiance * v.radiance, _combined_error,
         "Combined Error", "Standard error of the Combined pass per pixel, estimated from its samples",
         needs=("Combined",), shaded=True),
)
PASSES_BY_NAME = {p.name: p for p in PASS_TABLE}
PASSES = tuple(p.name for p in PASS_TABLE)
PASS_CHANNELS = {p.name: p.channels for p in PASS_TABLE}
SHADED_PASSES = tuple(p.name for p in PASS_TABLE if p.shaded)


def checked_passes(passes):
    """``passes`` as a list of distinct known pass names, in the given order."""
    if isinstance(passes, str):
        raise ArgumentError(f"passes must be a sequence of pass names, got the string {passes!r}")
    try:
        names = list(dict.fromkeys(passes))
    except TypeError:
        raise ArgumentError(f"passes must be a sequence of pass names, got {passes!r}") from None
    if not names:
        raise ArgumentError("passes must name at least one pass")
    unknown = [n for n in names if n not in PASSES_BY_NAME]
    if unknown:
        raise ArgumentError(f"passes: unknown pass {unknown[0]!r}; known passes are "
                         f"{', '.join(PASSES)}")
    return names


def summed_passes(names):
    """The passes whose sums are kept for ``names``: theirs and those they need."""
    out = list(names)
    for n in names:
        out += [m for m in PASSES_BY_NAME[n].needs if m not in out]
    return out


def summed_values_per_pixel(names):
    """Float64 sums a film keeps per pixel for ``names``, the hit count included."""
    return 1 + sum(PASSES_BY_NAME[n].summed for n in summed_passes(names))


def ray_sums(names, values):
    """The sums (pass name -> (n, summed)) that the rays of ``values`` add."""
    return {n: PASSES_BY_NAME[n].per_ray(values) for n in summed_passes(names)
            if PASSES_BY_NAME[n].summed}


class Film:
    """Per-pixel sums of camera samples for the passes ``names``, and counters."""

    def __init__(self, n_pixels, names, count_keys=()):
        self.names = list(names)
        self.hits = np.zeros(n_pixels)
        self.sums = {n: np.zeros((n_pixels, PASSES_BY_NAME[n].summed))
                     for n in summed_passes(names) if PASSES_BY_NAME[n].summed}
        self.counts = dict.fromkeys(tuple(count_keys), 0)

    def copy(self):
        out = Film(self.hits.size, self.names)
        out.hits = self.hits.copy()
        out.sums = {n: s.copy() for n, s in self.sums.items()}
        out.counts = dict(self.counts)
        return out

    def add(self, other):
        self.hits += other.hits
        for n, s in self.sums.items():
            s += other.sums[n]
        for k, v in other.counts.items():
            self.counts[k] += v

    def add_tile(self, pixels, hits, sums, counts):
        """Add the ``hits`` and ``sums`` of the rays of the pixels ``pixels`` (a slice)."""
        self.hits[pixels] += hits
        for n, s in self.sums.items():
            s[pixels] += sums[n]
        for k, v in counts.items():
            self.counts[k] += v

    def passes(self, samples_done, height, width):
        """The finished passes: name -> float32 (height, width, channels)."""
        out = {}
        for n in self.names:
            spec = PASSES_BY_NAME[n]
            sums = self.sums.get(n)
            value = spec.final(sums, self.hits, samples_done,
                               *(self.sums[m] for m in spec.needs))
            out[n] = np.ascontiguousarray(value.reshape(height, width, -1), dtype=np.float32)
        return out

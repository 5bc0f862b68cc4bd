"""Sums of camera samples over a canonical dyadic tree, render parts and their merge.

A render of ``S`` samples per pixel adds, per pixel, the float64 sums of
its samples (``film.Film``). Floating-point addition is not associative,
so for a render split into parts (``render_passes(sample_range=...)``, one
part per machine of a farm) to merge into exactly the passes of one run,
the samples are added over a tree that does not depend on the split:

- the sum over an aligned dyadic block ``[lo, lo + 2^k)`` (``lo`` a
  multiple of ``2^k``) is the sum over its left half plus the sum over its
  right half, recursively; a block of one sample is that sample's sums;
- the sum over a range ``[a, b)`` is the left-to-right fold of its
  canonical blocks: the maximal aligned dyadic blocks inside it (they are
  disjoint and cover it, as the aligned blocks are the nodes of a binary
  tree).

A render keeps its finished blocks on a stack (``BlockStack``): the block
of each new sample is pushed and merged with the block below while the two
are siblings, ``(lo, s)`` and ``(lo + s, s)`` with ``lo % 2s == 0`` (a
binary counter). After the samples of ``[a, b)`` the stack holds the
canonical blocks of ``[a, b)``: at most ``bit_length(b)`` of them when ``a = 0``,
at most ``2 * bit_length(b - a)`` in general.
A part keeps its blocks (one block when its range is an aligned power of
two, the usual farm split); ``merge_blocks`` joins the parts' blocks by the
same sibling rule until the canonical blocks of ``[0, S)`` remain, and
``fold`` adds them left to right: the arithmetic of the single run,
whatever the split.

A part file is a multilayer OpenEXR (``write_part``): the part's own
passes in layer ``ViewLayer`` (the mean of its samples, for a look), and
per block ``(lo, s)`` a layer ``GPISBlock<lo>+<s>`` holding its float64
sums bit for bit, each float64 channel as two 32-bit unsigned integer
channels (its low and high words). The header holds the block list, the
sample range, the total samples, the seed, the settings and a hash of the
scene (``fingerprint``); ``merge_parts`` refuses parts that disagree on any
of them, and ranges that overlap or leave samples out.
"""

import hashlib
from dataclasses import dataclass, fields as dataclass_fields, is_dataclass

import numpy as np

from . import exr
from .film import Film
from ..validation import ArgumentError

PART_FORMAT = "gpis-part-1"
BLOCK_LAYER = "GPISBlock"
HITS_NAME = "Hits"
# Header attributes of a part file (see ``write_part``).
PART_KEYS = ("gpis/part", "gpis/blocks", "gpis/sample_range", "gpis/samples_total",
             "gpis/seed", "gpis/settings", "gpis/scene", "gpis/passes", "gpis/size")
# Header attributes that must agree between the parts of one frame.
IDENTITY_KEYS = ("gpis/part", "gpis/samples_total", "gpis/seed", "gpis/settings",
                 "gpis/scene", "gpis/passes", "gpis/size")

# Ranges up to this many samples get the exact bound of ``max_blocks``.
EXACT_BOUND_SAMPLES = 4096
# Attributes of scene objects that are not part of what they are: measurements,
# and the nearest-triangle search structure a mesh's SDF builds on first use.
VOLATILE_ATTRIBUTES = frozenset({"build_seconds", "interpolation_error", "wall_time",
                                 "_tree", "_sample_eps", "_sample_owner"})


class PartError(ValueError):
    """Parts that cannot be merged into one frame."""


def max_blocks(start, stop):
    """The most blocks a ``BlockStack`` holds while the samples ``start`` to
    ``stop - 1`` are pushed (an upper bound, ``2 * bit_length(stop - start)``,
    for more than ``EXACT_BOUND_SAMPLES`` samples)."""
    if stop - start > EXACT_BOUND_SAMPLES:
        return 2 * (stop - start).bit_length()
    return max(len(canonical_blocks(start, c)) for c in range(start + 1, stop + 1))


def _siblings(left, right):
    (lo, s), (lo2, s2) = left, right
    return s == s2 and lo2 == lo + s and lo % (2 * s) == 0


def canonical_blocks(start, stop):
    """The maximal aligned dyadic blocks ``(lo, size)`` of ``[start, stop)``, in order."""
    blocks, lo = [], start
    while lo < stop:
        size = 1
        while lo % (2 * size) == 0 and lo + 2 * size <= stop:
            size *= 2
        blocks.append((lo, size))
        lo += size
    return blocks


class BlockStack:
    """The canonical blocks of the samples pushed so far (consecutive sample indices).

    ``blocks`` is a list of ``((lo, size), Film)``, in order of ``lo``.
    """

    def __init__(self):
        self.blocks = []

    def push(self, sample, film):
        """Add the one-sample ``film`` of sample index ``sample`` (the next one)."""
        if self.blocks:
            (lo, size), _ = self.blocks[-1]
            if sample != lo + size:
                raise ArgumentError(f"sample {sample} does not follow the range [.., {lo + size})")
        self.blocks.append(((sample, 1), film))
        _join_siblings(self.blocks)

    @property
    def range(self):
        """``(start, stop)`` of the samples pushed, None before the first."""
        if not self.blocks:
            return None
        (lo, _), _ = self.blocks[0]
        (lo2, size2), _ = self.blocks[-1]
        return lo, lo2 + size2


def _join_siblings(blocks, owned=True):
    """Merge the last two blocks while they are siblings (the list in place; the
    left film too if ``owned``, else a copy of it)."""
    while len(blocks) >= 2 and _siblings(blocks[-2][0], blocks[-1][0]):
        (lo, size), left = blocks[-2]
        _, right = blocks.pop()
        if not owned:
            left = left.copy()
        left.add(right)
        blocks[-1] = ((lo, 2 * size), left)


def merge_blocks(blocks):
    """Join ``blocks`` (``((lo, size), Film)`` of disjoint ranges, any order) into
    the canonical blocks of their union, by the sibling rule of ``BlockStack``.

    The ranges must be disjoint and leave no gap (PartError otherwise); the
    films given are not changed.
    """
    blocks = sorted(blocks, key=lambda b: b[0][0])
    for ((lo, size), _), ((lo2, size2), _) in zip(blocks, blocks[1:]):
        if lo2 < lo + size:
            raise PartError(f"sample ranges overlap: [{lo}, {lo + size}) and "
                            f"[{lo2}, {lo2 + size2})")
        if lo2 > lo + size:
            raise PartError(f"samples {lo + size} to {lo2 - 1} are in no part")
    out = []
    for block in blocks:
        out.append(block)
        # every join is checked against the block before it, so no two
        # neighbours are ever siblings: that partition is the canonical one
        _join_siblings(out, owned=False)
    return out


def fold(blocks, n_pixels, names, count_keys=()):
    """The left-to-right sum of the films of ``blocks`` (a new Film; empty without blocks)."""
    total = Film(n_pixels, names, count_keys)
    for k, (_, film) in enumerate(blocks):
        if k == 0:
            total.hits[:] = film.hits
            for n, s in total.sums.items():
                s[:] = film.sums[n]
            for key, v in film.counts.items():
                total.counts[key] = v
        else:
            total.add(film)
    return total


def _update(h, value, seen):
    if value is None or isinstance(value, (bool, int, str)):
        h.update(f"{type(value).__name__}:{value!r};".encode())
    elif isinstance(value, float):
        h.update(f"float:{value.hex()};".encode())
    elif isinstance(value, (np.generic,)):
        _update(h, value.item(), seen)
    elif isinstance(value, np.ndarray):
        a = np.ascontiguousarray(value)
        h.update(f"ndarray:{a.dtype.str}:{a.shape};".encode())
        if a.dtype == object:
            for item in a.ravel():
                _update(h, item, seen)
        else:
            h.update(a.tobytes())
    elif isinstance(value, (list, tuple)):
        h.update(f"{type(value).__name__}:{len(value)}[".encode())
        for item in value:
            _update(h, item, seen)
        h.update(b"]")
    elif isinstance(value, dict):
        h.update(f"dict:{len(value)}{{".encode())
        for key in sorted(value, key=repr):
            _update(h, key, seen)
            _update(h, value[key], seen)
        h.update(b"}")
    elif id(value) in seen:
        h.update(b"<seen>")
    else:
        seen.add(id(value))
        cls = type(value)
        h.update(f"object:{cls.__module__}.{cls.__qualname__}(".encode())
        if is_dataclass(value):
            state = {f.name: getattr(value, f.name) for f in dataclass_fields(value)}
        else:
            state = dict(getattr(value, "__dict__", {}))
            for name in getattr(cls, "__slots__", ()):
                if hasattr(value, name):
                    state[name] = getattr(value, name)
        state = {k: v for k, v in state.items()
                 if k not in VOLATILE_ATTRIBUTES and not callable(v)}
        _update(h, state, seen)
        h.update(b")")


def fingerprint(*values):
    """A SHA-256 hex digest of ``values`` (numbers, strings, arrays, containers
    and objects by their attributes), the same on any machine for the same scene."""
    h = hashlib.sha256()
    _update(h, values, set())
    return h.hexdigest()


@dataclass
class PartSums:
    """The summed samples of a render of ``sample_range = (start, stop)`` out of
    ``samples_total``: its canonical ``blocks`` (``((lo, size), Film)``) and
    ``identity``, the header attributes that parts of one frame share
    (``IDENTITY_KEYS``)."""

    blocks: list
    sample_range: tuple
    samples_total: int
    identity: dict


def _float64_words(a):
    """A float64 array (..., C) as uint32 (..., 2C): low and high word per channel."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    return a.view(np.uint32).reshape(a.shape[:-1] + (2 * a.shape[-1],))


def _words_float64(w):
    w = np.ascontiguousarray(w, dtype=np.uint32)
    return w.view(np.float64)


def _summed_arrays(film):
    yield HITS_NAME, film.hits[:, None]
    for n, s in film.sums.items():
        yield n, s


def _pass_parts(OpenEXR, passes, layer, header):
    """The OpenEXR parts of ``passes`` as ``exr.write_multilayer_exr`` writes them."""
    parts = []
    for index, (name, a) in enumerate(exr._checked_passes(passes).items()):
        prefix = f"{layer}.{exr.FILE_PASS_NAMES.get(name, name)}"
        part_header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        if index == 0:
            part_header[exr.MULTILAYER_MARKER[0]] = exr.MULTILAYER_MARKER[1]
            part_header.update(header)
        top_first = a[::-1]
        channels = {f"{prefix}.{letter}": np.ascontiguousarray(top_first[:, :, c])
                    for c, letter in enumerate(exr.channel_ids(name, a.shape[2]))}
        parts.append(OpenEXR.Part(part_header, channels, prefix))
    return parts


def write_part(path, passes, part, attributes=None, layer="ViewLayer"):
    """Write a part file: ``passes`` (name -> (H, W, C), row 0 = bottom) in
    ``layer`` as ``exr.write_multilayer_exr`` lays them out, and the float64
    sums of every block of ``part`` (a ``PartSums``) bit for bit, as raster
    rows of 32-bit words (low, high per channel); ``attributes`` (str, int
    or float) join the header."""
    OpenEXR = exr._openexr()
    height, width = next(iter(passes.values())).shape[:2]
    header = dict(attributes or {})
    header.update(part.identity)
    header["gpis/blocks"] = ",".join(f"{lo}+{size}" for (lo, size), _ in part.blocks)
    header["gpis/sample_range"] = f"{part.sample_range[0]}:{part.sample_range[1]}"
    header["gpis/samples"] = int(part.sample_range[1] - part.sample_range[0])
    header = exr._checked_attributes(header)
    out = _pass_parts(OpenEXR, passes, layer, header)
    for (lo, size), film in part.blocks:
        block = f"{BLOCK_LAYER}{lo}+{size}"
        for name, array in _summed_arrays(film):
            words = _float64_words(array).reshape(height, width, -1)
            channels = {f"{block}.{name}.W{c:02d}": np.ascontiguousarray(words[:, :, c])
                        for c in range(words.shape[2])}
            out.append(OpenEXR.Part({"compression": OpenEXR.ZIP_COMPRESSION,
                                     "type": OpenEXR.scanlineimage}, channels,
                                    f"{block}.{name}"))
    OpenEXR.File(out).write(str(path))


def _parse_blocks(text, path):
    try:
        blocks = [tuple(int(v) for v in item.split("+")) for item in text.split(",") if item]
    except ValueError:
        raise PartError(f"{path}: gpis/blocks {text!r} is not a list of lo+size") from None
    for lo, size in blocks:
        if lo < 0 or size < 1 or size & (size - 1) or lo % size:
            raise PartError(f"{path}: block {lo}+{size} is not an aligned dyadic block")
    return blocks


def _unless_unreadable(path, read, *args):
    """``read(*args)``; PartError naming ``path`` when OpenEXR cannot read it."""
    try:
        return read(*args)
    except RuntimeError as exc:  # what OpenEXR raises for a file it cannot read
        raise PartError(f"{path}: not an OpenEXR file, or a damaged one ({exc})") from None


def _block_words(path):
    """The 32-bit words of every block's sums in a part file, by (layer, sum) and word."""
    words = {}
    OpenEXR = exr._openexr()
    with OpenEXR.File(str(path), separate_channels=True) as exr_file:
        for p in exr_file.parts:
            for full_name, channel in p.channels.items():
                layer, _, rest = full_name.partition(".")
                if layer.startswith(BLOCK_LAYER):
                    name, _, word = rest.rpartition(".")
                    words.setdefault((layer, name), {})[word] = np.array(channel.pixels)
    return words


def read_part(path):
    """``(attributes, PartSums)`` of a part file written by ``write_part``;
    the films' counters are empty (they are not stored)."""
    attributes = _unless_unreadable(path, exr.read_exr_attributes, path)
    missing = [k for k in PART_KEYS if k not in attributes]
    if missing:
        raise PartError(f"{path}: not a GPIS render part (no {missing[0]} in its header; "
                        "render parts with --sample-range)")
    if attributes["gpis/part"] != PART_FORMAT:
        raise PartError(f"{path}: part format {attributes['gpis/part']!r}, expected "
                        f"{PART_FORMAT!r}")
    blocks = _parse_blocks(attributes["gpis/blocks"], path)
    names = [n for n in attributes["gpis/passes"].split(",") if n]
    width, height = (int(v) for v in attributes["gpis/size"].split("x"))
    n_pixels = width * height
    words = _unless_unreadable(path, _block_words, path)
    part_blocks = []
    for lo, size in blocks:
        layer = f"{BLOCK_LAYER}{lo}+{size}"
        film = Film(n_pixels, names)
        for name, target in [(HITS_NAME, None)] + list(film.sums.items()):
            found = words.get((layer, name))
            if found is None:
                raise PartError(f"{path}: the sums {name} of block {lo}+{size} are missing")
            stacked = np.stack([found[w] for w in sorted(found)], axis=-1)
            values = _words_float64(stacked.reshape(n_pixels, -1))
            if target is None:
                film.hits[:] = values[:, 0]
            else:
                target[:] = values
        part_blocks.append(((lo, size), film))
    start, stop = (int(v) for v in attributes["gpis/sample_range"].split(":"))
    identity = {k: attributes[k] for k in IDENTITY_KEYS}
    return attributes, PartSums(part_blocks, (start, stop), int(attributes["gpis/samples_total"]),
                                identity)


def merge_parts(paths):
    """Merge part files into the passes of the full render.

    Returns ``(passes, attributes)``: the passes (name -> float32 (H, W, C))
    of all ``samples_total`` samples, equal bit for bit to a single run's,
    and the first part's header attributes without the part's own keys,
    ``gpis/samples`` the total and ``gpis/seed`` the seed. PartError names the first disagreement:
    different scenes, settings, seeds or totals, overlapping or missing
    sample ranges.
    """
    if not paths:
        raise PartError("no part files given")
    read = [(path,) + read_part(path) for path in paths]
    first_path, first_attributes, first = read[0]
    for path, _, part in read[1:]:
        for key in IDENTITY_KEYS:
            if part.identity[key] != first.identity[key]:
                what = {"gpis/scene": "scenes", "gpis/seed": "seeds",
                        "gpis/samples_total": "total samples"}.get(key, "settings")
                raise PartError(f"{path} and {first_path} are parts of different renders "
                                f"(different {what}: {key} = {part.identity[key]!r} against "
                                f"{first.identity[key]!r})")
    total = first.samples_total
    blocks = [block for _, _, part in read for block in part.blocks]
    merged = merge_blocks(blocks)
    covered = (merged[0][0][0], merged[-1][0][0] + merged[-1][0][1])
    if covered != (0, total):
        start, stop = covered
        gaps = ([f"0 to {start - 1}"] if start > 0 else []) + \
               ([f"{stop} to {total - 1}"] if stop < total else [])
        raise PartError(f"samples {' and '.join(gaps)} of the {total} are in no part")
    names = [n for n in first.identity["gpis/passes"].split(",") if n]
    width, height = (int(v) for v in first.identity["gpis/size"].split("x"))
    film = fold(merged, width * height, names)
    passes = film.passes(total, height, width)
    attributes = {k: v for k, v in first_attributes.items() if k not in PART_KEYS}
    seed = int(first.identity["gpis/seed"])
    attributes["gpis/seed"] = seed if seed <= exr.INT32_RANGE[1] else str(seed)
    attributes["gpis/samples"] = total
    return passes, attributes


__all__ = ["BlockStack", "PartError", "PartSums", "canonical_blocks", "fingerprint", "fold",
           "max_blocks", "merge_blocks", "merge_parts", "read_part", "write_part"]

"""Multilayer OpenEXR files laid out as Blender writes them.

Blender 5.0 writes a multilayer EXR as a multi-part file with one part per
render pass; the part is named ``<layer>.<pass>`` and its channels
``<layer>.<pass>.<channel>``, e.g. ``ViewLayer.Depth.Z``,
``ViewLayer.Normal.X/Y/Z``, ``ViewLayer.Position.X/Y/Z``. A render engine
pass of one channel gets the letter of its channel id: ``Alpha`` uses ``A``
(``ViewLayer.Alpha.A``), a plain value pass ``X``. The GP-sample count
pass ``Samples`` is stored as ``GPISSamples`` so that it cannot be mistaken
for a count of camera samples: ``ViewLayer.GPISSamples.X``.

Arrays are float32 of shape (H, W, C) with row 0 at the BOTTOM (Blender's
``Image.pixels`` order); in the file row 0 is the top, so rows are flipped
on the way in and out. The OpenEXR package is imported only when a file is
read or written.
"""

import numpy as np

from .film import PASS_TABLE
from ..validation import ArgumentError

# Channel letters of the passes Blender and Cycles define.
CHANNEL_IDS = {
    "Combined": "RGBA",
    "Alpha": "A",
    "Depth": "Z",
    "Mist": "Z",
    "Normal": "XYZ",
    "Position": "XYZ",
    "Vector": "XYZW",
    "UV": "UVA",
}
# Channel letters of any other pass, by channel count.
DEFAULT_CHANNEL_IDS = {1: "X", 2: "XY", 3: "RGB", 4: "RGBA"}
# Pass names that are stored under another name in the file.
FILE_PASS_NAMES = {spec.name: spec.exr_name for spec in PASS_TABLE if spec.exr_name != spec.name}
CORE_PASS_NAMES = {v: k for k, v in FILE_PASS_NAMES.items()}
# Order of channel letters within a pass; letters not listed sort after, by name.
CHANNEL_ORDER = "RGBUVAXYZW"
# Attribute Blender puts in the first part's header of its multilayer files.
MULTILAYER_MARKER = ("BlenderMultiChannel", "Blender V2.55.1 and newer")
# Header attributes that OpenEXR itself defines; user attributes may not use them.
STANDARD_ATTRIBUTES = frozenset({
    "channels", "compression", "dataWindow", "displayWindow", "lineOrder",
    "pixelAspectRatio", "screenWindowCenter", "screenWindowWidth", "name", "type",
    "version", "chunkCount", "tiles", MULTILAYER_MARKER[0],
})
INT32_RANGE = (-2**31, 2**31 - 1)


def _openexr():
    try:
        import OpenEXR
    except ImportError as exc:
        raise ImportError(
            "reading or writing EXR files needs the OpenEXR Python package "
            "(version 3.3 or later: pip install OpenEXR)") from exc
    return OpenEXR


def channel_ids(name, n_channels):
    """Channel letters of pass ``name`` with ``n_channels`` channels."""
    ids = CHANNEL_IDS.get(name, DEFAULT_CHANNEL_IDS.get(n_channels))
    if ids is None or len(ids) != n_channels:
        raise ArgumentError(
            f"passes[{name!r}] has {n_channels} channels; "
            + (f"{name} needs {len(CHANNEL_IDS[name])}" if name in CHANNEL_IDS
               else "other passes need 1 to 4"))
    return ids


def _checked_passes(passes):
    if not isinstance(passes, dict) or not passes:
        raise ArgumentError("passes must be a non-empty dict of pass name -> array")
    checked = {}
    size = None
    for name, value in passes.items():
        if not isinstance(name, str) or not name or "." in name:
            raise ArgumentError(f"passes: pass names must be non-empty strings without '.', "
                             f"got {name!r}")
        a = np.asarray(value, dtype=np.float32)
        if a.ndim == 2:
            a = a[:, :, None]
        if a.ndim != 3 or a.shape[0] < 1 or a.shape[1] < 1:
            raise ArgumentError(f"passes[{name!r}] must have shape (H, W) or (H, W, C), "
                             f"got {a.shape}")
        if size is None:
            size = a.shape[:2]
        elif a.shape[:2] != size:
            raise ArgumentError(f"passes[{name!r}] is {a.shape[:2]} but other passes are {size}")
        channel_ids(name, a.shape[2])
        checked[name] = a
    return checked


def _checked_attributes(attributes):
    if attributes is None:
        return {}
    if not isinstance(attributes, dict):
        raise ArgumentError("attributes must be a dict of name -> str, int or float")
    for key, value in attributes.items():
        if not isinstance(key, str) or not key:
            raise ArgumentError(f"attributes: names must be non-empty strings, got {key!r}")
        if key in STANDARD_ATTRIBUTES:
            raise ArgumentError(f"attributes[{key!r}] is a standard OpenEXR attribute")
        if isinstance(value, (bool, np.bool_)):
            raise ArgumentError(f"attributes[{key!r}] must be str, int or float, not bool")
        if isinstance(value, int) and not INT32_RANGE[0] <= value <= INT32_RANGE[1]:
            raise ArgumentError(f"attributes[{key!r}] = {value} does not fit a 32-bit integer")
        if not isinstance(value, (str, int, float)):
            raise ArgumentError(f"attributes[{key!r}] must be str, int or float, "
                             f"got {type(value).__name__}")
    return dict(attributes)


def write_multilayer_exr(path, passes, layer="ViewLayer", attributes=None):
    """Write ``passes`` (name -> (H, W, C) array, row 0 = bottom) to ``path``.

    One part per pass, float32 channels, ZIP compression, named as Blender
    names them (see the module docstring). ``attributes`` (name -> str, int
    or float) go into the first part's header; OpenEXR stores ints as 32-bit
    integers and floats as 32-bit floats, so a float comes back rounded to
    float32.
    """
    OpenEXR = _openexr()
    if not isinstance(layer, str) or not layer:
        raise ArgumentError(f"layer must be a non-empty string, got {layer!r}")
    checked = _checked_passes(passes)
    header_extra = _checked_attributes(attributes)
    parts = []
    for index, (name, a) in enumerate(checked.items()):
        file_name = FILE_PASS_NAMES.get(name, name)
        prefix = f"{layer}.{file_name}"
        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        if index == 0:
            header[MULTILAYER_MARKER[0]] = MULTILAYER_MARKER[1]
            header.update(header_extra)
        top_first = a[::-1]
        channels = {
            f"{prefix}.{letter}": np.ascontiguousarray(top_first[:, :, c], dtype=np.float32)
            for c, letter in enumerate(channel_ids(name, a.shape[2]))
        }
        parts.append(OpenEXR.Part(header, channels, prefix))
    OpenEXR.File(parts).write(str(path))


def _split_channel(full_name):
    pieces = full_name.rsplit(".", 2)
    if len(pieces) != 3 or not all(pieces):
        raise ArgumentError(f"channel {full_name!r} is not named <layer>.<pass>.<channel>: "
                         "not a multilayer EXR")
    return pieces


def _channel_key(letter):
    return (CHANNEL_ORDER.index(letter) if letter in CHANNEL_ORDER else len(CHANNEL_ORDER),
            letter)


def read_multilayer_exr(path, layer=None):
    """Read the passes of one layer: name -> float32 (H, W, C), row 0 = bottom.

    ``layer=None`` takes the only layer of the file (ValueError if there are
    several). Channels are ordered R, G, B, U, V, A, X, Y, Z, W; the
    ``GPISSamples`` pass comes back as ``Samples``.
    """
    OpenEXR = _openexr()
    layers = {}
    with OpenEXR.File(str(path), separate_channels=True) as exr:
        for part in exr.parts:
            for full_name, channel in part.channels.items():
                layer_name, pass_name, letter = _split_channel(full_name)
                pixels = np.array(channel.pixels, dtype=np.float32)
                layers.setdefault(layer_name, {}).setdefault(pass_name, {})[letter] = pixels
    if layer is None:
        if len(layers) != 1:
            raise ArgumentError(f"layer must be given: the file has layers {sorted(layers)}")
        layer = next(iter(layers))
    if layer not in layers:
        raise ArgumentError(f"layer {layer!r} is not in the file (layers: {sorted(layers)})")
    passes = {}
    for pass_name, channels in layers[layer].items():
        stacked = np.stack([channels[c] for c in sorted(channels, key=_channel_key)], axis=-1)
        passes[CORE_PASS_NAMES.get(pass_name, pass_name)] = np.ascontiguousarray(stacked[::-1])
    return passes


def read_exr_attributes(path):
    """Non-standard header attributes of the file's first part, as a dict."""
    OpenEXR = _openexr()
    with OpenEXR.File(str(path), header_only=True) as exr:
        return {k: v for k, v in exr.parts[0].header.items() if k not in STANDARD_ATTRIBUTES}

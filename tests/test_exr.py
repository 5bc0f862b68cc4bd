"""Multilayer EXR: Blender's naming, row order, exact round trips, attributes."""

import sys

import numpy as np
import pytest

OpenEXR = pytest.importorskip("OpenEXR")

from gpis_addon.render.exr import (  # noqa: E402
    read_exr_attributes,
    read_multilayer_exr,
    write_multilayer_exr,
)

H, W = 6, 9


def random_passes(seed=0):
    rng = np.random.default_rng(seed)
    return {
        "Alpha": rng.random((H, W, 1), dtype=np.float32),
        "Depth": rng.uniform(0.1, 1e10, (H, W, 1)).astype(np.float32),
        "Normal": rng.normal(size=(H, W, 3)).astype(np.float32),
        "Position": rng.normal(size=(H, W, 3)).astype(np.float32),
        "Samples": rng.integers(0, 5000, (H, W, 1)).astype(np.float32),
        "Combined": rng.random((H, W, 4), dtype=np.float32),
        "Glow": rng.random((H, W, 3), dtype=np.float32),
        "Weight": rng.random((H, W, 1), dtype=np.float32),
    }


def raw_channels(path):
    with OpenEXR.File(str(path), separate_channels=True) as exr:
        return {name: np.array(ch.pixels) for part in exr.parts
                for name, ch in part.channels.items()}


def test_round_trip_is_exact_for_every_pass_shape(tmp_path):
    passes = random_passes()
    path = tmp_path / "passes.exr"
    write_multilayer_exr(path, passes)
    back = read_multilayer_exr(path)
    assert set(back) == set(passes)
    for name, a in passes.items():
        assert back[name].dtype == np.float32 and back[name].shape == a.shape
        np.testing.assert_array_equal(back[name], a, err_msg=name)


def test_channels_are_named_as_blender_names_them(tmp_path):
    path = tmp_path / "names.exr"
    write_multilayer_exr(path, random_passes(), layer="ViewLayer")
    names = set(raw_channels(path))
    assert names == {
        "ViewLayer.Alpha.A", "ViewLayer.Depth.Z",
        "ViewLayer.Normal.X", "ViewLayer.Normal.Y", "ViewLayer.Normal.Z",
        "ViewLayer.Position.X", "ViewLayer.Position.Y", "ViewLayer.Position.Z",
        "ViewLayer.GPISSamples.X",
        "ViewLayer.Combined.R", "ViewLayer.Combined.G", "ViewLayer.Combined.B",
        "ViewLayer.Combined.A",
        "ViewLayer.Glow.R", "ViewLayer.Glow.G", "ViewLayer.Glow.B",
        "ViewLayer.Weight.X",
    }
    with OpenEXR.File(str(path), header_only=True) as exr:
        part_names = [p.name() for p in exr.parts]
        marker = exr.parts[0].header.get("BlenderMultiChannel")
    assert part_names[0] == "ViewLayer.Alpha" and "ViewLayer.GPISSamples" in part_names
    assert len(part_names) == 8 and marker


def test_row_zero_is_the_bottom_row_of_the_file(tmp_path):
    depth = np.arange(H * W, dtype=np.float32).reshape(H, W, 1)
    normal = np.stack([depth[..., 0], -depth[..., 0], 2 * depth[..., 0]], axis=-1)
    path = tmp_path / "rows.exr"
    write_multilayer_exr(path, {"Depth": depth, "Normal": normal})
    raw = raw_channels(path)
    np.testing.assert_array_equal(raw["ViewLayer.Depth.Z"], depth[::-1, :, 0])
    np.testing.assert_array_equal(raw["ViewLayer.Normal.Y"], -depth[::-1, :, 0])
    np.testing.assert_array_equal(raw["ViewLayer.Normal.Z"], 2 * depth[::-1, :, 0])


def test_non_contiguous_and_float64_inputs_round_trip(tmp_path):
    rng = np.random.default_rng(4)
    big = rng.normal(size=(2 * H, W, 5))
    big32 = big.astype(np.float32)
    passes = {
        "Depth": big[::2, :, 3:4],
        "Normal": big32[::-2, :, ::2],
        "Alpha": np.asfortranarray(rng.random((H, W))),
    }
    assert not any(a.flags.c_contiguous for a in passes.values())
    path = tmp_path / "strided.exr"
    write_multilayer_exr(path, passes)
    back = read_multilayer_exr(path)
    np.testing.assert_array_equal(back["Depth"], passes["Depth"].astype(np.float32))
    np.testing.assert_array_equal(back["Normal"], passes["Normal"])
    np.testing.assert_array_equal(back["Alpha"], passes["Alpha"].astype(np.float32)[..., None])


def test_attributes_round_trip(tmp_path):
    attributes = {"gpis.method": "adaptive", "gpis.seed": 12345, "gpis.eta": 1e-3,
                  "gpis.samples": -7, "note": "unicode é ok"}
    path = tmp_path / "attrs.exr"
    write_multilayer_exr(path, {"Alpha": np.zeros((H, W, 1))}, attributes=attributes)
    back = read_exr_attributes(path)
    assert back["gpis.method"] == "adaptive" and back["note"] == "unicode é ok"
    assert back["gpis.seed"] == 12345 and back["gpis.samples"] == -7
    assert back["gpis.eta"] == float(np.float32(1e-3))
    assert set(back) == set(attributes)


@pytest.mark.parametrize("attributes, word", [
    ({"flag": True}, "bool"), ({"big": 2**40}, "32-bit"), ({"raw": b"x"}, "bytes"),
    ({"compression": "none"}, "standard"), ({"": 1}, "names"), ([("a", 1)], "dict"),
])
def test_bad_attributes_are_refused(tmp_path, attributes, word):
    with pytest.raises(ValueError, match="attributes") as info:
        write_multilayer_exr(tmp_path / "x.exr", {"Alpha": np.zeros((2, 2))}, attributes=attributes)
    assert word in str(info.value)


@pytest.mark.parametrize("passes, word", [
    ({}, "non-empty"),
    ({"Depth.Z": np.zeros((2, 2))}, "'.'"),
    ({"Normal": np.zeros((2, 2, 2))}, "Normal needs 3"),
    ({"Depth": np.zeros((2, 2, 3))}, "Depth needs 1"),
    ({"Glow": np.zeros((2, 2, 5))}, "1 to 4"),
    ({"Alpha": np.zeros((2, 2)), "Depth": np.zeros((3, 2))}, "other passes"),
    ({"Alpha": np.zeros(4)}, "shape"),
])
def test_bad_passes_are_refused(tmp_path, passes, word):
    with pytest.raises(ValueError, match="passes") as info:
        write_multilayer_exr(tmp_path / "x.exr", passes)
    assert word in str(info.value)


def test_layer_selection(tmp_path):
    z = np.arange(6, dtype=np.float32).reshape(2, 3)
    parts = [OpenEXR.Part({}, {"Front.Depth.Z": z}, "Front.Depth"),
             OpenEXR.Part({}, {"Back.Depth.Z": 2 * z}, "Back.Depth")]
    path = tmp_path / "layers.exr"
    OpenEXR.File(parts).write(str(path))
    with pytest.raises(ValueError, match="layer"):
        read_multilayer_exr(path)
    with pytest.raises(ValueError, match="Side"):
        read_multilayer_exr(path, layer="Side")
    np.testing.assert_array_equal(read_multilayer_exr(path, layer="Back")["Depth"][..., 0],
                                  2 * z[::-1])


def test_a_plain_rgba_file_is_not_taken_for_multilayer(tmp_path):
    path = tmp_path / "plain.exr"
    OpenEXR.File({}, {"R": np.zeros((2, 2), np.float32)}).write(str(path))
    with pytest.raises(ValueError, match="multilayer"):
        read_multilayer_exr(path)


def test_half_float_channels_are_read_as_float32(tmp_path):
    z = np.linspace(0, 1, 12, dtype=np.float16).reshape(3, 4)
    path = tmp_path / "half.exr"
    OpenEXR.File({}, {"ViewLayer.Mist.Z": z}).write(str(path))
    mist = read_multilayer_exr(path)["Mist"]
    assert mist.dtype == np.float32
    np.testing.assert_array_equal(mist[..., 0], z[::-1].astype(np.float32))


def test_missing_openexr_gives_a_clear_import_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "OpenEXR", None)
    with pytest.raises(ImportError, match="OpenEXR Python package"):
        write_multilayer_exr(tmp_path / "x.exr", {"Alpha": np.zeros((2, 2))})
    with pytest.raises(ImportError, match="pip install OpenEXR"):
        read_multilayer_exr(tmp_path / "x.exr")

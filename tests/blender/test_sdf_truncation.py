"""The render's SDF grid is exact wherever the GP mean ``a * sdf + b`` is
within ``BAND_SIGMAS sigma`` of zero, on both sides of the surface and for
either sign of the Mean Offset ``b``: the clamped values ``b +- a B`` of the
grid stay at least ``BAND_SIGMAS sigma`` from zero."""

import importlib
import pathlib
from types import SimpleNamespace

import bpy
import pytest

EXAMPLE = pathlib.Path(__file__).resolve().parents[2] / "examples" / "example.blend"


@pytest.mark.parametrize("offset", [-0.3, 0.0, 0.1, 0.3, 1.5])
def test_sdf_band_covers_both_sides_of_the_mean(extension, offset):
    render_job = importlib.import_module(extension + ".operators.render_job")
    sigma, scale = 0.05, 2.0
    obj = SimpleNamespace(kernel=SimpleNamespace(sigma=sigma), mean_offset=offset, mean_scale=scale)
    band = render_job.sdf_band(obj)
    reach = render_job.BAND_SIGMAS * sigma
    # Ends of the sdf interval where |a * sdf + b| <= BAND_SIGMAS sigma.
    inner, outer = (-reach - offset) / scale, (reach - offset) / scale
    assert band >= max(abs(inner), abs(outer)) * (1 - 1e-15)
    assert offset + scale * band >= reach * (1 - 1e-15)
    assert offset - scale * band <= -reach * (1 - 1e-15)


def test_rendered_grid_of_a_positive_offset_keeps_the_inside_clamp_beyond_the_band(extension):
    """On the example with a Mean Offset of 3 sigma, the grid the render
    builds holds ``clamp(sdf, -B, B)`` with ``b - a B <= -BAND_SIGMAS sigma``."""
    render_job = importlib.import_module(extension + ".operators.render_job")
    bpy.ops.wm.open_mainfile(filepath=str(EXAMPLE))
    bpy.context.scene.gpis_render.sdf_resolution = 40
    g = bpy.data.objects["Suzanne"].gpis
    g.mean_offset = 3.0 * g.sigma
    job = render_job.read_job(bpy.context, output=False)
    (field,) = job.build_fields()
    mean = field.mean
    reach = render_job.BAND_SIGMAS * g.sigma
    assert mean.offset == pytest.approx(g.mean_offset) and mean.offset > 0
    assert mean.offset - mean.scale * mean.inner.band <= -reach * (1 - 1e-12)
    assert mean.offset + mean.scale * mean.inner.band >= reach * (1 - 1e-12)

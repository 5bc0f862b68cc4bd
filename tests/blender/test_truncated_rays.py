"""Rays that reach the marcher's cap of GP samples end as misses; the render
says so (Render GPIS Passes and F12) instead of showing a partly or wholly
empty image without a word."""

import inspect
import sys

import bpy
import pytest

import blender_scenes

CAP = 40


@pytest.fixture
def capped(empty_file, extension, monkeypatch):
    """A sphere and, for speed, the cap lowered from 100000 to ``CAP`` samples:
    with lengthscale 0.002 a ray needs several hundred samples through the band."""
    scene = bpy.context.scene
    blender_scenes.add_camera(resolution=(8, 6))
    blender_scenes.add_gpis_uv_sphere(sigma=0.05, lengthscale=0.002)
    blender_scenes.set_render(samples=1, sdf_resolution=32)
    scene.render.threads_mode, scene.render.threads = "FIXED", 1
    march = sys.modules[f"{extension}.gpis_addon.marching.march"].march
    names = list(inspect.signature(march).parameters)
    defaults = list(march.__defaults__)
    defaults[names.index("max_samples") - (len(names) - len(defaults))] = CAP
    monkeypatch.setattr(march, "__defaults__", tuple(defaults))
    monkeypatch.setattr(sys.modules[f"{extension}.operators.render_job"], "MAX_SAMPLES", CAP)
    return scene


def _cap_warnings(out):
    return [line for line in out.splitlines()
            if line.startswith("Warning:") and f"stopped at the cap of {CAP} GP samples" in line]


def test_render_passes_warns_when_rays_reach_the_cap(capped, capfd):
    capfd.readouterr()
    assert bpy.ops.gpis.render_passes() == {"FINISHED"}
    (warning,) = _cap_warnings(capfd.readouterr().out)
    assert "of 48 rays" in warning and "raise the lengthscale" in warning
    sphere = capped.objects["Sphere"].gpis
    sphere.sigma, sphere.lengthscale = 1e-3, 0.5  # a few samples per ray: no warning
    capfd.readouterr()
    bpy.ops.gpis.render_passes()
    assert _cap_warnings(capfd.readouterr().out) == []


def test_f12_warns_when_rays_reach_the_cap(capped, capfd):
    capped.render.engine = "GPIS"
    capfd.readouterr()
    bpy.ops.render.render()
    assert len(_cap_warnings(capfd.readouterr().out)) == 1

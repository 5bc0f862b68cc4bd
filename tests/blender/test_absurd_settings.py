"""Infinite and absurd settings are refused by name, through the core's validators.

Blender stores an infinite float property as FLT_MAX (3.4e38), which is
finite to Python: the prior's settings must lie in
``[1 / MAX_SETTING, MAX_SETTING]`` so that the products the render forms
stay finite.  Every refusal leaves the file and the disk unchanged.
"""

import importlib
import math

import bpy
import pytest

from test_blender_operator_errors import _counts, valid_scene  # noqa: F401 (fixture)

FLT_MAX = 3.4028234663852886e38


def _set(name, value, **extra):
    def apply(sphere):
        for key, other in extra.items():
            setattr(sphere.gpis, key, other)
        setattr(sphere.gpis, name, value)
    return apply


def _set_lengthscales(values):
    return _set("lengthscales", values, anisotropic=True)


CASES = {
    "sigma inf": (_set("sigma", math.inf), r"'Sphere': Sigma must be finite.*FLT_MAX"),
    "sigma FLT_MAX": (_set("sigma", FLT_MAX), r"'Sphere': Sigma must be finite.*FLT_MAX"),
    "sigma 1e35": (_set("sigma", 1e35), r"'Sphere': Sigma must be at most 1e\+30"),
    "sigma 1e-35": (_set("sigma", 1e-35), r"'Sphere': Sigma must be at least 1e-30"),
    "lengthscale inf": (_set("lengthscale", math.inf), r"'Sphere': Lengthscale must be finite"),
    "lengthscale 1e-40": (_set("lengthscale", 1e-40), r"'Sphere': Lengthscale must be at least"),
    "lengthscale Z FLT_MAX": (_set_lengthscales((0.2, 0.2, FLT_MAX)),
                              r"'Sphere': Lengthscale Z must be finite"),
    "lengthscale X 1e-38": (_set_lengthscales((1e-38, 0.2, 0.2)),
                            r"'Sphere': Lengthscale X must be at least"),
    "alpha inf": (_set("rq_alpha", math.inf, kernel="RATIONAL_QUADRATIC"),
                  r"'Sphere': Alpha must be finite"),
    "mean scale FLT_MAX": (_set("mean_scale", FLT_MAX), r"'Sphere': Mean Scale must be finite"),
    "mean scale 1e-33": (_set("mean_scale", 1e-33), r"'Sphere': Mean Scale must be at least"),
    "mean offset -inf": (_set("mean_offset", -math.inf), r"'Sphere': Mean Offset must be finite"),
    "mean offset 1e32": (_set("mean_offset", 1e32), r"'Sphere': Mean Offset must be at most"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_absurd_setting_is_refused_by_name(valid_scene, case):  # noqa: F811
    sphere, output = valid_scene
    mutate, message = CASES[case]
    mutate(sphere)
    before = _counts()
    with pytest.raises(RuntimeError, match="^Error: GPIS object " + message):
        bpy.ops.gpis.render_passes()
    assert _counts() == before
    assert not any(image.name.startswith("GPIS ") for image in bpy.data.images)
    assert not output.exists() and not output.parent.exists()


def test_blender_stores_infinity_as_flt_max(valid_scene):  # noqa: F811
    sphere, _ = valid_scene
    sphere.gpis.sigma = math.inf
    assert sphere.gpis.sigma == FLT_MAX


def test_the_core_refuses_the_same_values(extension):
    kernels = importlib.import_module(extension + ".gpis_addon.gp.kernels")
    means = importlib.import_module(extension + ".gpis_addon.geometry.means")
    with pytest.raises(ValueError, match="^sigma must be finite.*FLT_MAX"):
        kernels.SquaredExponential(FLT_MAX, 0.1)
    with pytest.raises(ValueError, match="^lengthscale must be at least"):
        kernels.Matern52(0.1, (0.1, 1e-31, 0.1))
    with pytest.raises(ValueError, match="^scale must be finite"):
        means.AffineMean(means.PlaneSDF([0, 0, 1], 0.0), FLT_MAX, 0.0)
    with pytest.raises(ValueError, match="^offset must be at most"):
        means.AffineMean(means.PlaneSDF([0, 0, 1], 0.0), 1.0, -1e31)

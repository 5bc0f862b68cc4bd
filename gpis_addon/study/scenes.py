"""Built-in scenes of the error study (``python -m gpis_addon.study --scene NAME``).

Each is a function of the image size returning ``(fields, camera)``:
spheres at three lengthscales, two surface-like spheres, a plane seen at a
grazing angle (long chords through a rough surface) and fine volumetric fuzz
(chords of 100 to 200 lengthscales), with the squared exponential and with
Matern 5/2 (whose rays the adaptive marcher draws with the exact
state-space sampler).
"""

import numpy as np

from ..field import GPIS
from ..geometry.means import PlaneSDF, SphereSDF
from ..gp.kernels import Matern52, SquaredExponential
from ..render.camera import Camera


def _camera(size, distance=4.0):
    m = np.eye(4)
    m[2, 3] = distance
    return Camera(matrix_world=m, resolution_x=size, resolution_y=size, lens=50.0,
                  sensor_width=36.0, clip_start=0.1, clip_end=100.0)


def _looking_at(size, eye, target, clip_end):
    """A camera at ``eye`` looking at ``target`` with world +z up."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, np.cross(back, right), back, eye
    return Camera(matrix_world=m, resolution_x=size, resolution_y=size, lens=50.0,
                  sensor_width=36.0, clip_start=0.1, clip_end=clip_end)


def _scene_volumetric(size):
    return [GPIS(SphereSDF([0.0, 0.0, 0.0], 1.0), SquaredExponential(0.1, 0.05))], _camera(size)


def _scene_fine(size):
    return [GPIS(SphereSDF([0.0, 0.0, 0.0], 1.0), SquaredExponential(0.1, 0.02))], _camera(size)


def _scene_surface(size):
    return [GPIS(SphereSDF([-0.45, 0.0, 0.0], 0.5), SquaredExponential(0.02, 0.3)),
            GPIS(SphereSDF([0.55, 0.1, -0.3], 0.4), SquaredExponential(0.05, 0.15))], _camera(size)


def _scene_grazing(size):
    # The camera's central ray meets the plane at 1.4 degrees: chords of 20 to
    # 60 lengthscales through the band of a rough, surface-like prior.
    field = GPIS(PlaneSDF([0.0, 0.0, 1.0], 0.0), SquaredExponential(0.005, 0.05))
    return [field], _looking_at(size, (0.0, -4.0, 0.1), (0.0, 0.0, 0.0), clip_end=12.0)


def _scene_fuzz(size):
    return [GPIS(SphereSDF([0.0, 0.0, 0.0], 1.0), SquaredExponential(0.1, 0.01))], _camera(size)


def _scene_fuzz_matern(size):
    return [GPIS(SphereSDF([0.0, 0.0, 0.0], 1.0), Matern52(0.1, 0.01))], _camera(size)


SCENES = {
    "volumetric": ("a unit sphere, SE kernel sigma 0.1, lengthscale 0.05 (1/20 of the radius)",
                   _scene_volumetric),
    "fine": ("a unit sphere, SE kernel sigma 0.1, lengthscale 0.02 (1/50 of the radius)",
             _scene_fine),
    "surface": ("two spheres (radius 0.5, sigma 0.02, l 0.3; radius 0.4, sigma 0.05, l 0.15)",
                _scene_surface),
    "grazing": ("a plane seen at 1.4 degrees, SE kernel sigma 0.005, lengthscale 0.05 "
                "(rough surface, chords of 20 to 60 lengthscales)", _scene_grazing),
    "fuzz": ("a unit sphere, SE kernel sigma 0.1, lengthscale 0.01 (volumetric fuzz, chords "
             "of 100 to 200 lengthscales)", _scene_fuzz),
    "fuzz-matern": ("a unit sphere, Matern 5/2 kernel sigma 0.1, lengthscale 0.01 (volumetric fuzz, "
                    "twice differentiable realizations, chords of 100 to 200 lengthscales)",
                    _scene_fuzz_matern),
}

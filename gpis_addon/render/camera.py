"""Camera rays as Blender and Cycles generate them.

A :class:`Camera` holds the plain values a Blender camera exposes (object
matrix, camera data, render resolution) and turns continuous pixel
coordinates into world-space rays.

Pixel ``(i, j)`` covers ``[i, i + 1) x [j, j + 1)``; ``j = 0`` is the BOTTOM
row, as in Blender's ``Image.pixels``; the pixel centre is ``(i + 0.5,
j + 0.5)``. With ``W, H`` the size after the resolution percentage,
``ycor = pixel_aspect_y / pixel_aspect_x`` and ``viewfac = W`` for a
horizontal sensor fit or ``ycor * H`` for a vertical one, pixel coordinates
map to the camera-space view plane at unit distance by::

    x = (px - W / 2 + shift_x * viewfac) * pixel_size
    y = ((py - H / 2) * ycor + shift_y * viewfac) * pixel_size

with ``pixel_size = (sensor / lens) / viewfac`` (perspective) or
``ortho_scale / viewfac`` (orthographic). Sensor fit ``AUTO`` is horizontal
when ``pixel_aspect_x * W >= pixel_aspect_y * H`` and then, like
``HORIZONTAL``, uses ``sensor_width``; ``VERTICAL`` uses ``sensor_height``.
The camera looks down its local -z axis; a perspective ray starts at the
camera and passes through ``(x, y, -1)``, an orthographic ray starts at
``(x, y, 0)`` and runs along -z. The object's scale is ignored: the matrix
columns are normalised as ``Matrix.normalized()`` does.

The clip planes are planes of constant camera depth ``z_c = -(camera-space
z)``; :meth:`Camera.rays` converts them to distances along each unit ray.
"""

from dataclasses import dataclass, field

import numpy as np

from .. import validation

CAMERA_TYPES = ("PERSP", "ORTHO")
SENSOR_FITS = ("AUTO", "HORIZONTAL", "VERTICAL")

# SeedSequence spawn-key tag of the pixel jitter stream (see pixel_samples).
JITTER_STREAM = 0


def _normalized_matrix(name, value):
    """Validate a 4x4 affine matrix and normalise its three axis columns."""
    m = np.array(value, dtype=np.float64)
    if m.shape != (4, 4):
        raise validation.ArgumentError(f"{name} must be a 4x4 matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise validation.ArgumentError(f"{name} must be finite")
    if not np.allclose(m[3], (0.0, 0.0, 0.0, 1.0), rtol=0.0, atol=1e-9):
        raise validation.ArgumentError(f"{name} must be affine (last row 0 0 0 1), got {m[3].tolist()}")
    lengths = np.linalg.norm(m[:3, :3], axis=0)
    if np.any(lengths < 1e-12):
        raise validation.ArgumentError(f"{name} has a zero-length axis (zero scale)")
    m[:3, :3] /= lengths
    if abs(np.linalg.det(m[:3, :3])) < 1e-9:
        raise validation.ArgumentError(f"{name} is degenerate: its axes are not independent")
    m[3] = (0.0, 0.0, 0.0, 1.0)
    return m


def _choice(name, value, choices):
    if value not in choices:
        raise validation.ArgumentError(f"{name} must be one of {', '.join(choices)}, got {value!r}")
    return value


@dataclass(frozen=True, eq=False)
class Camera:
    """A Blender camera as plain values.

    The field names and defaults are those of ``Object.matrix_world``,
    ``Camera`` data (``type``, ``lens``, ``sensor_width``, ``sensor_height``,
    ``sensor_fit``, ``ortho_scale``, ``shift_x``, ``shift_y``, ``clip_start``,
    ``clip_end``; lens and sensor in millimetres) and ``RenderSettings``
    (``resolution_x``, ``resolution_y``, ``resolution_percentage``,
    ``pixel_aspect_x``, ``pixel_aspect_y``). ``matrix_world`` may be
    anything numpy turns into a 4x4 array (a ``mathutils.Matrix`` works) and
    is stored normalised (scale removed). Panoramic cameras are refused.
    """

    matrix_world: np.ndarray = field(default_factory=lambda: np.eye(4))
    type: str = "PERSP"
    lens: float = 50.0
    sensor_width: float = 36.0
    sensor_height: float = 24.0
    sensor_fit: str = "AUTO"
    ortho_scale: float = 6.0
    shift_x: float = 0.0
    shift_y: float = 0.0
    resolution_x: int = 1920
    resolution_y: int = 1080
    resolution_percentage: int = 100
    pixel_aspect_x: float = 1.0
    pixel_aspect_y: float = 1.0
    clip_start: float = 0.1
    clip_end: float = 1000.0

    def __post_init__(self):
        def put(name, value):
            object.__setattr__(self, name, value)

        put("matrix_world", _normalized_matrix("matrix_world", self.matrix_world))
        put("type", _choice("type", self.type, CAMERA_TYPES))
        put("sensor_fit", _choice("sensor_fit", self.sensor_fit, SENSOR_FITS))
        for name in ("lens", "sensor_width", "sensor_height", "ortho_scale",
                     "pixel_aspect_x", "pixel_aspect_y"):
            put(name, validation.positive_scalar(name, getattr(self, name)))
        for name in ("shift_x", "shift_y"):
            put(name, validation.finite_scalar(name, getattr(self, name)))
        for name in ("resolution_x", "resolution_y", "resolution_percentage"):
            put(name, validation.positive_int(name, getattr(self, name)))
        clip_start = validation.finite_scalar("clip_start", self.clip_start)
        if clip_start < 0.0:
            raise validation.ArgumentError(f"clip_start must be >= 0, got {self.clip_start!r}")
        clip_end = validation.finite_scalar("clip_end", self.clip_end)
        if not clip_start < clip_end:
            raise validation.ArgumentError(
                f"clip_end must be greater than clip_start, got clip_start={clip_start}, "
                f"clip_end={clip_end}")
        put("clip_start", clip_start)
        put("clip_end", clip_end)
        for name, size in (("resolution_x", self.width), ("resolution_y", self.height)):
            if size < 1:
                raise validation.ArgumentError(
                    f"{name} at {self.resolution_percentage}% gives an image of zero pixels")
        self._put_view_plane()

    def _put_view_plane(self):
        W, H = self.width, self.height
        ycor = self.pixel_aspect_y / self.pixel_aspect_x
        if self.sensor_fit == "AUTO":
            horizontal = self.pixel_aspect_x * W >= self.pixel_aspect_y * H
        else:
            horizontal = self.sensor_fit == "HORIZONTAL"
        viewfac = W if horizontal else ycor * H
        if self.type == "ORTHO":
            extent = self.ortho_scale
        else:
            sensor = self.sensor_height if self.sensor_fit == "VERTICAL" else self.sensor_width
            extent = sensor / self.lens
        object.__setattr__(self, "_ycor", ycor)
        object.__setattr__(self, "_viewfac", float(viewfac))
        object.__setattr__(self, "_pixel_size", extent / viewfac)
        object.__setattr__(self, "_world_to_camera", np.linalg.inv(self.matrix_world))

    @property
    def width(self):
        """Image width in pixels: ``resolution_x * percentage // 100`` as Blender renders."""
        return self.resolution_x * self.resolution_percentage // 100

    @property
    def height(self):
        """Image height in pixels: ``resolution_y * percentage // 100``."""
        return self.resolution_y * self.resolution_percentage // 100

    @property
    def location(self):
        """Camera position in world space, shape (3,)."""
        return self.matrix_world[:3, 3].copy()

    def view_plane(self, px, py):
        """Camera-space view-plane coordinates ``(x, y)`` of pixel coordinates.

        For a perspective camera ``(x, y, -1)`` is a point on the ray; for an
        orthographic one ``(x, y, 0)`` is the ray's origin. Arrays broadcast.
        """
        px = np.asarray(px, dtype=np.float64)
        py = np.asarray(py, dtype=np.float64)
        s = self._pixel_size
        x = (px - 0.5 * self.width + self.shift_x * self._viewfac) * s
        y = ((py - 0.5 * self.height) * self._ycor + self.shift_y * self._viewfac) * s
        return x, y

    def rays(self, px, py):
        """World-space rays through continuous pixel coordinates.

        ``px`` and ``py`` broadcast to a common shape and are flattened in C
        order to R rays. Returns ``(origins (R,3), directions (R,3) unit,
        t_min (R,), t_max (R,))`` where ``t_min``/``t_max`` are the distances
        along each ray to the clip planes ``z_c = clip_start`` and
        ``z_c = clip_end``: ``t = z_c * |M d_c|`` for the camera-space
        direction ``d_c`` with ``d_c.z = -1`` (M the normalised matrix).
        """
        px, py = np.broadcast_arrays(np.asarray(px, dtype=np.float64),
                                     np.asarray(py, dtype=np.float64))
        if not (np.all(np.isfinite(px)) and np.all(np.isfinite(py))):
            raise validation.ArgumentError("px and py must be finite")
        x, y = self.view_plane(px.ravel(), py.ravel())
        rot = self.matrix_world[:3, :3]
        loc = self.matrix_world[:3, 3]
        n = x.size
        if self.type == "PERSP":
            d_cam = np.stack([x, y, -np.ones(n)], axis=1)
            origins = np.broadcast_to(loc, (n, 3)).copy()
        else:
            d_cam = np.broadcast_to((0.0, 0.0, -1.0), (n, 3))
            origins = np.stack([x, y, np.zeros(n)], axis=1) @ rot.T + loc
        d_world = d_cam @ rot.T
        depth_per_length = np.linalg.norm(d_world, axis=1)
        directions = d_world / depth_per_length[:, None]
        t_min = self.clip_start * depth_per_length
        t_max = self.clip_end * depth_per_length
        return origins, directions, t_min, t_max

    def pixel_samples(self, samples, seed, first_sample=0):
        """Jittered sample positions ``(px, py)``, each of shape (samples, H, W).

        ``px[s, j, i] = i + u`` and ``py[s, j, i] = j + v`` with ``u, v``
        uniform on [0, 1), for camera sample index ``first_sample + s``.
        The jitter of sample index k is drawn from its own generator,
        ``SeedSequence(seed, spawn_key=(JITTER_STREAM, k))``, so any split of
        the sample indices into batches gives the same positions.
        """
        samples = validation.positive_int("samples", samples)
        seed = validation.positive_int("seed", seed, minimum=0)
        first_sample = validation.positive_int("first_sample", first_sample, minimum=0)
        H, W = self.height, self.width
        px = np.empty((samples, H, W))
        py = np.empty((samples, H, W))
        cols = np.arange(W, dtype=np.float64)
        rows = np.arange(H, dtype=np.float64)[:, None]
        for s in range(samples):
            ss = np.random.SeedSequence(seed, spawn_key=(JITTER_STREAM, first_sample + s))
            u = np.random.default_rng(ss).random((2, H, W))
            px[s] = cols + u[0]
            py[s] = rows + u[1]
        return px, py

    def planar_depth(self, points):
        """Depth along the camera's -z axis of world points (P,3) -> (P,).

        This is what Cycles writes into its Depth (Z) pass for perspective
        and orthographic cameras; it is not the distance to the camera.
        """
        p = validation.points3("points", points)
        local = (p - self.matrix_world[:3, 3]) @ self._world_to_camera[:3, :3].T
        return -local[:, 2]

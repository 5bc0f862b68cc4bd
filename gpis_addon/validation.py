"""Argument checks shared by the public API.

Every check of the core raises ``ArgumentError`` (a ``ValueError``) whose
message starts with the argument's name, so a script or an operator can tell
the user exactly what is wrong; any other exception is a bug, not a setting.
"""

import argparse
import re

import numpy as np

from .vectors import norms


class ArgumentError(ValueError):
    """A bad argument or setting; ``argument`` is its name (the message's first word)."""

    @property
    def argument(self):
        match = re.match(r"[A-Za-z_][\w.\[\]]*", str(self))
        return match.group(0) if match else None

# Blender stores an infinite float property as the largest float32, FLT_MAX.
FLOAT32_MAX = float(np.finfo(np.float32).max)
# Magnitudes of a prior's settings (sigma, lengthscales, alpha, mean scale and
# offset) lie in [1 / MAX_SETTING, MAX_SETTING]: a product or quotient of up to
# ten of them, as the kernels' derivatives (sigma^2 / l^4) and the SDF band
# ((6 sigma - b) / a) form, then stays within 1e300, finite in float64.
MAX_SETTING = 1e30


def positive_scalar(name, value):
    """Return ``value`` as a float, requiring it to be finite and > 0."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ArgumentError(f"{name} must be a positive number, got {value!r}") from None
    if not np.isfinite(v) or v <= 0.0:
        raise ArgumentError(f"{name} must be a positive finite number, got {value!r}")
    return v


def finite_scalar(name, value):
    """Return ``value`` as a float, requiring it to be finite."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ArgumentError(f"{name} must be a number, got {value!r}") from None
    if not np.isfinite(v):
        raise ArgumentError(f"{name} must be finite, got {value!r}")
    return v


def _setting_magnitude(name, v, value):
    if abs(v) >= FLOAT32_MAX:
        raise ArgumentError(f"{name} must be finite, got {value!r} "
                         "(Blender's infinity, FLT_MAX)")
    if abs(v) > MAX_SETTING:
        raise ArgumentError(f"{name} must be at most {MAX_SETTING:g} in magnitude, got {value!r}")
    return v


def setting_positive(name, value):
    """A prior's positive setting: ``positive_scalar`` in ``[1/MAX_SETTING, MAX_SETTING]``.

    FLT_MAX, Blender's stored infinity, is refused as infinite."""
    v = _setting_magnitude(name, positive_scalar(name, value), value)
    if v < 1.0 / MAX_SETTING:
        raise ArgumentError(f"{name} must be at least {1.0 / MAX_SETTING:g}, got {value!r}")
    return v


def setting_finite(name, value):
    """A prior's signed setting: ``finite_scalar`` of magnitude at most MAX_SETTING."""
    return _setting_magnitude(name, finite_scalar(name, value), value)


def open_unit_interval(name, value):
    """Return ``value`` as a float in the open interval (0, 1)."""
    v = finite_scalar(name, value)
    if not 0.0 < v < 1.0:
        raise ArgumentError(f"{name} must lie strictly between 0 and 1, got {value!r}")
    return v


def int_at_least(minimum, maximum=None):
    """An ``argparse`` type: an integer of at least ``minimum`` (and at most ``maximum``)."""
    def integer(text):
        # argparse names the type by this function's name ("invalid integer value: 'abc'").
        value = int(text)
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {value}")
        if maximum is not None and value > maximum:
            raise argparse.ArgumentTypeError(f"must be an integer <= {maximum}, got {value}")
        return value
    return integer


def positive_int(name, value, minimum=1):
    """Return ``value`` as an int >= ``minimum``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ArgumentError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise ArgumentError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def vector3(name, value):
    """Return ``value`` as a finite float64 array of shape (3,)."""
    a = np.asarray(value, dtype=np.float64)
    if a.shape != (3,):
        raise ArgumentError(f"{name} must have 3 components, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ArgumentError(f"{name} must be finite, got {a.tolist()}")
    return a


def _real_array(name, value):
    """``value`` as a float64 array; complex, text and other non-real input is refused."""
    raw = np.asarray(value)
    if raw.dtype.kind not in "biuf":
        raise ArgumentError(f"{name} must hold real numbers, got {raw.dtype} values")
    return raw.astype(np.float64)


def points3(name, value):
    """Return ``value`` as a finite float64 array of shape (P, 3)."""
    a = _real_array(name, value)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ArgumentError(f"{name} must have shape (N, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ArgumentError(f"{name} must be finite")
    return a


def unit_directions(name, value):
    """Return directions of shape (R, 3) normalised to unit length.

    Zero-length or non-finite directions are refused: a ray needs a direction.
    """
    d = points3(name, value)
    # Component by component: numpy reduces a short last axis slowly.
    bad = ~((d[:, 0] != 0.0) | (d[:, 1] != 0.0) | (d[:, 2] != 0.0))
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise ArgumentError(f"{name} has zero length at ray {i}")
    with np.errstate(over="ignore", under="ignore"):
        length = norms(d)
    # Huge components overflow the norm, tiny ones underflow it: those rows
    # are scaled by their largest component first.
    odd = np.flatnonzero(~((length > 1e-150) & (length < 1e150)))
    if odd.size:
        d = d.copy()
        d[odd] /= np.abs(d[odd]).max(axis=1)[:, None]
        length[odd] = np.linalg.norm(d[odd], axis=1)
    return d / length[:, None]


def ray_interval(name, value, n_rays, default):
    """Broadcast ``value`` (scalar or (R,)) to a float64 array of shape (R,)."""
    if value is None:
        value = default
    a = np.asarray(value, dtype=np.float64)
    if a.ndim == 0:
        a = np.full(n_rays, float(a))
    if a.shape != (n_rays,):
        raise ArgumentError(f"{name} must be a scalar or have shape ({n_rays},), got {a.shape}")
    if np.any(np.isnan(a)):
        raise ArgumentError(f"{name} must not contain NaN")
    return a

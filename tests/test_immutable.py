"""Kernels cannot change once made, and a kernel class must give every profile method."""

import numpy as np
import pytest

from gpis_addon import Matern52, RationalQuadratic, SquaredExponential
from gpis_addon.gp.kernels import Kernel


@pytest.mark.parametrize("name, value", [("sigma", 2.0), ("lengthscale", 0.5), ("alpha", 3.0),
                                         ("precision", np.eye(3))])
def test_kernel_attributes_cannot_be_set(name, value):
    kernel = RationalQuadratic(0.1, 0.2, alpha=2.0)
    with pytest.raises(AttributeError, match="cannot be changed"):
        setattr(kernel, name, value)
    assert kernel.sigma == 0.1 and kernel.alpha == 2.0
    np.testing.assert_array_equal(kernel.precision, np.diag(np.full(3, 1.0 / 0.2**2)))


@pytest.mark.parametrize("name", ["lengthscale", "rotation", "precision"])
def test_kernel_arrays_are_read_only(name):
    kernel = SquaredExponential(0.1, [0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="read-only"):
        getattr(kernel, name)[0] = 1.0


def test_a_kernel_does_not_share_the_callers_array():
    lengthscales = np.array([0.1, 0.2, 0.3])
    kernel = Matern52(0.1, lengthscales)
    lengthscales[0] = 5.0
    assert kernel.lengthscale[0] == 0.1 and lengthscales.flags.writeable


def test_a_kernel_class_without_its_profile_fails_at_construction():
    class Incomplete(Kernel):
        curvature = 1.0

        def phi(self, r):
            return np.exp(-r * r / 2)

    with pytest.raises(TypeError, match="d2phi_q"):
        Incomplete(0.1, 0.2)


def test_means_cannot_be_changed_once_made():
    from gpis_addon import AffineMean, SphereSDF

    mean = AffineMean(SphereSDF([0.0, 0.0, 0.0], 1.0), 2.0, 0.1)
    for name, value in [("scale", 3.0), ("offset", 0.0), ("lipschitz", 1.0)]:
        with pytest.raises(AttributeError, match="cannot be changed"):
            setattr(mean, name, value)
    with pytest.raises(AttributeError, match="cannot be changed"):
        mean.inner.radius = 2.0
    assert mean.lipschitz == 2.0 and mean.inner.radius == 1.0

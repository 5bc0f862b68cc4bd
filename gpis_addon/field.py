"""The GPIS field ``f(x) = mu(x) + g(x)``, ``g ~ GP(0, k)``."""

from .gp.kernels import Kernel
from .geometry.means import Mean
from .validation import ArgumentError


class GPIS:
    """A Gaussian process implicit surface: a mean and a stationary kernel."""

    def __init__(self, mean, kernel):
        if not isinstance(mean, Mean):
            raise ArgumentError(f"mean must be a gpis_addon Mean, got {type(mean).__name__}")
        if not isinstance(kernel, Kernel):
            raise ArgumentError(f"kernel must be a gpis_addon Kernel, got {type(kernel).__name__}")
        self.mean = mean
        self.kernel = kernel

    def __repr__(self):
        return f"GPIS({type(self.mean).__name__}, {type(self.kernel).__name__}(sigma={self.kernel.sigma:g}))"

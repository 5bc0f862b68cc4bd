"""Objects that cannot change once built, like ``Camera`` and ``Material``.

Kernels and means carry derived values (a kernel's precision matrix from its
lengthscales, an affine mean's Lipschitz constant from its scale); setting
one attribute afterwards would leave the others stale. An ``Immutable``
object takes its attributes in ``__init__`` and refuses every change of a
public attribute after it: make a new object instead. Private attributes
(a leading underscore) stay writable for caches built on first use.
"""

import abc


class _FrozenAfterInit(abc.ABCMeta):
    def __call__(cls, *args, **kwargs):
        obj = super().__call__(*args, **kwargs)
        object.__setattr__(obj, "_frozen", True)
        return obj


class Immutable(metaclass=_FrozenAfterInit):
    """Base of classes whose instances are frozen once ``__init__`` returns."""

    def __setattr__(self, name, value):
        if getattr(self, "_frozen", False) and not name.startswith("_"):
            raise AttributeError(f"{type(self).__name__} cannot be changed once made "
                                 f"(setting {name!r}): make a new one")
        object.__setattr__(self, name, value)

    def __delattr__(self, name):
        if getattr(self, "_frozen", False) and not name.startswith("_"):
            raise AttributeError(f"{type(self).__name__} cannot be changed once made "
                                 f"(deleting {name!r})")
        object.__delattr__(self, name)

"""A package's public names, each imported from the module that defines it on first use.

Used by the packages whose submodules weigh very differently (:mod:`shera_dask.config`,
:mod:`shera_dask.workflow`): importing the package, or one light submodule of it, does not import
the heavy ones.  Imports nothing but :mod:`importlib`.  :mod:`shera_dask` itself has the same
few lines of its own, because ``import shera_dask`` imports no other module, this one included.
"""

from __future__ import annotations

from importlib import import_module


def lazy_attributes(namespace: dict, names: dict[str, str], submodules=()):
    """The module-level ``__getattr__`` and ``__dir__`` of a package with lazily imported names.

    Parameters
    ----------
    namespace : dict
        The package's ``globals()``.
    names : dict of str -> str
        Public name -> the module that defines it, absolute (``"shera_dask.store"``) or relative
        to the package (``".run"``).
    submodules : iterable of str
        Submodules reachable as attributes before anything has imported them
        (``package.runtime``).

    Returns
    -------
    (__getattr__, __dir__)
    """
    package = namespace["__name__"]
    submodules = tuple(submodules)

    def __getattr__(name):
        if name in names:
            return getattr(import_module(names[name], package), name)
        if name in submodules:
            return import_module(f".{name}", package)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__():
        return sorted({*namespace, *names, *submodules})

    return __getattr__, __dir__

"""The few compiled scipy.special functions the pipeline calls (the F and chi-square
tails and quantiles, the normal quantile, the inverse incomplete gamma), loaded
without the cost of importing the ``scipy.special`` package.

``import scipy.special`` costs a process about 0.15 s of CPU with scipy 1.17, a
quarter of ``zframe localize`` of the demo end to end (issue 21): its array-API layer
clones numpy with ``from numpy import *``, which imports numpy.f2py, numpy.testing and
unittest, and then wraps every function for other array libraries. The functions
themselves are numpy ufuncs compiled into one extension module,
``scipy.special._ufuncs`` (about 15 ms to import on its own). This module imports that
extension with a stand-in for its parent package, removed again at once, so the
objects exported here are the very ufuncs ``scipy.special`` exports: the values are
scipy's bit for bit, and a later ``import scipy.special`` in the same process reuses
the loaded extension (``scipy.special.fdtrc is zframe.scipy_ufuncs.fdtrc``; checked by
tests/test_footprint.py).

When ``scipy.special`` is already imported, or the stand-in does not work with the
installed scipy (a different private layout), ``scipy.special`` is imported the
ordinary way: slower, never different. Another thread that imports ``scipy.special``
while the extension loads waits for it (the stand-in is marked as initializing and
holds the module's import lock), then imports the real package.

>>> round(float(fdtrc(3, 20, 3.098)), 4)  # F(3, 20) 95 % point
0.05
"""

from __future__ import annotations

import importlib
import os
import sys
import threading
import types

__all__ = ["chdtrc", "chdtri", "fdtrc", "fdtri", "gammaincinv", "ndtri"]

_PACKAGE = "scipy.special"
_EXTENSION = "scipy.special._ufuncs"
_LOCK = threading.Lock()


def _ordinary():
    return importlib.import_module(_PACKAGE)


def _extension_alone():
    """``scipy.special._ufuncs`` imported under a stand-in parent package (removed again);
    None when it cannot be (the caller then imports scipy.special itself)."""
    import scipy

    from importlib import _bootstrap  # the module import lock a concurrent import waits on

    folder = os.path.join(os.path.dirname(scipy.__file__), "special")
    stub = types.ModuleType(_PACKAGE)
    stub.__path__ = [folder]
    stub.__package__ = _PACKAGE
    stub.__spec__ = importlib.machinery.ModuleSpec(_PACKAGE, None, is_package=True)
    stub.__spec__._initializing = True  # another thread's import waits for the lock below
    before = set(sys.modules)
    with _bootstrap._ModuleLockManager(_PACKAGE):
        if _PACKAGE in sys.modules:  # imported meanwhile
            return None
        sys.modules[_PACKAGE] = stub
        try:
            return importlib.import_module(_EXTENSION)
        except Exception:  # pragma: no cover - another scipy's layout: forget what was half loaded
            for name in set(sys.modules) - before:
                if name.startswith(_PACKAGE + "."):
                    del sys.modules[name]
            return None
        finally:
            if sys.modules.get(_PACKAGE) is stub:
                del sys.modules[_PACKAGE]


def _load():
    with _LOCK:
        if _PACKAGE in sys.modules:
            return sys.modules[_PACKAGE]
        if _EXTENSION in sys.modules:
            return sys.modules[_EXTENSION]
        try:
            found = _extension_alone()
        except Exception:  # pragma: no cover - no importlib._bootstrap lock manager in this Python
            found = None
        if found is None or not all(hasattr(found, name) for name in __all__):
            return _ordinary()
        return found


_ufuncs = _load()
chdtrc = _ufuncs.chdtrc  # chi-square upper tail (scipy.stats.chi2.sf)
chdtri = _ufuncs.chdtri  # its inverse (scipy.stats.chi2.isf)
fdtrc = _ufuncs.fdtrc  # F upper tail (scipy.stats.f.sf)
fdtri = _ufuncs.fdtri  # F quantile (scipy.stats.f.ppf)
gammaincinv = _ufuncs.gammaincinv  # inverse regularized lower incomplete gamma
ndtri = _ufuncs.ndtri  # standard normal quantile (scipy.stats.norm.ppf)
del _ufuncs

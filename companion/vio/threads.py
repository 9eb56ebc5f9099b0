"""Limit the BLAS thread pools of numpy's and scipy's bundled OpenBLAS at run time.

The estimator's dense algebra is small (a few hundred unknowns); a multi-threaded BLAS on a
shared onboard computer spends more time synchronising than computing. ``OMP_NUM_THREADS`` only
acts before numpy is imported, so this sets the pool through OpenBLAS's own entry point.
"""

from __future__ import annotations

import ctypes
import glob
import logging
import os


log = logging.getLogger(__name__)


def limit_blas_threads(n: int = 1) -> bool:
    """Set the OpenBLAS of numpy and of scipy (each wheel bundles its own) to ``n`` threads.

    Returns True when numpy's was found; a library that is not found is logged at debug level.
    """
    found = {}
    for pkg in ("numpy", "scipy"):
        try:
            mod = __import__(pkg)
        except ImportError:
            continue
        libdir = os.path.join(os.path.dirname(os.path.dirname(mod.__file__)), f"{pkg}.libs")
        found[pkg] = _set_in(libdir, n)
        if not found[pkg]:
            log.debug("no OpenBLAS thread control found in %s", libdir)
    return bool(found.get("numpy"))


def _set_in(libdir: str, n: int) -> bool:
    for path in sorted(glob.glob(os.path.join(libdir, "*openblas*.so*"))):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for sym in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                    "openblas_set_num_threads64_", "openblas_set_num_threads"):
            fn = getattr(lib, sym, None)
            if fn is not None:
                fn(ctypes.c_int(int(n)))
                return True
    return False

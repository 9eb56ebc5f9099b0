"""Limit the BLAS thread pool of numpy's bundled OpenBLAS at run time.

The estimator's dense algebra is small (a few hundred unknowns); a multi-threaded BLAS on a
shared onboard computer spends more time synchronising than computing. ``OMP_NUM_THREADS`` only
acts before numpy is imported, so this sets the pool through OpenBLAS's own entry point.
"""

from __future__ import annotations

import ctypes
import glob
import logging
import os

import numpy as np

log = logging.getLogger(__name__)


def limit_blas_threads(n: int = 1) -> bool:
    """Set numpy's OpenBLAS to ``n`` threads; False (and a debug log) where that library is not found."""
    libdir = os.path.join(os.path.dirname(os.path.dirname(np.__file__)), "numpy.libs")
    for path in sorted(glob.glob(os.path.join(libdir, "*openblas*.so*"))):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for sym in ("scipy_openblas_set_num_threads64_", "openblas_set_num_threads64_", "openblas_set_num_threads"):
            fn = getattr(lib, sym, None)
            if fn is not None:
                fn(ctypes.c_int(int(n)))
                return True
    log.debug("no OpenBLAS thread control found in %s", libdir)
    return False

"""Optional numba kernels, compiled on first use.

    @numba_kernel
    def _my_kernel(numba):
        @numba.njit(cache=True, nogil=True)
        def kernel(...): ...
        return kernel

    kernel = _my_kernel()  # the compiled kernel, or None where numba is not installed

Every compiled path has a numpy/torch twin that computes the same result, so a missing
numba only costs speed.
"""
from __future__ import annotations

import functools


def numba_kernel(build):
    """Turn ``build(numba) -> kernel`` into a cached ``get() -> kernel or None``."""
    cache: list = []

    @functools.wraps(build)
    def get():
        if not cache:
            try:
                import numba
            except ImportError:
                cache.append(None)
            else:
                cache.append(build(numba))
        return cache[0]

    return get

"""Process-wide settings that make CPU inference faster.

Each layer-1 feature map is 8-16 MB. glibc serves blocks that large with ``mmap`` and
returns them to the kernel on free, so every layer pays for fresh zeroed pages (about
10 ms per scan on the 2-core reference machine). ``keep_freed_memory`` asks glibc to serve
blocks up to 32 MB from its heap and to keep up to 256 MB of freed heap, so the same pages
are reused scan after scan; ``hregnet bench`` reports the peak RSS that results.

A fixed threshold also stops glibc's dynamic one, which otherwise rises after the first
large free and lets per-thread heaps hold freed point clouds: under a 3x overload the node's
RSS stays flat with this setting (``hregnet bench-node overload``).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc <malloc.h>
MMAP_THRESHOLD_BYTES = 32 * 1024 * 1024  # glibc's upper limit for this setting (64-bit)
TRIM_THRESHOLD_BYTES = 256 * 1024 * 1024
_DONE: list[bool] = []


def keep_freed_memory() -> bool:
    """Tune glibc's allocator as described above (once per process); False where not glibc."""
    if _DONE:
        return _DONE[0]
    ok = False
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            ok = bool(libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(
                libc.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
        except (OSError, AttributeError):
            ok = False
    _DONE.append(ok)
    return ok

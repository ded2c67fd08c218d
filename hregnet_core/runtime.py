"""Where and how the network runs: the device, native bf16, and process-wide settings that
make CPU inference faster.

Each layer-1 feature map is 8-16 MB. glibc serves blocks that large with ``mmap`` and
returns them to the kernel on free, so every layer pays for fresh zeroed pages.
``keep_freed_memory`` asks glibc to serve blocks up to 32 MB from its heap and to keep up to
256 MB of freed heap, so the same pages are reused scan after scan; ``hregnet bench`` reports
the peak RSS that results.

A fixed threshold also stops glibc's dynamic one, which otherwise rises after the first
large free and lets per-thread heaps hold freed point clouds: under a 3x overload the node's
RSS stays flat with this setting (``hregnet bench-node overload``).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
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


def resolve_device(device: str):
    """``auto`` -> CUDA when available else CPU; ``cuda`` without CUDA is an error.

    Returns a ``torch.device``; raises HRegNetError (one line) for an unusable choice.
    """
    import torch

    from hregnet_core.errors import HRegNetError

    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise HRegNetError(f"device '{device}' requested but CUDA is not available in this "
                           f"PyTorch ({torch.__version__}); use device 'cpu' or 'auto'")
    if device != "cpu" and not device.startswith("cuda"):
        raise HRegNetError(f"unknown device '{device}' (expected auto, cpu or cuda)")
    return torch.device(device)


def onednn_bf16() -> bool:
    """Whether oneDNN has bfloat16 kernels on this CPU at all (natively or emulated on
    AVX-512); without them its fused calls fail on bf16 input."""
    import torch

    check = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
    return bool(check is not None and torch.backends.mkldnn.is_available() and check())


def native_bf16(device) -> bool:
    """Whether bfloat16 matrix products run natively (faster than float32) on ``device``."""
    import torch

    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    # oneDNN also "supports" bf16 on plain AVX-512 by emulation, which is slower than float32:
    # ask for the instructions themselves.
    if not onednn_bf16():
        return False
    flags = cpu_flags() or set()
    return "amx_bf16" in flags or "avx512_bf16" in flags


def cpu_flags() -> set[str] | None:
    """The CPU's feature flags (``/proc/cpuinfo``'s, as lscpu lists them); None where
    unreadable (not Linux)."""
    import re

    try:
        with open("/proc/cpuinfo") as cpuinfo:
            found = re.search(r"^flags\s*:(.*)$", cpuinfo.read(), re.MULTILINE)
    except OSError:
        return None
    return set(found.group(1).split()) if found else set()


def rss_mb(pid: int | str = "self") -> float:
    """Resident memory of a process in MB (Linux /proc; 0 where unavailable)."""
    try:
        with open(f"/proc/{pid}/statm") as statm:
            return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    except (OSError, ValueError, IndexError):
        return 0.0

"""Every thread pool of a process, sized from one ``threads`` setting.

A registration uses four pools: PyTorch's intra-op and inter-op threads (the network),
small_gicp's OpenMP threads (GICP's preprocessing and alignment) and numba's (its kernels).
Left alone, each sizes itself to every core, so that on two cores the network's two threads,
GICP's two and the decoding thread compete: a thread of a parallel operation that the
kernel preempts stalls the whole operation, which is why the node ran 5-11 times slower
under load than alone. ``configure_threads`` sizes them all from one number, by default the
cores this process may run on (``os.sched_getaffinity``), not the machine's.

OpenMP threads that wait for work spin unless told otherwise; ``OMP_WAIT_POLICY=PASSIVE``
makes them sleep, so that a pool never burns a core that another needs. It is read when an
OpenMP runtime loads, hence set here, at import, for runtimes not loaded yet.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class ThreadSettings:
    """What ``configure_threads`` set: the size of each pool."""

    torch_intra_op: int
    torch_inter_op: int
    gicp: int
    numba: int | None  # None: numba is not installed


def resolve_threads(threads: int) -> int:
    """``threads`` (0: every available core) -> the number of threads to use."""
    if threads < 0:
        raise ValueError(f"threads must not be negative, got {threads}")
    return threads or available_cores()


def configure_threads(threads: int = 0) -> ThreadSettings:
    """Size PyTorch's, numba's pools (and report small_gicp's) from ``threads`` (0: every
    available core). PyTorch's inter-op pool is one thread (the network runs its operations
    in order); it can only be set before its first use, later calls leave it."""
    import torch

    count = resolve_threads(threads)
    torch.set_num_threads(count)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already started: it keeps its size
        pass
    numba_threads = None
    try:
        import numba
    except ImportError:
        pass
    else:
        numba_threads = min(count, numba.config.NUMBA_NUM_THREADS)
        numba.set_num_threads(numba_threads)
    return ThreadSettings(torch.get_num_threads(), torch.get_num_interop_threads(), count,
                          numba_threads)

"""Where the online odometry's network runs: in its own process (``NetworkProcess``), or
beside the front end (``LocalNetwork``: tests, a registrar built by hand).

Python runs one thread at a time. The network hands that lock back and forth thousands of
times a pair (each small operation between PyTorch kernels), and so does the front end
(numpy, small_gicp), so that in one process each waits for the other at every hand-over:
the README's online section gives the front end's cost both ways. A process of its own has
its own interpreter, and runs at a lower priority (``nice``). On a CPU it is also stopped
while the front end's GICP runs (``paused``): GICP's work is split across every core, and
waits for its slowest part, so that on two cores one part sharing a core with the network,
even a lower-priority one, nearly doubled the front end's time. Stopped for those 20-40 ms
a scan, the network leaves GICP every core, and runs beside the front end's other steps
(decoding, the voxel grid, publishing), which take one core (the README's online section
gives the figures). The retries' time budget counts the time it is stopped.

Both answer ``run(job, retry_budget_ms)`` with a ``NetworkAnswer``: the network's
registration of the job's scan into its target (None without a target) and the scan's
layer-1 keypoints with their sigmas ``[M, 4]``. The process keeps the feature pyramids of
the scans it has seen (the targets of later ones); the main process keeps GICP's inputs.
"""
from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import signal
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from hregnet_core.errors import HRegNetError

# The network process's priority below the front end's. On the jerky validation drive at 1x
# (AVX2, two loaded cores) nice 5 left the front end p95 173 ms, 10 138 ms and 19 117 ms, with
# coverage 0.25, 0.27 and 0.21: 10 keeps the front end ahead without starving the network
# behind a robot's other nice-0 work, which 19 would (docs/experiments, online records).
NETWORK_NICE = 10
START_TIMEOUT_S = 300.0


@dataclass
class NetworkAnswer:
    """The network's part of a job."""

    registration: object | None  # hregnet_core.registrar.Registration (network only), or None
    keypoints: np.ndarray | None  # [M, 4] layer-1 keypoints x y z sigma in the scan's frame


def keypoints_of(features) -> np.ndarray | None:
    """A scan's layer-1 keypoints and sigmas ``[M, 4]`` from its pyramid (None without)."""
    pyramid = getattr(features, "pyramid", None)
    if pyramid is None or "xyz_1" not in pyramid:
        return None
    xyz = pyramid["xyz_1"][0].float().cpu().numpy()
    sigma = pyramid["sigmas_1"][0].float().cpu().numpy()
    return np.c_[xyz, sigma]


class LocalNetwork:
    """The network on the caller's thread, with the front end's registrar."""

    def __init__(self, registrar):
        self.registrar = registrar

    def run(self, job, retry_budget_ms: float) -> NetworkAnswer:
        """Compute the job's pyramid and its registration (see the module)."""
        self.registrar.extract_pyramid(job.scan.features)
        if job.target is None:
            return NetworkAnswer(None, keypoints_of(job.scan.features))
        self.registrar.retry_budget_ms = retry_budget_ms
        registration = self.registrar.network_registration(job.scan.features,
                                                           job.target.features)
        return NetworkAnswer(registration, keypoints_of(job.scan.features))

    def paused(self):
        """Nothing to stop: the network runs only when its thread calls it."""
        return contextlib.nullcontext()

    def close(self) -> None:
        """Nothing to stop."""


class NetworkProcess:
    """The network in a child process built from ``config`` (a RegistrarConfig).

    Starting it loads the weights and warms the network up there (seconds); a child that
    fails raises HRegNetError with its reason. ``kept`` pyramids stay in the child. The
    child is killed when the thread that started it ends (it may be stopped, see
    ``paused``, and could not notice).
    """

    def __init__(self, config, kept: int, nice: int = NETWORK_NICE):
        context = multiprocessing.get_context("spawn")  # no fork of a threaded process
        self._pause_lock = threading.Lock()
        self._pauses, self._closed, self.pauses_on_cpu = 0, False, False
        self._conn, child = context.Pipe()
        self._process = context.Process(target=_serve, args=(child, config, kept, nice),
                                        name="hregnet-network", daemon=True)
        self._process.start()
        child.close()
        if not self._conn.poll(START_TIMEOUT_S):
            self.close()
            raise HRegNetError(f"the network process did not start in {START_TIMEOUT_S:.0f} s")
        kind, value = self._receive()
        if kind == "error":
            self.close()
            raise HRegNetError(f"the network process failed to start: {value}")
        self.warm_up_s, device = value
        self.pauses_on_cpu = device == "cpu"  # a GPU's network does not take the cores

    @contextlib.contextmanager
    def paused(self):
        """Stop the child while the block runs (a scan of the front end), where the network
        runs on the CPU; it goes on from where it was afterwards. Blocks may nest and may
        run on several threads: the child runs again when the last one ends."""
        self._pause(+1)
        try:
            yield
        finally:
            self._pause(-1)

    def _pause(self, change: int) -> None:
        with self._pause_lock:
            self._pauses += change
            if self._pauses == (1 if change > 0 else 0):
                self._signal(signal.SIGSTOP if change > 0 else signal.SIGCONT)

    def _signal(self, signum: int) -> None:
        """``signum`` to a child that pauses and has not been reaped (exitcode None), so
        that its pid is still its own (under ``_pause_lock``)."""
        if self.pauses_on_cpu and not self._closed and self._process.exitcode is None:
            os.kill(self._process.pid, signum)

    def run(self, job, retry_budget_ms: float) -> NetworkAnswer:
        """Send the job's network input; wait for the answer (the GIL is free meanwhile)."""
        features = job.scan.features
        self._conn.send((job.generation, job.scan.index, features.points,
                         None if job.target is None else job.target.index, retry_budget_ms))
        kind, value = self._receive()
        if kind == "error":
            raise RuntimeError(value)
        return value

    def _receive(self):
        try:
            return self._conn.recv()
        except (EOFError, OSError):
            raise HRegNetError(f"the network process ended (exit code "
                               f"{self._process.exitcode})") from None

    def close(self) -> None:
        """Stop the child: ask, then wait a little, then end it."""
        with self._pause_lock:
            if self._pauses:
                self._signal(signal.SIGCONT)  # a stopped child cannot hear
            self._closed = True
        try:
            self._conn.send(None)
        except (OSError, ValueError):
            pass
        self._process.join(5.0)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(5.0)
        self._conn.close()


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with_parent() -> None:
    """Have the kernel kill this process when the parent's thread that started it ends (as
    a stopped child, it could not notice); nothing where prctl is missing (not Linux)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        return
    if os.getppid() == 1:  # the parent ended before the request
        os._exit(1)


def _serve(conn, config, kept: int, nice: int) -> None:
    """The child's loop: pyramids of the scans it is sent, registrations against them."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops it (a Ctrl-C reaches both)
    _die_with_parent()
    try:
        os.nice(nice)
        from hregnet_core.registrar import Registrar, ScanFeatures

        registrar = Registrar(config)
        registrar.use_detector_neighbours(config.online_detector_neighbours)
        conn.send(("ready", (registrar.warm_up(), registrar.device.type)))
    except Exception as exc:  # the parent raises it as one line
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    pyramids: OrderedDict[int, object] = OrderedDict()
    generation = None
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        if request is None:
            return
        try:
            job_generation, index, points, target_index, budget_ms = request
            if job_generation != generation:  # the odometry was reset: indices start again
                pyramids.clear()
                generation = job_generation
            features = ScanFeatures(None, len(points), 0.0, None, None, points)
            registrar.extract_pyramid(features)
            pyramids[index] = features
            while len(pyramids) > kept:
                pyramids.popitem(last=False)
            registration = None
            if target_index is not None:
                if target_index not in pyramids:
                    raise KeyError(f"scan {target_index} has no pyramid in the network process")
                registrar.retry_budget_ms = budget_ms
                registration = registrar.network_registration(features, pyramids[target_index])
            conn.send(("answer", NetworkAnswer(registration, keypoints_of(features))))
        except Exception as exc:
            conn.send(("error", f"{type(exc).__name__}: {exc}"))

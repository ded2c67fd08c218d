"""Where the online odometry's network runs: in its own process (``NetworkProcess``), or
beside the front end (``LocalNetwork``: tests, a registrar built by hand).

Python runs one thread at a time. The network hands that lock back and forth thousands of
times a pair (each small operation between PyTorch kernels), and so does the front end
(numpy, small_gicp), so that in one process each waits for the other at every hand-over:
the README's online section gives the front end's cost both ways. A process of its own has
its own interpreter; it also runs at a lower priority (``nice``), so that the front end
takes the cores whenever a scan arrives and the network has the rest.

Both answer ``run(job, retry_budget_ms)`` with a ``NetworkAnswer``: the network's
registration of the job's scan into its target (None without a target) and the scan's
layer-1 keypoints with their sigmas ``[M, 4]``. The process keeps the feature pyramids of
the scans it has seen (the targets of later ones); the main process keeps GICP's inputs.
"""
from __future__ import annotations

import multiprocessing
import os
import signal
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

    def close(self) -> None:
        """Nothing to stop."""


class NetworkProcess:
    """The network in a child process built from ``config`` (a RegistrarConfig).

    Starting it loads the weights and warms the network up there (seconds); a child that
    fails raises HRegNetError with its reason. ``kept`` pyramids stay in the child.
    """

    def __init__(self, config, kept: int, nice: int = NETWORK_NICE):
        context = multiprocessing.get_context("spawn")  # no fork of a threaded process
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
        self.warm_up_s = value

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
        try:
            self._conn.send(None)
        except (OSError, ValueError):
            pass
        self._process.join(5.0)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(5.0)
        self._conn.close()


def _serve(conn, config, kept: int, nice: int) -> None:
    """The child's loop: pyramids of the scans it is sent, registrations against them."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops it (a Ctrl-C reaches both)
    try:
        os.nice(nice)
        from hregnet_core.registrar import Registrar, ScanFeatures

        registrar = Registrar(config)
        registrar.use_detector_neighbours(config.online_detector_neighbours)
        conn.send(("ready", registrar.warm_up()))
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

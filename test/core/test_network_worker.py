"""The online schedule's network process: the same network as on the front end's thread,
except that its keypoint detectors group ``online_detector_neighbours`` of the paper's
neighbours (GICP refines its pose); stopped while the front end places a scan, and gone
with the thread that started it."""
from __future__ import annotations

import contextlib
import subprocess
import sys
import textwrap
import threading
import time
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from hregnet_core.config import RegistrarConfig
from hregnet_core.kitti import KittiSequence
from hregnet_core.network import LAYERS
from hregnet_core.network_worker import NetworkProcess
from hregnet_core.online import OnlineOdometry
from hregnet_core.registrar import Registrar
from hregnet_core.simulator import ScannerConfig, simulate_drive

FRAMES, GAP = 4, 2


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    root = tmp_path_factory.mktemp("drive")
    simulate_drive(root, "00", frames=FRAMES, seed=11, progress=False,
                   scanner=ScannerConfig(azimuth_steps=900))
    seq = KittiSequence(root, "00")
    return [seq.scan(i) for i in range(FRAMES)], seq.times[:FRAMES]


@pytest.fixture(scope="module")
def config(shipped_weights):
    return RegistrarConfig(weights=str(shipped_weights), num_points=4096, threads=1,
                           precision="float32")


def _keypoints(config, drive, network=None, share: float = 1.0):
    """Each network run's layer-1 keypoints over the drive (front end on this thread; the
    network too, with ``share`` of the detectors' neighbours, unless ``network``)."""
    registrar = Registrar(config)
    registrar.use_detector_neighbours(share)
    odometry = OnlineOdometry(registrar, GAP, network=network)
    runs = []
    for scan, stamp in zip(*drive):
        odometry.process(scan, float(stamp))
        runs.append(odometry.run_pending().keypoints)
    return runs


def test_the_detectors_group_the_share_of_the_papers_neighbours_asked_for(config):
    registrar = Registrar(config)
    detectors = [getattr(registrar.model.feature_extraction, f"detector_{layer}")
                 for layer in LAYERS]
    assert [d.k for d in detectors] == [k for _, k, *_ in LAYERS.values()]  # the paper's
    registrar.use_detector_neighbours(0.5)
    assert [d.k for d in detectors] == [32, 16, 8]
    registrar.use_detector_neighbours(1.0)
    assert [d.k for d in detectors] == [64, 32, 16]


def _state(pid: int) -> str:
    """A process's state letter (T: stopped; "" once gone)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return ""


def _comes_to(pid: int, states: tuple[str, ...], timeout_s: float = 10.0) -> bool:
    """Whether the process reaches one of ``states`` within ``timeout_s`` (a signal takes
    effect when the kernel next runs it, not when it is sent)."""
    deadline = time.monotonic() + timeout_s
    while _state(pid) not in states:
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_the_process_waits_while_paused_and_runs_the_threads_network_with_the_online_share(
        config, drive):
    process = NetworkProcess(replace(config, online_detector_neighbours=0.5), kept=FRAMES)
    pid = process._process.pid
    try:
        # paused, a job waits for an answer; it comes when the last (nested) block ends
        registrar = Registrar(config)
        with pytest.raises(LookupError, match="entered"):  # the front end's GICP pauses it

            @contextlib.contextmanager
            def entered():
                raise LookupError("entered")
                yield

            registrar.extract_front(drive[0][0], exclusive=entered)
        points = registrar.extract_front(drive[0][0]).points
        job = SimpleNamespace(generation=-1, target=None,
                              scan=SimpleNamespace(index=0, features=SimpleNamespace(
                                  points=points)))
        answers = []
        worker = threading.Thread(target=lambda: answers.append(process.run(job, 0.0)))
        with process.paused():
            assert _comes_to(pid, ("T",))
            with process.paused():
                worker.start()
            worker.join(2.0)
            assert not answers and _state(pid) == "T"
        worker.join(60.0)
        assert answers and answers[0].keypoints is not None and _state(pid) in ("R", "S")
        remote = _keypoints(config, drive, process)
    finally:
        with process.paused():  # the request to end reaches a stopped child
            process.close()
    assert process._process.exitcode == 0
    for share, same in ((0.5, True), (1.0, False)):  # the process's, not the paper's
        local = _keypoints(config, drive, share=share)
        assert all(k is not None for k in local)
        matches = [np.allclose(a, b, atol=1e-4) for a, b in zip(local, remote)]
        assert all(matches) if same else not any(matches), (share, matches)


def test_the_share_must_lie_in_zero_to_one():
    for share in (0.0, 1.5):
        with pytest.raises(ValueError, match="online_detector_neighbours"):
            RegistrarConfig(online_detector_neighbours=share).validate()


ORPHAN = textwrap.dedent("""
    import os, sys
    from hregnet_core.config import RegistrarConfig
    from hregnet_core.network_worker import NetworkProcess
    process = NetworkProcess(RegistrarConfig(weights=sys.argv[1], num_points=1024, threads=1),
                             kept=2)
    process.paused().__enter__()
    print(process._process.pid, flush=True)
    os._exit(0)  # no close: as when the node is killed while the network is stopped
""")


def test_a_stopped_network_process_ends_with_the_process_that_started_it(shipped_weights):
    out = subprocess.run([sys.executable, "-c", ORPHAN, str(shipped_weights)], check=True,
                         capture_output=True, text=True, timeout=300).stdout
    pid = int(out.split()[-1])
    assert _comes_to(pid, ("", "Z"), 30.0), f"the stopped child {pid} outlived its parent"

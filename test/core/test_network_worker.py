"""The online schedule's network process: the same network as on the front end's thread,
except that its keypoint detectors group ``online_detector_neighbours`` of the paper's
neighbours (GICP refines its pose)."""
from __future__ import annotations

from dataclasses import replace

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


def test_the_process_runs_the_threads_network_with_the_online_share(config, drive):
    process = NetworkProcess(replace(config, online_detector_neighbours=0.5), kept=FRAMES)
    try:
        remote = _keypoints(config, drive, process)
    finally:
        process.close()
    for share, same in ((0.5, True), (1.0, False)):  # the process's, not the paper's
        local = _keypoints(config, drive, share=share)
        assert all(k is not None for k in local)
        matches = [np.allclose(a, b, atol=1e-4) for a, b in zip(local, remote)]
        assert all(matches) if same else not any(matches), (share, matches)


def test_the_share_must_lie_in_zero_to_one():
    for share in (0.0, 1.5):
        with pytest.raises(ValueError, match="online_detector_neighbours"):
            RegistrarConfig(online_detector_neighbours=share).validate()

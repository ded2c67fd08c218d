"""``hregnet register``: the source-into-target transform from every input format, as JSON or
text, and clear errors without tracebacks."""
import json
import subprocess
import sys

import numpy as np
import pytest

from hregnet_core.metrics import rte_rre
from hregnet_core.pointio import read_points, write_points
from hregnet_core.preprocess import preprocess_scan


def hregnet(*args):
    return subprocess.run([sys.executable, "-m", "hregnet_core.cli", *args],
                          capture_output=True, text=True, timeout=300)


def text_transform(stdout: str) -> np.ndarray:
    """The 4x4 matrix of the plain-text output (after its one '#' line)."""
    body = [line for line in stdout.splitlines() if not line.startswith("#")]
    return np.array(" ".join(body).replace("[", " ").replace("]", " ").split(), float).reshape(4, 4)


def assert_registers(transform: np.ndarray, expected: np.ndarray) -> None:
    """The paper's success criterion (RTE < 2 m, RRE < 5 deg). The motions here are larger,
    so the identity and the inverse (target into source) fail it."""
    rte_m, rre_deg = rte_rre(transform, expected)
    assert rte_m < 2.0 and rre_deg < 5.0, (rte_m, rre_deg)


@pytest.fixture(scope="module")
def moved_pair(tmp_path_factory, real_pair_moved):
    """The real pair, its target moved by 30 deg, 8 m, as files: (source, target, T)."""
    folder = tmp_path_factory.mktemp("pair")
    source, target, expected = real_pair_moved
    return (write_points(folder / "source.npy", source),
            write_points(folder / "target.pcd", target), expected)


@pytest.mark.parametrize("ext", ["bin", "npy", "pcd", "ply"])
def test_point_formats_round_trip(tmp_path, ext):
    pts = np.random.default_rng(0).normal(size=(500, 4)).astype(np.float32)
    for binary in (True, False):
        path = write_points(tmp_path / f"scan.{ext}", pts, binary=binary)
        np.testing.assert_allclose(read_points(path), pts, atol=1e-5)


def test_register_prints_the_source_into_target_transform(moved_pair, shipped_weights,
                                                        hregnet_cli):
    source, target, expected = moved_pair
    result = hregnet("register", str(source), str(target), "--json")  # the console script
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    transform = np.array(out["transform"])
    assert_registers(transform, expected)
    assert out["weights"] == str(shipped_weights)
    text = hregnet_cli("register", source, target)
    assert text.returncode == 0, text.stderr
    np.testing.assert_allclose(text_transform(text.stdout), transform, atol=1e-5)


def test_register_without_preprocessing_takes_the_files_as_the_network_input(
        tmp_path, real_pair_moved, real_pair_motion, shipped_weights, hregnet_cli):
    # exactly --num-points points, as the network takes them; the target a rigid copy (every
    # format's reader: test_point_formats_round_trip)
    source = preprocess_scan(real_pair_moved[0], 16384, 0.3, 0.0, 120.0, 1024, seed=0)
    motion = real_pair_motion
    target = source @ motion[:3, :3].T + motion[:3, 3]
    result = hregnet_cli("register", write_points(tmp_path / "source.ply", source),
                         write_points(tmp_path / "target.pcd", target), "--no-preprocess",
                         "--json")
    assert result.returncode == 0, result.stderr
    assert_registers(np.array(json.loads(result.stdout)["transform"]), motion)


@pytest.mark.parametrize("case", ["missing", "not_a_checkpoint", "truncated", "wrong_keys"])
def test_register_bad_checkpoint_is_one_line_and_nonzero(tmp_path, fixture_checkpoint, case,
                                                         hregnet_cli):
    import torch

    write_points(tmp_path / "a.npy", np.random.default_rng(2).uniform(-30, 30, (5000, 3)))
    weights = tmp_path / f"{case}.pth"
    if case == "not_a_checkpoint":
        weights.write_text("hello, I am a text file")
    elif case == "truncated":
        weights.write_bytes(fixture_checkpoint.read_bytes()[:4096])
    elif case == "wrong_keys":
        torch.save({"some.other.weight": torch.zeros(2)}, weights)
    scan = str(tmp_path / "a.npy")
    result = hregnet_cli("register", scan, scan, "--weights", weights)
    assert result.returncode != 0
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and weights.name in lines[0]


def test_register_too_few_points_and_bad_file_are_clear(tmp_path, fixture_checkpoint,
                                                        hregnet_cli):
    write_points(tmp_path / "tiny.npy", np.zeros((10, 3)))
    result = hregnet_cli("register", tmp_path / "tiny.npy", tmp_path / "tiny.npy",
                         "--weights", fixture_checkpoint)
    assert result.returncode != 0 and "too few points" in result.stderr
    assert "Traceback" not in result.stderr
    (tmp_path / "odd.bin").write_bytes(b"123")
    result = hregnet_cli("register", tmp_path / "odd.bin", tmp_path / "tiny.npy",
                         "--weights", fixture_checkpoint)
    assert result.returncode != 0 and "odd.bin" in result.stderr
    assert "Traceback" not in result.stderr

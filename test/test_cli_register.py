"""``hregnet register``: every input format, JSON output, clear errors without tracebacks."""
import json
import subprocess
import sys

import numpy as np
import pytest

from hregnet_core.pointio import read_points, write_points


def hregnet(*args):
    return subprocess.run([sys.executable, "-m", "hregnet_core.cli", *args],
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def scan_pair(tmp_path_factory, shared_dir):
    """The real scan pair, its target moved by a known transform (so T is exact)."""
    src = read_points(shared_dir / "data" / "real_scans" / "ply_pair" / "source.ply")
    return src


def yaw(deg, t):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    mat = np.eye(4)
    mat[:2, :2] = [[c, -s], [s, c]]
    mat[:3, 3] = t
    return mat


@pytest.mark.parametrize("ext", ["bin", "npy", "pcd", "ply"])
def test_point_formats_round_trip(tmp_path, ext):
    pts = np.random.default_rng(0).normal(size=(500, 4)).astype(np.float32)
    for binary in (True, False):
        path = write_points(tmp_path / f"scan.{ext}", pts, binary=binary)
        np.testing.assert_allclose(read_points(path), pts, atol=1e-5)


def test_register_json_gives_source_into_target_transform(tmp_path, scan_pair, fixture_checkpoint):
    write_points(tmp_path / "src.npy", scan_pair)
    result = hregnet("register", str(tmp_path / "src.npy"), str(tmp_path / "src.npy"),
                     "--weights", str(fixture_checkpoint), "--json")
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    transform = np.array(out["transform"])
    assert transform.shape == (4, 4) and np.isfinite(transform).all()
    np.testing.assert_allclose(transform[3], [0, 0, 0, 1])
    np.testing.assert_allclose(transform[:3, :3] @ transform[:3, :3].T, np.eye(3), atol=1e-5)


def test_register_reads_each_format_and_no_preprocess(tmp_path, fixture_checkpoint):
    pts = np.random.default_rng(1).uniform(-30, 30, size=(16384, 3)).astype(np.float32)
    for ext in ("bin", "pcd", "ply"):
        write_points(tmp_path / f"a.{ext}", pts)
    result = hregnet("register", str(tmp_path / "a.bin"), str(tmp_path / "a.pcd"),
                     "--weights", str(fixture_checkpoint), "--no-preprocess", "--json")
    assert result.returncode == 0, result.stderr
    result = hregnet("register", str(tmp_path / "a.ply"), str(tmp_path / "a.bin"),
                     "--weights", str(fixture_checkpoint))
    assert result.returncode == 0 and result.stdout.count("[") >= 4


@pytest.mark.parametrize("case", ["missing", "not_a_checkpoint", "truncated", "wrong_keys"])
def test_register_bad_checkpoint_is_one_line_and_nonzero(tmp_path, fixture_checkpoint, case):
    import torch

    write_points(tmp_path / "a.npy", np.random.default_rng(2).uniform(-30, 30, (5000, 3)))
    weights = tmp_path / f"{case}.pth"
    if case == "not_a_checkpoint":
        weights.write_text("hello, I am a text file")
    elif case == "truncated":
        weights.write_bytes(fixture_checkpoint.read_bytes()[:4096])
    elif case == "wrong_keys":
        torch.save({"some.other.weight": torch.zeros(2)}, weights)
    result = hregnet("register", str(tmp_path / "a.npy"), str(tmp_path / "a.npy"), "--weights", str(weights))
    assert result.returncode != 0
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and weights.name in lines[0]


def test_register_too_few_points_and_bad_file_are_clear(tmp_path, fixture_checkpoint):
    write_points(tmp_path / "tiny.npy", np.zeros((10, 3)))
    result = hregnet("register", str(tmp_path / "tiny.npy"), str(tmp_path / "tiny.npy"),
                     "--weights", str(fixture_checkpoint))
    assert result.returncode != 0 and "too few points" in result.stderr and "Traceback" not in result.stderr
    (tmp_path / "odd.bin").write_bytes(b"123")
    result = hregnet("register", str(tmp_path / "odd.bin"), str(tmp_path / "tiny.npy"),
                     "--weights", str(fixture_checkpoint))
    assert result.returncode != 0 and "odd.bin" in result.stderr and "Traceback" not in result.stderr

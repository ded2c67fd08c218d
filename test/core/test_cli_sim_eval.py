"""``hregnet simulate``, ``hregnet evaluate`` and ``hregnet benchmark`` from the command line."""
from __future__ import annotations

import json

import numpy as np
import pytest

from hregnet_core import kitti
from hregnet_core.cli import main
from hregnet_core.metrics import rte_rre
from hregnet_core.registrar import Registrar


def straight_drive(frames: int, step_m: float) -> np.ndarray:
    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, 2, 3] = np.arange(frames) * step_m  # camera frame: z forward
    return poses


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti")
    assert main(["simulate", str(root), "--sequence", "05", "--frames", "12", "--seed", "2",
                 "--azimuth-steps", "700"]) == 0
    return root


def test_simulate_writes_a_sequence_and_reports_speed_and_memory(sim_root, capsys):
    assert len(kitti.KittiSequence(sim_root, "05")) == 12
    assert len(kitti.read_poses_kitti(sim_root / "poses" / "05.txt")) == 12
    assert main(["simulate", str(sim_root), "--sequence", "06", "--frames", "2",
                 "--scene", "tunnel", "--azimuth-steps", "200"]) == 0
    out = capsys.readouterr().out
    assert "scans/s" in out and "peak RSS" in out


def test_evaluate_prints_json_with_drift_ate_rpe_and_writes_a_plot(tmp_path, capsys):
    gt = straight_drive(300, 1.0)
    est = gt.copy()
    est[:, :3, 3] *= 1.01
    kitti.save_poses_kitti(tmp_path / "gt.txt", gt)
    kitti.save_poses_kitti(tmp_path / "est.txt", est)
    plot = tmp_path / "traj.png"
    assert main(["evaluate", str(tmp_path / "gt.txt"), str(tmp_path / "est.txt"), "--json",
                 "--plot", str(plot)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["t_err_pct"] == pytest.approx(1.0, abs=0.02)
    assert report["r_err_deg_per_100m"] == pytest.approx(0.0, abs=1e-6)
    assert report["ate_m"] > 0.1 and report["rpe_trans_rmse_m"] == pytest.approx(0.1, rel=1e-3)
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_evaluate_matches_tum_files_by_timestamp_and_reports_null_drift_under_100_m(tmp_path,
                                                                                    capsys):
    gt = straight_drive(50, 1.0)
    times = np.arange(50) * 0.1
    kitti.save_poses_tum(tmp_path / "gt.tum", gt, times)
    kitti.save_poses_tum(tmp_path / "est.tum", gt[::2], times[::2] + 0.003)  # every other scan
    assert main(["evaluate", str(tmp_path / "gt.tum"), str(tmp_path / "est.tum"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["frames"] == 25
    assert report["t_err_pct"] is None and report["r_err_deg_per_100m"] is None
    assert report["ate_m"] == pytest.approx(0.0, abs=1e-5)


def test_evaluate_names_a_missing_file_in_one_line(tmp_path, capsys):
    kitti.save_poses_kitti(tmp_path / "gt.txt", straight_drive(5, 1.0))
    assert main(["evaluate", str(tmp_path / "gt.txt"), str(tmp_path / "nope.txt")]) == 2
    err = capsys.readouterr().err.strip()
    assert "nope.txt" in err and len(err.splitlines()) == 1


def test_benchmark_reports_the_errors_of_each_gap_pair(sim_root, shipped_weights, tmp_path,
                                                       capsys):
    plot = tmp_path / "recall.png"
    assert main(["benchmark", str(sim_root), "--sequences", "05", "--gap", "10", "--limit", "2",
                 "--json", "--plot", str(plot)]) == 0
    report = json.loads(capsys.readouterr().out)
    # The same two pairs registered one by one: scan i into scan i + 10, against the motion
    # between their poses, and the paper's success criterion (RTE < 2 m, RRE < 5 deg). The
    # benchmark is the paper's protocol: the network alone, unrefined, by default.
    assert report["refinement"] == "none"
    sequence, registrar = kitti.KittiSequence(sim_root, "05"), Registrar(refinement="none")
    rte_m, rre_deg = np.array([rte_rre(
        registrar.register(sequence.scan(i), sequence.scan(i + 10)).transform,
        np.linalg.inv(sequence.poses_lidar[i + 10]) @ sequence.poses_lidar[i]) for i in (0, 1)]).T
    overall = report["overall"]
    assert overall["pairs"] == 2 and report["sequences"]["05"]["pairs"] == 2
    assert overall["recall"] == np.mean((rte_m < 2.0) & (rre_deg < 5.0))
    assert overall["rte_median_all_m"] == pytest.approx(np.median(rte_m), abs=1e-6)
    assert overall["rre_median_all_deg"] == pytest.approx(np.median(rre_deg), abs=1e-4)
    assert plot.read_bytes()[:4] == b"\x89PNG"


def test_benchmark_names_a_sequence_without_poses(sim_root, fixture_checkpoint, tmp_path, capsys):
    (tmp_path / "sequences").symlink_to(sim_root / "sequences")
    assert main(["benchmark", str(tmp_path), "--sequences", "05",
                 "--weights", str(fixture_checkpoint)]) == 2
    assert "05.txt" in capsys.readouterr().err


def test_benchmark_breaks_the_pairs_down_by_drive_gap_speed_and_turn(sim_root, shipped_weights,
                                                                    monkeypatch, capsys,
                                                                    tmp_path):
    extracted = []
    real_extract = Registrar.extract

    def counted(self, points):
        extracted.append(len(points))
        return real_extract(self, points)

    monkeypatch.setattr(Registrar, "extract", counted)
    plot = tmp_path / "breakdown.png"
    assert main(["benchmark", str(sim_root), "--sequences", "all", "--gaps", "2", "1",
                 "--limit", "2", "--json", "--plot-breakdown", str(plot)]) == 0
    report = json.loads(capsys.readouterr().out)
    names = sorted(p.name for p in (sim_root / "sequences").iterdir())
    assert report["gaps"] == [1, 2] and list(report["sequences"]) == names
    # each scan that some pair uses is extracted once, whichever gaps use it
    frames = {(name, k) for name in names for gap in (1, 2)
              for i, j, _ in kitti.gap_pairs(kitti.KittiSequence(sim_root, name).poses_lidar,
                                             gap)[:2] for k in (i, j)}
    assert len(extracted) == len(frames)
    assert list(report["by_gap"]) == ["1", "2"]
    assert report["by_gap"]["2"]["pairs"] == sum(
        len(kitti.gap_pairs(kitti.KittiSequence(sim_root, name).poses_lidar, 2)[:2])
        for name in names)
    assert sum(s["successful"] for s in report["by_gap"].values()) == \
        report["overall"]["successful"]
    sequence = kitti.KittiSequence(sim_root, "05")
    poses, times = sequence.poses_lidar, sequence.times
    speeds = [np.linalg.norm(poses[j][:3, 3] - poses[i][:3, 3]) / (times[j] - times[i])
              for i, j in ((0, 1), (1, 2), (0, 2), (1, 3))]
    classes = {f"{int(v // 5) * 5}-{int(v // 5) * 5 + 5}" for v in speeds}
    assert classes <= set(report["by_speed_m_s"])
    assert sum(s["pairs"] for s in report["by_speed_m_s"].values()) == report["overall"]["pairs"]
    assert sum(s["pairs"] for s in report["by_turn_deg"].values()) == report["overall"]["pairs"]
    for summary in [*report["sequences"].values(), report["overall"]]:
        layers = summary["layers"]
        assert layers["failed"] == summary["pairs"] - summary["successful"]
        assert layers["coarse_missed"] + layers["lost_by_fine"] == layers["failed"]
        assert layers["coarse_registered"] == (summary["successful"] - layers["recovered_by_fine"]
                                               + layers["lost_by_fine"])
    assert report["overall"]["layers"]["coarse_registered"] == sum(
        s["layers"]["coarse_registered"] for s in report["sequences"].values())
    import matplotlib.image

    height, width = matplotlib.image.imread(plot).shape[:2]
    assert width > 3 * height  # three panels side by side: gap, speed, turn


def test_benchmark_judges_the_coarse_layers_pose_of_each_pair_beside_the_final_one():
    from types import SimpleNamespace

    from hregnet_core.pair_protocol import register_sequence

    def moved(x_m, yaw_deg=0.0):
        pose = np.eye(4)
        c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
        pose[:2, :2] = [[c, -s], [s, c]]
        pose[0, 3] = x_m
        return pose

    truth = moved(8.0)
    # (final, coarse) per pair: both right; coarse 3 m off and the final right; coarse right
    # and the final 6 deg off
    answers = [(truth, truth), (moved(8.1), moved(11.0)), (moved(8.0, 6.0), moved(8.2))]
    pairs = [(k, k + 1, truth, 1, 8.0, 0.0) for k in range(len(answers))]

    class FakeRegistrar:
        calls = iter(answers)

        def extract(self, points):
            return SimpleNamespace(extract_ms=1.0)

        def register(self, source, target):
            final, coarse = next(self.calls)
            retried = final is answers[1][0]  # the second pair: run again, a moved pose kept
            return SimpleNamespace(transform=final, layers=[coarse, coarse, final],
                                   timings_ms={"match_ms": 2.0,
                                               **({"retry_ms": 3.0} if retried else {})},
                                   retries=2 if retried else 0,
                                   source_move="turn 20 deg" if retried else "")

    sequence = SimpleNamespace(name="00", scan=lambda index: np.zeros((5, 3)), scan_paths=[])
    errors = register_sequence(FakeRegistrar(), sequence, pairs, lambda items, **_: items)
    assert errors.rte == pytest.approx([0.0, 0.1, 0.0], abs=1e-9)
    assert errors.rre == pytest.approx([0.0, 0.0, 6.0], abs=1e-6)
    assert errors.coarse_rte == pytest.approx([0.0, 3.0, 0.2], abs=1e-9)
    assert errors.coarse_rre == pytest.approx([0.0, 0.0, 0.0], abs=1e-6)
    # a retried pair's time includes its retries, and the retries are counted
    assert len(errors.extract_ms) == 4 and errors.match_ms == [2.0, 5.0, 2.0]
    assert (errors.retried, errors.kept_moved) == (1, 1)


def test_benchmark_pairs_carry_the_angle_of_their_true_turn():
    from types import SimpleNamespace

    from hregnet_core.commands.benchmark import TURN_BIN_DEG, value_class
    from hregnet_core.pair_protocol import sequence_pairs

    # a drive that yaws 3.5 deg and moves 1 m per scan, at 10 scans per second
    yaw = np.radians(3.5) * np.arange(14)
    poses = np.tile(np.eye(4), (14, 1, 1))
    poses[:, 0, 0] = poses[:, 2, 2] = np.cos(yaw)
    poses[:, 0, 2], poses[:, 2, 0] = np.sin(yaw), -np.sin(yaw)
    poses[:, 2, 3] = np.arange(14)
    drive = SimpleNamespace(poses_lidar=poses, times_or_nominal=lambda: 0.1 * np.arange(14))
    pairs = sequence_pairs(drive, [2, 10], None)
    assert [round(p[5], 6) for p in pairs if p[3] == 10] == [35.0] * 4
    assert [round(p[5], 6) for p in pairs if p[3] == 2] == [7.0] * 12
    assert {value_class(p[5], TURN_BIN_DEG) for p in pairs} == {"0-10", "30-40"}
    assert value_class(9.99, 10.0) == "0-10" and value_class(10.0, 10.0) == "10-20"


def test_benchmark_prints_one_table_row_per_drive_and_per_gap(sim_root, shipped_weights, capsys):
    assert main(["benchmark", str(sim_root), "--sequences", "05", "--gaps", "1", "3",
                 "--limit", "1"]) == 0
    out = capsys.readouterr().out
    rows = [line.split("|")[1].strip() for line in out.splitlines()
            if line.startswith("| ") and "pairs" not in line]
    assert rows[:2] == ["05", "all"] and rows[2:4] == ["1", "3"]
    # the drive table says where its failures come from, and a line pools them
    drive_header = next(line for line in out.splitlines() if line.startswith("| drive"))
    assert drive_header.endswith("failed: coarse missed / fine lost |")
    assert "failed pairs: " in out and "the fine layers recovered" in out


def test_the_cards_held_out_summary_counts_every_gap_10_pair(sim_root, shipped_weights):
    from hregnet_core.training.card import held_out

    summary = held_out(Registrar(), str(sim_root), ["05"])
    assert summary["pairs"] == len(kitti.gap_pairs(kitti.KittiSequence(sim_root, "05").poses_lidar,
                                                   10))
    assert summary["successful"] <= summary["pairs"] and summary["ms_per_scan_streaming"] > 0

"""research/plane_sweep.py: layer 1 point-to-plane at several schedules of robust scales, and
with each scan's motion during its revolution at several priors."""
import json

from hregnet_core.solvers import SHIPPED, CandidateSolve
from research import plane_sweep as tool


def test_each_solve_registers_the_pairs_its_own_way_with_its_own_settings(
        tmp_path, capsys):
    from hregnet_core.simulator import ScannerConfig, simulate_drive

    simulate_drive(tmp_path, "00", frames=11, seed=5, progress=False,
                   scanner=ScannerConfig(azimuth_steps=900, motion_distortion=True))
    assert tool.main([str(tmp_path), "--every", "1", "--schedules", "1,1,1", "40,20,10",
                      "--sweep-priors", "0.05,0.05,1,10,10,10", "--point-weights", "0", "0.5",
                      "--json"]) == 0
    report = json.loads(capsys.readouterr().out)["pairs"]
    assert list(report) == ["point", "1,1,1", "40,20,10", "deskew 0.05,0.05,1,10,10,10",
                            "point share 0", "point share 0.5"]
    assert all(r["pairs"] == 1 for r in report.values())
    # six solves of one pair: point-to-point, two rigid plane schedules, one with the
    # revolutions' motions and that one with two point-to-point shares give six poses
    medians = {name: (r.get("rte_median_m"), r.get("rre_median_deg"))
               for name, r in report.items()}
    assert len(set(medians.values())) == 6
    # one drive, without the recipe's drive.json: no split by distortion or beams
    assert all(r["drives_on_target"]["drives"] == 1 and r["by_distortion"] == {}
               and r["by_beams"] == {} for r in report.values())
    # a solve is a variant of the shipped settings, and says how to register
    variant = tool.solve((3.0,), 0.3, (1.0,) * 6)
    assert (variant.plane_m, variant.solve_revolution) == (0.3, True)
    settings = variant.settings
    assert settings.plane_pass_scales == (3.0,) and settings.sweep_prior == (1.0,) * 6
    assert settings.plane_point_weight == SHIPPED.plane_point_weight
    variant = tool.solve(None, 0.3, point_weight=0.0, base=CandidateSolve(coarse_robust_m=6.0))
    assert (variant.plane_m, variant.solve_revolution, variant.coarse_robust_m) == (0.0, False,
                                                                                    6.0)
    settings = variant.settings
    assert (settings.plane_pass_scales, settings.sweep_prior) == (SHIPPED.plane_pass_scales,
                                                                  SHIPPED.sweep_prior)
    assert settings.plane_point_weight == 0.0 != SHIPPED.plane_point_weight


def test_layer_one_keypoints_are_the_shipped_count_unless_told(tmp_path, capsys):
    from hregnet_core.simulator import ScannerConfig, simulate_drive

    simulate_drive(tmp_path, "00", frames=11, seed=5, progress=False,
                   scanner=ScannerConfig(azimuth_steps=900))
    poses = {}
    for keypoints in ([], ["--layer1-keypoints", "1024"]):
        assert tool.main([str(tmp_path), "--every", "1", "--schedules", "4,2,1", *keypoints,
                          "--json"]) == 0
        report = json.loads(capsys.readouterr().out)
        poses[report["layer1_keypoints"]] = report["pairs"]["4,2,1"]["rre_median_deg"]
    assert set(poses) == {tool.SHIPPED_KEYPOINTS, 1024} and tool.SHIPPED_KEYPOINTS > 1024
    assert poses[1024] != poses[tool.SHIPPED_KEYPOINTS]


def test_a_drive_counts_on_target_by_its_registered_pairs_and_the_split_reads_drive_json(
        tmp_path):
    errors = [[0.1, 0.2], [0.12, 0.25], [5.0, 9.0], [0.3, 0.2], [0.2, 0.5]]
    drives = ["a", "a", "a", "b", "b"]  # a: a miss and two good pairs; b: both means over
    assert tool.drives_on_target(errors, drives) == {"drives": 2, "rte_on_target": 1,
                                                     "rre_on_target": 1}
    folder = tmp_path / "sequences" / "x"
    folder.mkdir(parents=True)
    assert tool.distortion(tool.randomisation_of(str(tmp_path), "x")) == ""
    assert tool.randomisation_of(str(tmp_path), "x") == {}
    (folder / "drive.json").write_text(json.dumps({"randomisation": {"motion_distortion": 1,
                                                                     "beams": 32}}))
    assert tool.distortion(tool.randomisation_of(str(tmp_path), "x")) == "distorted"
    assert tool.randomisation_of(str(tmp_path), "x")["beams"] == 32


def test_the_distortion_cell_gives_distorted_drives_first_as_its_header_says():
    by_distortion = {"compensated": {"rte_mean_m": 0.07, "rre_mean_deg": 0.25},
                     "distorted": {"rte_mean_m": 0.15, "rre_mean_deg": 0.41}}
    assert tool.distortion_cell(by_distortion) == "0.150, 0.410 / 0.070, 0.250"
    assert tool.distortion_cell({}) == "-"
    by_beams = {"32": {"rre_mean_deg": 0.2}, "128": {"rre_mean_deg": 0.07}}
    assert tool.beams_cell(by_beams) == "32: 0.200 / 128: 0.070"
    assert tool.beams_cell({}) == "-"

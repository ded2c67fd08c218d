"""tools/plane_sweep.py: layer 1 point-to-plane at several schedules of robust scales."""
import importlib.util
import json
from pathlib import Path

from hregnet_core import network

_spec = importlib.util.spec_from_file_location(
    "plane_sweep", Path(__file__).parents[2] / "tools" / "plane_sweep.py")
tool = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(tool)


def test_each_schedule_registers_the_pairs_with_its_own_scales_and_the_setting_is_restored(
        tmp_path, capsys):
    from hregnet_core.simulator import ScannerConfig, simulate_drive

    simulate_drive(tmp_path, "00", frames=11, seed=5, progress=False,
                   scanner=ScannerConfig(azimuth_steps=900))
    shipped = network.PLANE_PASS_SCALES
    assert tool.main([str(tmp_path), "--every", "1", "--schedules", "1,1,1", "40,20,10",
                      "--json"]) == 0
    report = json.loads(capsys.readouterr().out)["pairs"]
    assert list(report) == ["point", "1,1,1", "40,20,10"]
    assert all(r["pairs"] == 1 for r in report.values())
    # three solves of one pair: point-to-point and two plane schedules give three poses
    medians = {name: (r.get("rte_median_m"), r.get("rre_median_deg"))
               for name, r in report.items()}
    assert len(set(medians.values())) == 3
    assert network.PLANE_PASS_SCALES == shipped
    # the context sets the scales only within it, and says which plane_m to register with
    with tool.scales_set((3.0,), 0.3) as scale_m:
        assert network.PLANE_PASS_SCALES == (3.0,) and scale_m == 0.3
    with tool.scales_set(None, 0.3) as scale_m:
        assert network.PLANE_PASS_SCALES == shipped and scale_m == 0.0
    assert network.PLANE_PASS_SCALES == shipped

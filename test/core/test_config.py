"""``RegistrarConfig``: one declaration of each setting, its options, its checks and the
values that run on each refinement."""
from __future__ import annotations

import argparse
import math
from dataclasses import fields, replace

import pytest

from hregnet_core.config import (
    INFERENCE,
    PAPER_KEYPOINTS,
    PAPER_SOLVE,
    NetworkAlone,
    RegistrarConfig,
    add_arguments,
    from_arguments,
)


def parsed(*argv: str, names=None) -> RegistrarConfig:
    parser = argparse.ArgumentParser()
    add_arguments(parser, RegistrarConfig, names)
    return from_arguments(RegistrarConfig, parser.parse_args(list(argv)))


def test_the_options_are_the_fields_with_their_defaults():
    assert parsed() == RegistrarConfig()
    assert parsed(names=list(INFERENCE)) == RegistrarConfig()


def test_the_network_alone_group_has_options_of_its_own_name():
    config = parsed("--network-alone-plane-m", "0", "--network-alone-coarse-hypotheses", "5",
                    "--network-alone-layer1-keypoints", "1024",
                    "--no-network-alone-solve-revolution", "--refinement", "none")
    assert config.network_alone == NetworkAlone(coarse_hypotheses=5, plane_m=0.0,
                                                solve_revolution=False, layer1_keypoints=1024)
    # a command that does not expose the group keeps its defaults
    assert parsed("--voxel-size", "0.5", names=["voxel_size"]).network_alone == NetworkAlone()


def test_angles_are_radians_in_the_config_and_its_options():
    assert not [f.name for f in fields(RegistrarConfig) if "deg" in f.name]
    assert RegistrarConfig().retry_turns == [math.radians(20.0), math.radians(-20.0)]
    assert RegistrarConfig().deskew_start == math.pi
    config = parsed("--retry-turns", "0.5", "-0.5", "--deskew-start", "0")
    assert (config.retry_turns, config.deskew_start) == ([0.5, -0.5], 0.0)


def test_the_network_alone_group_runs_only_with_refinement_none():
    moved = NetworkAlone(coarse_hypotheses=7, plane_m=0.5, solve_revolution=True,
                         layer1_keypoints=4096)
    for refinement in ("gicp", "paper"):
        running = RegistrarConfig(refinement=refinement, network_alone=moved).running()
        assert running.network_alone == PAPER_SOLVE, refinement
    assert RegistrarConfig(refinement="none", network_alone=moved).running().network_alone \
        == moved


def test_the_settings_that_do_not_act_run_as_the_paper_s():
    # the consensus start only starts a robust coarse solve; the layer-1 keypoints and the
    # revolution's solve serve the plane solve only
    plain = RegistrarConfig(refinement="none", coarse_robust_m=0.0,
                            network_alone=NetworkAlone(plane_m=0.0)).running()
    assert plain.network_alone == PAPER_SOLVE
    small = RegistrarConfig(refinement="none", num_points=1536).running()
    assert small.network_alone.layer1_keypoints == 1536  # no more than the network's input


def test_paper_is_the_paper_s_solves_and_no_retries_whatever_the_other_settings_say():
    running = RegistrarConfig(refinement="paper", coarse_robust_m=3.0, fine_robust_m=4.0,
                              retry_below_overlap=0.9).running()
    assert (running.coarse_robust_m, running.fine_robust_m, running.retry_below_overlap) \
        == (0.0, 0.0, 0.0)
    assert running.network_alone == PAPER_SOLVE
    assert PAPER_SOLVE.layer1_keypoints == PAPER_KEYPOINTS == 1024
    # the same as the seven settings that spell the paper's path out
    spelled_out = replace(RegistrarConfig(), refinement="none", coarse_robust_m=0.0,
                          fine_robust_m=0.0, retry_below_overlap=0.0,
                          network_alone=NetworkAlone(coarse_hypotheses=0, plane_m=0.0,
                                                     layer1_keypoints=1024)).running()
    assert replace(running, refinement="none") == spelled_out


def test_the_paper_s_keypoints_are_the_network_s():
    from hregnet_core.network import LAYERS

    assert PAPER_KEYPOINTS == LAYERS[1][0]


@pytest.mark.parametrize("bad, name", [
    (dict(voxel_size=-0.1), "voxel_size"), (dict(precision="half"), "precision"),
    (dict(min_range=5.0, max_range=2.0), "min_range"), (dict(num_points=512), "num_points"),
    (dict(retry_turns=[math.nan]), "retry_turns"), (dict(deskew_start=math.inf), "deskew_start"),
    (dict(retry_budget_ms=-1.0), "retry_budget_ms"), (dict(threads=-1), "threads"),
    (dict(online_detector_neighbours=0.0), "online_detector_neighbours"),
    (dict(network_alone=NetworkAlone(layer1_keypoints=512)), "network_alone.layer1_keypoints"),
    (dict(refinement="icp"), "refinement")])
def test_an_impossible_setting_is_one_line_that_names_it(bad, name):
    with pytest.raises(ValueError) as exc:
        RegistrarConfig(**bad).validate()
    assert name in str(exc.value) and "\n" not in str(exc.value)


def test_precision_names_both_mlps_dtypes():
    from hregnet_core.registrar import mlp_precisions

    cpu = "cpu"
    assert mlp_precisions("float32", cpu) == ("float32", "float32")
    assert mlp_precisions("bfloat16", cpu) == ("bfloat16", "bfloat16")
    assert mlp_precisions("bfloat16_matchers", cpu) == ("float32", "bfloat16")

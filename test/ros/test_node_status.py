"""The node's diagnostics count how each pose was made, which guess won, what was gated."""
from __future__ import annotations

import numpy as np
from conftest import require_modules

from hregnet_core.odometry import OdometryStep

require_modules("ros", "diagnostic_msgs")
from hregnet_ros.node.status import NodeStatus  # noqa: E402  (needs the ROS messages)


def step(index, source, candidates=None, gated=(), fallback=False):
    return OdometryStep(index, 0.1 * index, np.eye(4), max(index - 1, 0), 0.5, fallback,
                        "", source, None, 0.8, candidates or {}, gated)


def test_diagnostics_count_each_constraint_kind_winner_and_gate():
    status = NodeStatus("/robot/registration_node: odometry", "cpu", "w")
    steps = [step(0, "first"),
             step(1, "consecutive", {"consecutive": "network"}),
             step(2, "fused", {"consecutive": "prior", "frame_gap": "network"}),
             step(3, "fused", {"consecutive": "prior", "frame_gap": "prior"}),
             step(4, "consecutive", {"consecutive": "prior"}, gated=("frame_gap",)),
             step(5, "fallback", gated=("consecutive", "frame_gap"), fallback=True)]
    for s in steps:
        status.processed(s, registration_ms=1.0, latency_ms=2.0)
    values = {kv.key: kv.value for kv in status.diagnostics(None).status[0].values}
    assert {k: int(v) for k, v in values.items() if k.startswith(("published_", "won_",
                                                                  "gated_"))} == {
        "published_first": 1, "published_consecutive": 2, "published_fused": 2,
        "published_fallback": 1, "won_consecutive_network": 1, "won_consecutive_prior": 3,
        "won_frame_gap_network": 1, "won_frame_gap_prior": 1, "gated_frame_gap": 2,
        "gated_consecutive": 1}
    assert values["fallbacks"] == "1"

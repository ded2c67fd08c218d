"""One ``threads`` setting sizes every pool of a process: PyTorch's intra- and inter-op
threads, numba's and small_gicp's (through the Registrar's GICP settings); by default the
cores this process may run on, and idle OpenMP threads sleep instead of spinning.

Each case runs in a fresh interpreter: PyTorch's inter-op pool can only be sized before
its first use, and a pool sized by an earlier test would hide a setting that never
arrived."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

PROBE = """
import json, os, sys
import hregnet_core  # sets OMP_WAIT_POLICY before any OpenMP runtime loads
import numba, torch
from hregnet_core.config import RegistrarConfig
from hregnet_core.registrar import Registrar
registrar = Registrar(RegistrarConfig(threads=int(sys.argv[1])), weights=sys.argv[2])
print(json.dumps({"intra": torch.get_num_threads(), "inter": torch.get_num_interop_threads(),
                  "numba": numba.get_num_threads(), "gicp": registrar.gicp.threads,
                  "settings": list(registrar.threads.__dict__.values()),
                  "wait_policy": os.environ.get("OMP_WAIT_POLICY")}))
"""


def _pools(threads: int, weights, cpus: set[int] | None = None) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    preexec = (lambda: os.sched_setaffinity(0, cpus)) if cpus else None
    out = subprocess.run([sys.executable, "-c", PROBE, str(threads), str(weights)], env=env,
                         capture_output=True, text=True, check=True, preexec_fn=preexec,
                         timeout=120)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_one_setting_sizes_every_pool(shipped_weights):
    pools = _pools(1, shipped_weights)
    assert (pools["intra"], pools["inter"], pools["numba"], pools["gicp"]) == (1, 1, 1, 1)
    assert pools["settings"] == [1, 1, 1, 1]
    assert pools["wait_policy"] == "PASSIVE"


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two cores to restrict")
def test_by_default_the_pools_fit_the_cores_the_process_may_use(shipped_weights):
    one_core = {min(os.sched_getaffinity(0))}
    assert _pools(0, shipped_weights, cpus=one_core)["intra"] == 1
    everything = _pools(0, shipped_weights)
    cores = len(os.sched_getaffinity(0))
    assert (everything["intra"], everything["gicp"]) == (cores, cores)
    assert everything["inter"] == 1  # the network's operations run in order

"""A spinning LiDAR's own motion during one revolution (motion distortion).

A scan recorded while the sensor moves, as KITTI's and most drivers' are, holds each point
as seen from where the sensor was when that azimuth fired. The convention here is KITTI's
HDL-64E's (and the simulator's): a revolution starts and ends behind the sensor, turns
clockwise seen from above, and the scan's pose is the sensor's when the lasers face forward
(x), mid-revolution. A point at azimuth ``a`` was fired ``-a / 2 pi`` of a revolution from
then (``revolution_fraction``, in [-0.5, 0.5]). With the sensor's motion over a revolution as
a twist ``w`` (rotation vector, translation; in the sensor's frame), the point as seen from
the mid-revolution pose is ``Rot(f w_rot) p + f w_t`` (``deskew``), the inverse of the
simulator's ``scanner._seen_from_moved_sensor``.
"""
from __future__ import annotations

import math

import torch


def revolution_fraction(xyz: torch.Tensor) -> torch.Tensor:
    """The share of a revolution ``[...]`` between the firing of points ``[..., 3]`` and the
    scan's forward-facing moment: -0.5 behind at the start, 0 ahead, 0.5 behind at the end."""
    return -torch.atan2(xyz[..., 1], xyz[..., 0]) / (2 * math.pi)


def deskew(xyz: torch.Tensor, fraction: torch.Tensor, twist: torch.Tensor) -> torch.Tensor:
    """Points ``[B, N, 3]`` fired at ``fraction [B, N]`` of a revolution that moved the sensor
    by ``twist [B, 6]``, as seen from the mid-revolution pose (Rodrigues' formula)."""
    turn = fraction.unsqueeze(-1) * twist[:, None, :3]
    squared = (turn * turn).sum(dim=-1, keepdim=True)
    angle = squared.sqrt()
    small = angle < 1e-6
    safe = torch.where(small, torch.ones_like(angle), angle)
    sine = torch.where(small, 1 - squared / 6, torch.sin(safe) / safe)
    versine = torch.where(small, 0.5 - squared / 24, (1 - torch.cos(safe)) / safe ** 2)
    once = torch.cross(turn, xyz, dim=-1)
    twice = torch.cross(turn, once, dim=-1)
    return xyz + sine * once + versine * twice + fraction.unsqueeze(-1) * twist[:, None, 3:]

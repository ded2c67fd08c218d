"""Sensor trajectories at 10 Hz: procedural urban driving, straight drives, or a KITTI poses file.

All trajectories are LiDAR poses ``[F, 4, 4]`` in the frame of the first scan (so the first
pose is the identity), with timestamps ``[F]`` in seconds.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FRAME_PERIOD_S = 0.1
MAX_SPEED_MPS = 15.0
LATERAL_ACCEL_MPS2 = 2.5
ACCEL_MPS2, DECEL_MPS2 = 1.5, 2.5
STEP_M = 0.25


@dataclass(frozen=True)
class DrivingStyle:
    """How the procedural car drives; the defaults are the shipped town driving.

    ``lateral_accel_mps2`` bounds the speed in bends, so it sets the turn rate at speed.
    ``highway``: long straights and wide bends, no corner turns and no stops.
    """

    max_speed_mps: float = MAX_SPEED_MPS
    lateral_accel_mps2: float = LATERAL_ACCEL_MPS2
    highway: bool = False


def _road_layout(rng, length_m: float, scene: str, highway: bool = False) -> np.ndarray:
    """Curvature (1/m) every ``STEP_M`` along the road: straights, bends and corner turns."""
    if scene != "urban":
        return np.zeros(int(length_m / STEP_M) + 2)
    pieces = []
    total = 0.0
    while total < length_m:
        if highway:  # long straights, wide bends
            straight, angle = rng.uniform(150, 600), rng.uniform(0.05, 0.4) * rng.choice([-1, 1])
            radius = rng.uniform(300, 1000)
        else:
            straight = rng.uniform(30, 150)
            angle = rng.choice([np.pi / 2, rng.uniform(0.2, 0.8)]) * rng.choice([-1, 1])
            radius = rng.uniform(10, 20) if abs(angle) > 1 else rng.uniform(40, 120)
        pieces.append(np.zeros(int(straight / STEP_M)))
        pieces.append(np.full(int(abs(angle) * radius / STEP_M), np.sign(angle) / radius))
        total += straight + abs(angle) * radius
    return np.concatenate(pieces)


def _speed_profile(rng, curvature: np.ndarray, scene: str,
                   style: DrivingStyle = DrivingStyle()) -> tuple[np.ndarray, list[int]]:
    """Speed limit (m/s) at each road step, and the steps where the car stops."""
    n = len(curvature)
    top = style.max_speed_mps
    cruise = np.full(n, rng.uniform(11, top) if scene != "urban" else 0.0)
    stops = []
    if scene == "urban":
        step = 0
        slowest = 0.7 * top if style.highway else 7.0
        while step < n:  # each block has its own cruising speed
            block = int(rng.uniform(60, 200) / STEP_M)
            cruise[step:step + block] = rng.uniform(slowest, top)
            step += block
            if step < n and rng.random() < 0.35 and not style.highway:
                stops.append(step)
    with np.errstate(divide="ignore"):
        limit = np.minimum(cruise, np.sqrt(style.lateral_accel_mps2 / np.abs(curvature)))
    limit[stops] = 0.0
    limit[0] = min(limit[0], cruise[0] * 0.6)
    for i in range(1, n):  # acceleration limit, then braking limit
        limit[i] = min(limit[i], np.sqrt(limit[i - 1] ** 2 + 2 * ACCEL_MPS2 * STEP_M))
    for i in range(n - 2, -1, -1):
        limit[i] = min(limit[i], np.sqrt(limit[i + 1] ** 2 + 2 * DECEL_MPS2 * STEP_M))
    return limit, stops


def _drive(speed: np.ndarray, stops: list[int], frames: int, rng) -> np.ndarray:
    """Arc length (m) of the car at each frame, waiting 1-4 s at every stop."""
    positions = np.zeros(frames)
    s, wait, next_stop = 0.0, 0, iter(stops + [len(speed) + 1])
    stop = next(next_stop)
    for k in range(1, frames):
        if wait > 0:
            wait -= 1
            if wait == 0:
                s = stop * STEP_M + 0.1
                stop = next(next_stop)
        else:
            s_half = s + 0.5 * FRAME_PERIOD_S * np.interp(s / STEP_M, np.arange(len(speed)), speed)
            s += FRAME_PERIOD_S * max(np.interp(s_half / STEP_M, np.arange(len(speed)), speed), 0.0)
            if stop * STEP_M - s < 0.3:
                s, wait = stop * STEP_M, int(rng.uniform(10, 40))
        positions[k] = s
    return positions


def procedural_trajectory(frames: int, seed: int, scene: str = "urban",
                          mount_height_m: float = 1.73, style: DrivingStyle = DrivingStyle()
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Poses ``[F, 4, 4]`` and times ``[F]`` of a car driving a seeded road at 10 Hz."""
    rng = np.random.default_rng([seed, 7])
    length_m = frames * FRAME_PERIOD_S * style.max_speed_mps + 50.0
    curvature = _road_layout(rng, length_m, scene, style.highway)
    speed, stops = _speed_profile(rng, curvature, scene, style)
    heading_road = np.concatenate([[0.0], np.cumsum(curvature[:-1] * STEP_M)])
    xy_road = np.concatenate([[[0.0, 0.0]], np.cumsum(
        STEP_M * np.column_stack([np.cos(heading_road[:-1]), np.sin(heading_road[:-1])]), axis=0)])
    s = _drive(speed, stops, frames, rng)
    steps = np.arange(len(curvature)) * STEP_M
    heading = np.interp(s, steps, heading_road)
    x, y = np.interp(s, steps, xy_road[:, 0]), np.interp(s, steps, xy_road[:, 1])
    grade_m, wave_m, phase = 0.0, 1.0, 0.0
    if scene == "urban":
        grade_m, wave_m = rng.uniform(0.5, 2.0), rng.uniform(250, 500)
        phase = rng.uniform(0, 2 * np.pi)
    z = grade_m * np.sin(2 * np.pi * s / wave_m + phase)
    pitch = np.arctan(grade_m * 2 * np.pi / wave_m * np.cos(2 * np.pi * s / wave_m + phase))
    poses = np.tile(np.eye(4), (frames, 1, 1))
    ch, sh, cp, sp = np.cos(heading), np.sin(heading), np.cos(pitch), np.sin(pitch)
    poses[:, :3, :3] = np.stack([np.stack([ch * cp, -sh, -ch * sp], -1),  # Rz(heading) Ry(-pitch)
                                 np.stack([sh * cp, ch, -sh * sp], -1),
                                 np.stack([sp, np.zeros(frames), cp], -1)], axis=1)
    poses[:, :3, 3] = np.column_stack([x, y, z]) + poses[:, :3, 2] * mount_height_m
    return np.linalg.inv(poses[0]) @ poses, np.arange(frames) * FRAME_PERIOD_S


def add_yaw_shake(poses: np.ndarray, times_s: np.ndarray, amplitude_deg: float,
                  frequency_hz: float) -> np.ndarray:
    """Poses ``[F, 4, 4]`` with a yaw oscillation about each pose's own z axis added.

    ``amplitude_deg * sin(2 pi frequency_hz t)``: the sensor shakes as on a hand-held or
    legged platform while its path stays the same. The first pose stays the identity.
    """
    yaw = np.deg2rad(amplitude_deg) * np.sin(2 * np.pi * frequency_hz * np.asarray(times_s))
    shaken = np.array(poses, dtype=np.float64, copy=True)
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.tile(np.eye(3), (len(yaw), 1, 1))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1] = c, -s, s, c
    shaken[:, :3, :3] = shaken[:, :3, :3] @ rz
    return shaken

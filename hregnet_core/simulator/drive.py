"""A simulated drive: trajectory + world + scanner, in memory or written as a KITTI sequence."""
from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from hregnet_core import kitti
from hregnet_core.errors import DataError
from hregnet_core.pointio import write_points
from hregnet_core.simulator.scanner import Scanner, ScannerConfig
from hregnet_core.simulator.scenes import TownStyle, build_world
from hregnet_core.simulator.traffic import Traffic
from hregnet_core.simulator.trajectory import (
    FRAME_PERIOD_S,
    DrivingStyle,
    add_yaw_shake,
    procedural_trajectory,
)


def kitti_typical_calibration() -> tuple[dict[str, np.ndarray], np.ndarray]:
    """KITTI-like ``P0..P3`` (a 0.54 m stereo rig, f = 720 px) and ``Tr`` (velodyne -> camera 0).

    ``Tr`` turns x forward / y left / z up into KITTI's camera axes (x right, y down,
    z forward), with the velodyne 8 cm above and 27 cm behind camera 0.
    """
    tr = np.eye(4)
    tr[:3, :3] = [[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]
    tr[:3, 3] = [0.0, -0.08, -0.27]
    focal_px, cx, cy = 720.0, 610.0, 185.0
    projections = {}
    for name, baseline_m in (("P0", 0.0), ("P1", 0.54), ("P2", -0.06), ("P3", 0.47)):
        projections[name] = np.array([[focal_px, 0, cx, -focal_px * baseline_m],
                                      [0, focal_px, cy, 0], [0, 0, 1, 0]])
    return projections, tr


def _mount_tilt(roll_deg: float, pitch_deg: float) -> np.ndarray:
    """``[4, 4]`` rotation of the sensor against the car: roll about x, then pitch about y."""
    from scipy.spatial.transform import Rotation

    tilt = np.eye(4)
    tilt[:3, :3] = Rotation.from_euler("xy", [roll_deg, pitch_deg], degrees=True).as_matrix()
    return tilt


class Simulator:
    """A seeded drive: ``poses_lidar [F, 4, 4]`` (world = the first scan's LiDAR frame) and
    ``times [F]``.

    ``trajectory`` is ``None`` (procedural for ``scene``, driven as ``driving`` says) or LiDAR
    poses ``[F, 4, 4]``; ``scan(i)`` gives scan i as float32 ``[N, 4]`` in the sensor frame.
    ``shake`` = ``(amplitude_deg, frequency_hz)`` adds a yaw oscillation to the trajectory;
    ``town`` varies the urban town and ``traffic`` adds objects that move between scans (posed
    at each scan's time; ``poses_lidar`` stays the sensor's). A ``scanner.mount_tilt_deg``
    tilts the sensor on the car: the road is built under the car, the poses are the sensor's.
    """

    def __init__(self, seed: int = 0, scene: str = "urban", frames: int = 100,
                 trajectory: np.ndarray | None = None, scanner: ScannerConfig = ScannerConfig(),
                 shake: tuple[float, float] | None = None, driving: DrivingStyle = DrivingStyle(),
                 town: TownStyle = TownStyle(), traffic: Traffic = Traffic()):
        self.seed, self.scene = seed, scene
        self.scanner = Scanner(scanner)
        if trajectory is None:
            self.poses_lidar, self.times = procedural_trajectory(frames, seed, scene,
                                                                 scanner.mount_height_m, driving)
        else:
            if len(trajectory) < frames:
                raise ValueError(f"the trajectory has {len(trajectory)} poses, "
                                 f"{frames} frames asked")
            poses = np.asarray(trajectory[:frames], np.float64)
            self.poses_lidar = np.linalg.inv(poses[0]) @ poses
            self.times = np.arange(frames) * FRAME_PERIOD_S
        if shake is not None and shake[0] != 0.0:  # both kinds of trajectory
            self.poses_lidar = add_yaw_shake(self.poses_lidar, self.times, *shake)
        self.world = build_world(self.poses_lidar, seed, scene, scanner.mount_height_m,
                                 scanner.max_range_m, town, traffic)
        self._world_from_first = None  # the first scan's sensor frame in the world, if tilted
        if any(scanner.mount_tilt_deg):
            sensor = self.poses_lidar @ _mount_tilt(*scanner.mount_tilt_deg)
            self._world_from_first = sensor[0]
            self.poses_lidar = np.linalg.inv(sensor[0]) @ sensor

    def __len__(self) -> int:
        return len(self.poses_lidar)

    def scan(self, index: int) -> np.ndarray:
        """Scan ``index``: float32 ``[N, 4]`` (x, y, z, reflectance), deterministic per seed."""
        return self.timed_scan(index)[0]

    def timed_scan(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Scan ``index`` and each point's time ``[N]`` float32, s from the scan's stamp
        (``times[index]``, mid-revolution; one revolution a scan period). With
        ``motion_distortion`` each point was recorded at that time; without, all at once
        (zeros)."""
        rng = np.random.default_rng([self.seed, index, 1])
        motion = None
        after = min(index + 1, len(self) - 1)  # the last scan keeps the previous motion
        if self.scanner.config.motion_distortion and len(self) > 1:
            motion = np.linalg.inv(self.poses_lidar[after - 1]) @ self.poses_lidar[after]
        pose = self.poses_lidar[index]
        if self._world_from_first is not None:
            pose = self._world_from_first @ pose
        points, fraction = self.scanner.timed_scan(self.world.at(self.times[index]), pose, rng,
                                                   motion)
        if motion is None:
            return points, np.zeros(len(points), np.float32)
        period_s = self.times[after] - self.times[after - 1]
        return points, (fraction * period_s).astype(np.float32)

    def drive(self, frames: int | None = None) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Yield ``(points [N, 4] float32, pose_lidar [4, 4])`` for the first ``frames`` scans."""
        frames = len(self) if frames is None else frames
        if frames > len(self):
            raise ValueError(f"this drive was built for {len(self)} frames, {frames} asked: "
                             "pass frames= to Simulator")
        for index in range(frames):
            yield self.scan(index), self.poses_lidar[index]


MAX_CLIMB_RATIO = 0.5  # vertical / horizontal travel over one second; roads stay below ~0.15
MIN_CLIMB_M = 0.5


def implausible_motion(poses_camera: np.ndarray, window: int = 10) -> str:
    """Why camera-0 poses ``[F, 4, 4]`` (KITTI axes, y down) are no car's motion, or ``""``.

    Over every ``window`` frames (1 s at 10 Hz) the vertical travel must stay below
    ``MIN_CLIMB_M`` or below ``MAX_CLIMB_RATIO`` times the horizontal travel. The ground
    truth of KITTI 08 breaks this in frames 12-65 (16 m straight up at walking pace, no
    pitch), so a simulated world along it has no road that explains its scans.
    """
    if len(poses_camera) <= window:
        return ""
    step = poses_camera[window:, :3, 3] - poses_camera[:-window, :3, 3]
    vertical, horizontal = np.abs(step[:, 1]), np.hypot(step[:, 0], step[:, 2])
    bad = np.flatnonzero((vertical > MIN_CLIMB_M) & (vertical > MAX_CLIMB_RATIO * horizontal))
    if len(bad) == 0:
        return ""
    i = int(bad[0])
    return (f"from frame {i} to {i + window} it climbs {vertical[i]:.2f} m over "
            f"{horizontal[i]:.2f} m of road ({len(bad)} such windows)")


def simulate_drive(out_root: str | Path, sequence: str = "00", frames: int | None = 100,
                   seed: int = 0, trajectory: str | Path | None = None, scene: str = "urban",
                   progress: bool = True, calib: str | Path | None = None,
                   scanner: ScannerConfig = ScannerConfig(), start: int = 0,
                   shake: tuple[float, float] | None = None,
                   driving: DrivingStyle = DrivingStyle(), town: TownStyle = TownStyle(),
                   traffic: Traffic = Traffic(), point_times: bool = False) -> Path:
    """Write a drive in KITTI's odometry layout under ``out_root``; returns the sequence folder.

    An existing sequence of the same name is replaced.

    ``trajectory``: a KITTI poses file (camera-0 frame) to follow, else procedural driving.
    ``calib``: a KITTI ``calib.txt`` whose ``Tr`` and ``P0..P3`` to use, else KITTI-typical.
    ``frames=None`` takes every pose of ``trajectory`` from ``start``; ``start`` skips its first
    poses (the drive's first scan is then the origin of its poses).

    ``shake``: ``(amplitude_deg, frequency_hz)`` of a yaw oscillation added to the trajectory.
    ``driving``, ``town``, ``traffic``: as for :class:`Simulator` (defaults: the shipped drive).
    ``point_times``: also write each point's time (``Simulator.timed_scan``) under
    ``point_times/``, as a driver's per-point time field.

    A trajectory window that is not a drivable motion (``implausible_motion``) is refused.
    """
    if calib is None:
        projections, tr = kitti_typical_calibration()
    else:
        read = kitti.read_calib(calib)
        tr = read.pop("Tr")
        projections = {k: v for k, v in read.items() if k.startswith("P")}
    poses = None
    if trajectory is not None:
        camera = kitti.load_poses(trajectory)[0]
        if not 0 <= start < len(camera):
            raise DataError(f"poses file {trajectory} has {len(camera)} poses, start {start} asked")
        camera = np.linalg.inv(camera[start]) @ camera[start:]
        if frames is not None and frames > len(camera):
            raise DataError(f"poses file {trajectory} has {len(camera)} poses from {start}, "
                            f"{frames} frames asked")
        frames = len(camera) if frames is None else frames
        problem = implausible_motion(camera[:frames])
        if problem:
            raise DataError(f"poses file {trajectory}, frames {start}-{start + frames - 1}: "
                            f"{problem}; choose another window (start)")
        poses = kitti.camera_to_lidar(camera, tr)
    elif frames is None:
        raise ValueError("frames is needed for a procedural trajectory")
    sim = Simulator(seed, scene, frames, poses, scanner, shake, driving, town, traffic)

    folder = Path(out_root) / "sequences" / sequence
    (folder / "velodyne").mkdir(parents=True, exist_ok=True)
    for stale in (*(folder / "velodyne").glob("*.bin"),  # a rerun replaces the sequence
                  *(folder / kitti.POINT_TIMES).glob("*.bin")):
        stale.unlink()
    if (folder / kitti.POINT_TIMES).is_dir() and not point_times:
        (folder / kitti.POINT_TIMES).rmdir()
    if point_times:
        (folder / kitti.POINT_TIMES).mkdir(exist_ok=True)
    (Path(out_root) / "poses").mkdir(parents=True, exist_ok=True)
    kitti.write_calib(folder / "calib.txt", projections, tr)
    kitti.write_times(folder / "times.txt", sim.times)
    kitti.save_poses_kitti(Path(out_root) / "poses" / f"{sequence}.txt",
                           kitti.lidar_to_camera(sim.poses_lidar, tr))
    indices = range(len(sim))
    if progress:
        from hregnet_core.progress import progress as show_progress
        indices = show_progress(indices, total=len(sim), desc=f"simulating {sequence}",
                                unit="scan")
    for index in indices:
        points, times_s = sim.timed_scan(index)
        write_points(folder / "velodyne" / f"{index:06d}.bin", points)
        if point_times:
            kitti.write_point_times(folder / kitti.POINT_TIMES / f"{index:06d}.bin", times_s)
    return folder

"""KITTI odometry dataset IO: scans, poses, calibration, times and pair lists.

Layout (real KITTI and ``hregnet simulate`` alike)::

    ROOT/sequences/NN/velodyne/000000.bin   float32 [N, 4]: x, y, z, reflectance
    ROOT/sequences/NN/calib.txt             P0..P3 and Tr (velodyne -> camera 0), 3x4 each
    ROOT/sequences/NN/times.txt             one timestamp (s) a line
    ROOT/sequences/NN/point_times/000000.bin  float32 [N]: each point's time from the scan's
                                            stamp, s (optional: ``hregnet simulate
                                            --point-times``; KITTI has none)
    ROOT/poses/NN.txt                       3x4 row-major camera-0 poses, 12 numbers a line

Poses in the LiDAR frame are ``inv(Tr) @ P @ Tr``. A relative transform ``T_rel`` of a pair
``(i, j)`` maps points of scan i (source) into scan j (target): ``T_rel = inv(P_j) @ P_i``.
Scans are read with :func:`hregnet_core.pointio.read_points`. Every missing or malformed
file raises :class:`DataError` naming the file.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hregnet_core.errors import DataError
from hregnet_core.pointio import read_points

NOMINAL_PERIOD_S = 0.1  # KITTI's 10 Hz: the scan period where a sequence has no times.txt
POINT_TIMES = "point_times"  # the folder of each scan's per-point times, beside velodyne/


def _read_rows(path: Path, what: str) -> list[list[str]]:
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        reason = getattr(exc, "strerror", None) or exc
        raise DataError(f"cannot read {what} {path}: {reason}") from None
    return [line.split() for line in text.splitlines()
            if line.strip() and not line.lstrip().startswith("#")]


def _floats(row: list[str], path: Path, line_no: int, what: str) -> list[float]:
    try:
        return [float(v) for v in row]
    except ValueError:
        raise DataError(f"{what} {path} line {line_no}: "
                        f"not a number in {' '.join(row)[:60]!r}") from None


def _to_4x4(rows_12: np.ndarray) -> np.ndarray:
    """``[F, 12]`` 3x4 row-major rows -> ``[F, 4, 4]`` homogeneous transforms."""
    poses = np.tile(np.eye(4), (len(rows_12), 1, 1))
    poses[:, :3, :4] = rows_12.reshape(-1, 3, 4)
    return poses


def _table(path: Path, rows: list[list[str]], what: str, layout: str) -> np.ndarray:
    """Rows of numbers, all as wide as ``layout`` has words: ``[F, width]`` float64."""
    width = len(layout.split())
    if not rows:
        raise DataError(f"{what} {path} is empty")
    for n, row in enumerate(rows, 1):
        if len(row) != width:
            raise DataError(f"{what} {path} line {n}: expected {width} number{'s' * (width > 1)} "
                            f"({layout}), found {len(row)}")
    return np.array([_floats(row, path, n, what) for n, row in enumerate(rows, 1)],
                    dtype=np.float64)


KITTI_LAYOUT = "r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz"
TUM_LAYOUT = "t x y z qx qy qz qw"


def read_poses_kitti(path: str | Path) -> np.ndarray:
    """KITTI poses file (12 numbers a line) -> ``[F, 4, 4]`` float64."""
    path = Path(path)
    return _to_4x4(_table(path, _read_rows(path, "poses file"), "poses file", KITTI_LAYOUT))


def read_calib(path: str | Path) -> dict[str, np.ndarray]:
    """``calib.txt`` -> ``{"P0": [3, 4], ..., "Tr": [4, 4]}``; ``Tr``: velodyne into camera 0."""
    path = Path(path)
    calib = {}
    for n, row in enumerate(_read_rows(path, "calibration file"), 1):
        key = row[0].rstrip(":")
        values = _floats(row[1:], path, n, "calibration file")
        if len(values) != 12:
            raise DataError(f"calibration file {path} line {n}: {key} has {len(values)} "
                            "numbers, expected 12")
        calib[key] = np.array(values).reshape(3, 4)
    if "Tr" not in calib:
        raise DataError(f"calibration file {path} has no 'Tr:' line (velodyne to camera 0)")
    calib["Tr"] = _to_4x4(calib["Tr"].reshape(1, 12))[0]
    return calib


def write_calib(path: str | Path, projections: dict[str, np.ndarray], tr: np.ndarray) -> None:
    """Write KITTI's ``calib.txt``: ``P0..P3`` (3x4 each) then ``Tr`` (its top 3x4)."""
    lines = [f"{key}: " + " ".join(f"{v:.12e}" for v in np.asarray(p).reshape(12))
             for key, p in projections.items()]
    lines.append("Tr: " + " ".join(f"{v:.12e}" for v in np.asarray(tr)[:3, :4].reshape(12)))
    Path(path).write_text("\n".join(lines) + "\n")


def read_times(path: str | Path) -> np.ndarray:
    """``times.txt`` -> ``[F]`` float64 seconds."""
    path = Path(path)
    return _table(path, _read_rows(path, "times file"), "times file", "seconds")[:, 0]


def write_point_times(path: str | Path, times_s: np.ndarray) -> None:
    """Write one scan's point times ``[N]`` (s from its stamp) as float32."""
    np.asarray(times_s, dtype="<f4").tofile(path)


def write_times(path: str | Path, times: np.ndarray) -> None:
    """Write ``times.txt`` in KITTI's ``%e`` style, one timestamp a line."""
    Path(path).write_text("".join(f"{t:e}\n" for t in np.asarray(times)))


def camera_to_lidar(poses_camera: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """Camera-0 poses ``[F, 4, 4]`` -> LiDAR-frame poses ``inv(Tr) @ P @ Tr``."""
    return np.linalg.inv(tr) @ poses_camera @ tr


def lidar_to_camera(poses_lidar: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """LiDAR-frame poses ``[F, 4, 4]`` -> camera-0 poses ``Tr @ P @ inv(Tr)``."""
    return tr @ poses_lidar @ np.linalg.inv(tr)


def load_poses(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """A poses file in KITTI (12 numbers a line) or TUM (``t x y z qx qy qz qw``) format.

    Returns ``(poses [F, 4, 4] float64, times [F] or None)``; times only for TUM files.
    """
    path = Path(path)
    rows = _read_rows(path, "poses file")
    if rows and len(rows[0]) == 8:
        return _read_tum(path, rows)
    if rows and len(rows[0]) != 12:
        raise DataError(f"poses file {path} line 1: {len(rows[0])} numbers, expected 12 (KITTI "
                        f"3x4 matrix) or 8 (TUM: {TUM_LAYOUT})")
    return _to_4x4(_table(path, rows, "poses file", KITTI_LAYOUT)), None


def _read_tum(path: Path, rows: list[list[str]]) -> tuple[np.ndarray, np.ndarray]:
    from scipy.spatial.transform import Rotation

    table = _table(path, rows, "poses file", TUM_LAYOUT)
    quats = table[:, 4:8]
    if np.any(np.linalg.norm(quats, axis=1) < 1e-9):
        raise DataError(f"poses file {path}: a quaternion has zero length")
    poses = np.tile(np.eye(4), (len(table), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(quats).as_matrix()
    poses[:, :3, 3] = table[:, 1:4]
    return poses, table[:, 0]


def save_poses_kitti(path: str | Path, poses: np.ndarray) -> None:
    """Write ``[F, 4, 4]`` poses as 12 numbers a line (3x4 row-major)."""
    rows = np.asarray(poses)[:, :3, :4].reshape(-1, 12)
    Path(path).write_text("".join(" ".join(f"{v:.9e}" for v in row) + "\n" for row in rows))


def save_poses_tum(path: str | Path, poses: np.ndarray, times: np.ndarray) -> None:
    """Write ``[F, 4, 4]`` poses with ``[F]`` times as TUM lines ``t x y z qx qy qz qw``."""
    from scipy.spatial.transform import Rotation

    poses = np.asarray(poses)
    quats = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    table = np.column_stack([np.asarray(times, dtype=np.float64), poses[:, :3, 3], quats])
    Path(path).write_text("".join(f"{row[0]:.6f} " + " ".join(f"{v:.9f}" for v in row[1:]) + "\n"
                                  for row in table))


def gap_pairs(poses: np.ndarray, gap: int = 10) -> list[tuple[int, int, np.ndarray]]:
    """All pairs ``(i, i+gap, T_rel)``; ``T_rel = inv(P_{i+gap}) @ P_i`` maps scan i into i+gap."""
    if gap < 1:
        raise ValueError(f"gap must be at least 1, got {gap}")
    return [(i, i + gap, np.linalg.inv(poses[i + gap]) @ poses[i])
            for i in range(len(poses) - gap)]


def write_pair_list(path: str | Path, pairs: list[tuple[int, int, np.ndarray]]) -> None:
    """The official HRegNet pair list: ``i j`` then the 12 numbers of the 3x4 ``T_rel``."""
    Path(path).write_text("".join(
        f"{i} {j} " + " ".join(f"{v:.9e}" for v in np.asarray(t)[:3, :4].reshape(12)) + "\n"
        for i, j, t in pairs))


def read_pair_list(path: str | Path) -> list[tuple[int, int, np.ndarray]]:
    """Read an HRegNet pair list written by :func:`write_pair_list` (or the authors' scripts)."""
    path = Path(path)
    table = _table(path, _read_rows(path, "pair list"), "pair list", "i j " + KITTI_LAYOUT)
    frames = table[:, :2]
    if np.any(frames != np.round(frames)):
        raise DataError(f"pair list {path}: frame indices must be integers")
    return [(int(i), int(j), t) for (i, j), t in zip(frames, _to_4x4(table[:, 2:]))]


class KittiSequence:
    """One sequence of a KITTI-format root: ``len(seq)`` scans, ``seq.scan(i)`` -> ``[N, 4]``.

    ``poses_lidar`` / ``poses_camera`` are ``[F, 4, 4]`` float64 and ``times`` ``[F]``; they
    are read on first use, so sequences without ground truth (KITTI 11-21) still give scans.
    """

    def __init__(self, root: str | Path, sequence: str | int):
        self.root = Path(root)
        self.name = f"{int(sequence):02d}" if str(sequence).isdigit() else str(sequence)
        self.folder = self.root / "sequences" / self.name
        velodyne = self.folder / "velodyne"
        if not velodyne.is_dir():
            raise DataError(f"KITTI sequence folder {velodyne} is missing")
        self.scan_paths = sorted(velodyne.glob("*.bin"))
        if not self.scan_paths:
            raise DataError(f"KITTI sequence folder {velodyne} holds no .bin scans")
        self._tr = self._poses_camera = self._times = None

    def __len__(self) -> int:
        return len(self.scan_paths)

    def scan(self, index: int) -> np.ndarray:
        """Scan ``index`` as float32 ``[N, 4]`` in the LiDAR frame."""
        return read_points(self.scan_paths[index])

    @property
    def has_point_times(self) -> bool:
        """Whether the sequence holds each point's time (``point_times/``)."""
        return (self.folder / POINT_TIMES).is_dir()

    def point_times(self, index: int) -> np.ndarray | None:
        """Scan ``index``'s point times ``[N]`` float32, s from its stamp; None without
        ``point_times/``. DataError where the file is missing or not one time a point."""
        if not self.has_point_times:
            return None
        path = self.folder / POINT_TIMES / self.scan_paths[index].name
        if not path.is_file():
            raise DataError(f"{path}: no such point times file")
        times = np.fromfile(path, dtype="<f4")
        points = self.scan_paths[index].stat().st_size // 16
        if len(times) != points:
            raise DataError(f"{path}: {len(times)} point times for the {points} points of "
                            f"{self.scan_paths[index]}")
        return times

    def timed_scan(self, index: int) -> tuple[np.ndarray, np.ndarray | None]:
        """``(scan(index), point_times(index))``, as ``odometry.stream`` takes a scan."""
        return self.scan(index), self.point_times(index)

    @property
    def tr(self) -> np.ndarray:
        """``[4, 4]`` velodyne -> camera-0 transform from ``calib.txt``."""
        if self._tr is None:
            self._tr = read_calib(self.folder / "calib.txt")["Tr"]
        return self._tr

    @property
    def poses_camera(self) -> np.ndarray:
        """``[F, 4, 4]`` ground-truth camera-0 poses from ``ROOT/poses/NN.txt``."""
        if self._poses_camera is None:
            path = self.root / "poses" / f"{self.name}.txt"
            self._poses_camera = self._one_per_scan(read_poses_kitti(path), path, "poses")
        return self._poses_camera

    def _one_per_scan(self, values: np.ndarray, path: Path, what: str) -> np.ndarray:
        if len(values) != len(self):
            raise DataError(f"{what} file {path} has {len(values)} entries but the sequence "
                            f"has {len(self)} scans")
        return values

    @property
    def poses_lidar(self) -> np.ndarray:
        """``[F, 4, 4]`` ground-truth poses in the LiDAR frame (``inv(Tr) P Tr``)."""
        return camera_to_lidar(self.poses_camera, self.tr)

    def times_or_nominal(self) -> np.ndarray:
        """``times``, or each scan's index at KITTI's 10 Hz where ``times.txt`` is missing or
        unreadable."""
        try:
            return self.times
        except DataError:
            return np.arange(len(self)) * NOMINAL_PERIOD_S

    @property
    def times(self) -> np.ndarray:
        """``[F]`` timestamps (s) from ``times.txt``."""
        if self._times is None:
            path = self.folder / "times.txt"
            self._times = self._one_per_scan(read_times(path), path, "times")
        return self._times

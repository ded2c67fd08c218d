"""sensor_msgs/PointCloud2 <-> [N, 3] float32 points and their times, without sensor_msgs_py.

The core, :func:`decode_points`, works on the message's fields and bytes only (pure numpy),
so every layout a driver may send can be tested without ROS: fields in any order, any of the
eight PointField datatypes, padding inside a point (``point_step`` larger than the fields)
and at the end of a row (``row_step`` larger than ``width * point_step``), big-endian data
and organised clouds (``height > 1``). Points with a NaN or infinite coordinate are dropped.
A cloud that cannot give points raises one ``ValueError`` that says what is wrong.

Each point's time, for deskewing, is the first of ``TIME_FIELDS`` that the cloud has
(velodyne ``time``, ouster ``t``, hesai ``timestamp``, livox ``offset_time``): integers are
nanoseconds, floats seconds; relative to the header's stamp, or absolute (values nearer the
stamp than zero), and returned relative to the stamp in seconds.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

# sensor_msgs/PointField datatype constants -> numpy type (byte order added per cloud).
DATATYPES = {
    1: np.int8, 2: np.uint8, 3: np.int16, 4: np.uint16,
    5: np.int32, 6: np.uint32, 7: np.float32, 8: np.float64,
}
FLOAT32 = 7
XYZ = ("x", "y", "z")
TIME_FIELDS = ("t", "time", "timestamp", "offset_time")  # the first one present is used
MAX_SWEEP_S = 1.0  # a point time farther from the stamp is not one scan's (a clock mix-up)


@dataclass(frozen=True)
class Field:
    """One PointField: ``name`` at byte ``offset`` inside a point, of ``datatype`` (1..8)."""

    name: str
    offset: int
    datatype: int
    count: int = 1


def decode_xyz(fields: Sequence[Field], data: bytes | memoryview, *, width: int, height: int,
               point_step: int, row_step: int, is_bigendian: bool) -> np.ndarray:
    """Points of a PointCloud2 layout, rows first: -> [N, 3] float32, finite points only.

    ``fields`` are any objects with ``name``, ``offset``, ``datatype`` (PointField works);
    ``data`` anything with the buffer protocol. Raises ValueError (one line) when the cloud
    has no x/y/z field, a field outside the point, an unknown datatype, no points, a data
    buffer shorter than ``row_step * height``, or no finite point.
    """
    return decode_points(fields, data, width=width, height=height, point_step=point_step,
                         row_step=row_step, is_bigendian=is_bigendian)[0]


def decode_points(fields: Sequence[Field], data: bytes | memoryview, *, width: int,
                  height: int, point_step: int, row_step: int, is_bigendian: bool,
                  stamp_s: float = 0.0) -> tuple[np.ndarray, np.ndarray | None]:
    """``decode_xyz``'s points and each one's time ``[N]`` float64, s from ``stamp_s`` (the
    header's), from the first of ``TIME_FIELDS`` present (None where none is). ValueError
    also where a time lies more than ``MAX_SWEEP_S`` from the stamp."""
    if width < 0 or height < 0 or point_step < 0 or row_step < 0:
        raise ValueError("PointCloud2 has a negative width, height, point_step or row_step")
    if width * height == 0:
        raise ValueError(f"PointCloud2 is empty (width {width} x height {height})")
    if row_step < width * point_step:
        raise ValueError(f"PointCloud2 row_step {row_step} is smaller than "
                         f"width * point_step = {width * point_step}")
    buffer = np.frombuffer(data, dtype=np.uint8)
    if buffer.size < row_step * height:
        raise ValueError(f"PointCloud2 data has {buffer.size} bytes, fewer than "
                         f"row_step * height = {row_step * height}")
    byte_order = ">" if is_bigendian else "<"
    layout = {"width": width, "height": height, "point_step": point_step, "row_step": row_step}
    points = np.empty((width * height, 3), dtype=np.float32)
    # float64 beyond float32's range becomes inf here and is dropped below as non-finite
    with np.errstate(over="ignore"):
        for axis, name in enumerate(XYZ):
            points[:, axis] = _field_view(fields, name, buffer, byte_order,
                                          **layout).reshape(-1)
    time_name = next((n for n in TIME_FIELDS if any(f.name == n for f in fields)), None)
    times_s = None if time_name is None else _times_s(
        _field_view(fields, time_name, buffer, byte_order, **layout).reshape(-1), time_name,
        stamp_s)
    if not np.isfinite(points).all():  # per-column masks: much faster than per-row reductions
        finite = (np.isfinite(points[:, 0]) & np.isfinite(points[:, 1])
                  & np.isfinite(points[:, 2]))
        points = points[finite]
        times_s = None if times_s is None else times_s[finite]
        if len(points) == 0:
            raise ValueError(f"PointCloud2 has no finite point among its {width * height}")
    if times_s is not None:
        farthest = float(np.max(np.abs(times_s), initial=0.0, where=np.isfinite(times_s)))
        if farthest > MAX_SWEEP_S:
            raise ValueError(f"PointCloud2 field '{time_name}' puts a point {farthest:.3g} s "
                             f"from the header's stamp, more than a scan's {MAX_SWEEP_S:g} s "
                             f"(its unit or clock is not the stamp's)")
    return points, times_s


def _times_s(raw: np.ndarray, name: str, stamp_s: float) -> np.ndarray:
    """A time field's values -> s from the stamp: integers are ns, floats s; values nearer
    the stamp than zero are absolute."""
    times = raw.astype(np.float64) * (1e-9 if np.issubdtype(raw.dtype, np.integer) else 1.0)
    finite = times[np.isfinite(times)]
    if finite.size:
        middle = float(np.median(finite))
        if abs(middle - stamp_s) < abs(middle):
            times = times - stamp_s
    return times


def _field_view(fields: Sequence[Field], name: str, buffer: np.ndarray, byte_order: str, *,
                width: int, height: int, point_step: int, row_step: int) -> np.ndarray:
    """Field ``name`` of every point, in place in the buffer: -> [height, width]."""
    field = _find_field(fields, name)
    dtype = np.dtype(DATATYPES[field.datatype]).newbyteorder(byte_order)
    if field.offset < 0 or field.offset + dtype.itemsize > point_step:
        raise ValueError(f"PointCloud2 field '{name}' (offset {field.offset}, "
                         f"{dtype.itemsize} bytes) lies outside point_step {point_step}")
    return np.ndarray((height, width), dtype=dtype, buffer=buffer, offset=field.offset,
                      strides=(row_step, point_step))


def _find_field(fields: Sequence[Field], name: str) -> Field:
    """The first field called ``name``, with a known datatype."""
    for field in fields:
        if field.name == name:
            if field.datatype not in DATATYPES:
                raise ValueError(f"PointCloud2 field '{name}' has unknown datatype "
                                 f"{field.datatype} (expected 1..8)")
            return field
    present = ", ".join(f.name for f in fields) or "none"
    raise ValueError(f"PointCloud2 has no '{name}' field (fields: {present})")


def cloud_to_xyz(msg) -> np.ndarray:
    """sensor_msgs/PointCloud2 -> [N, 3] float32 finite points (see :func:`decode_xyz`)."""
    return decode_xyz(msg.fields, msg.data, width=msg.width, height=msg.height,
                      point_step=msg.point_step, row_step=msg.row_step,
                      is_bigendian=msg.is_bigendian)


def cloud_to_points(msg) -> tuple[np.ndarray, np.ndarray | None]:
    """sensor_msgs/PointCloud2 -> ([N, 3] float32 finite points, their times [N] s from the
    header's stamp or None) (see :func:`decode_points`)."""
    stamp = msg.header.stamp
    return decode_points(msg.fields, msg.data, width=msg.width, height=msg.height,
                         point_step=msg.point_step, row_step=msg.row_step,
                         is_bigendian=msg.is_bigendian,
                         stamp_s=stamp.sec + stamp.nanosec * 1e-9)


def xyz_to_cloud(points: np.ndarray, *, frame_id: str, stamp=None, height: int = 1):
    """[N, 3] (or [N, 4] x y z intensity) points -> sensor_msgs/PointCloud2, float32 fields.

    ``stamp`` is a builtin_interfaces/Time (zero when None); ``height > 1`` makes an
    organised cloud of ``N / height`` columns. For tests and tools.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] not in (3, 4):
        raise ValueError(f"points must be [N, 3] or [N, 4], got {points.shape}")
    return float32_cloud(points, ("x", "y", "z", "intensity")[: points.shape[1]],
                         frame_id=frame_id, stamp=stamp, height=height)


def float32_cloud(columns: np.ndarray, names: Sequence[str], *, frame_id: str, stamp=None,
                  height: int = 1):
    """[N, F] values -> sensor_msgs/PointCloud2 with F float32 fields named ``names``."""
    from sensor_msgs.msg import PointCloud2, PointField

    columns = np.ascontiguousarray(columns, dtype="<f4")
    if columns.ndim != 2 or columns.shape[1] != len(names) or len(columns) % height:
        raise ValueError(f"values must be [N, {len(names)}] with N divisible by height "
                         f"{height}, got {columns.shape}")
    msg = PointCloud2()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    msg.height = height
    msg.width = len(columns) // height
    msg.fields = [PointField(name=n, offset=4 * i, datatype=FLOAT32, count=1)
                  for i, n in enumerate(names)]
    msg.is_bigendian = False
    msg.point_step = 4 * len(names)
    msg.row_step = msg.point_step * msg.width
    msg.is_dense = bool(np.isfinite(columns).all())
    msg.data = columns.tobytes()
    return msg

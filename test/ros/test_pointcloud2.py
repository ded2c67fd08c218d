"""PointCloud2 decoding: every layout a driver may send, checked against a per-point decoder."""
from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from conftest import require_modules
from hypothesis import given, settings
from hypothesis import strategies as st

from hregnet_ros.node.pointcloud2 import (
    Field,
    cloud_to_xyz,
    decode_points,
    decode_xyz,
    xyz_to_cloud,
)

STRUCT_CODES = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}


def reference_decode(fields, data, width, height, point_step, row_step, is_bigendian):
    """An independent decoding: one struct.unpack per coordinate, per point."""
    by_name = {}
    for f in fields:
        by_name.setdefault(f.name, f)
    prefix = ">" if is_bigendian else "<"
    points = []
    for row in range(height):
        for col in range(width):
            start = row * row_step + col * point_step
            xyz = []
            for name in ("x", "y", "z"):
                f = by_name[name]
                (value,) = struct.unpack_from(prefix + STRUCT_CODES[f.datatype], data,
                                              start + f.offset)
                with np.errstate(over="ignore"):  # float64 beyond float32: inf, dropped
                    xyz.append(np.float32(value))
            if all(math.isfinite(v) for v in xyz):
                points.append(xyz)
    return np.array(points, dtype=np.float32).reshape(-1, 3)


def _sometimes(draw, broken, good):
    """``good`` usually, ``broken`` one time in eight: most layouts must be decodable."""
    return draw(broken if draw(st.integers(0, 7)) == 0 else good)


@st.composite
def layouts(draw):
    """A random PointCloud2 layout with random bytes; sometimes broken on purpose."""
    names = ["x", "y", "z"] + draw(st.lists(st.sampled_from(["intensity", "ring", "x"]),
                                            max_size=3))
    names = draw(st.permutations(names))[_sometimes(draw, st.just(1), st.just(0)):]
    fields, offset = [], 0
    for name in names:
        datatype = _sometimes(draw, st.just(9), st.integers(1, 8))  # 9: no such datatype
        offset += draw(st.integers(0, 3))
        fields.append(Field(name, offset, datatype))
        offset += struct.calcsize(STRUCT_CODES.get(datatype, "B"))
    point_step = offset + _sometimes(draw, st.integers(-2, -1), st.integers(0, 5))
    width = _sometimes(draw, st.just(0), st.integers(1, 7))
    height = _sometimes(draw, st.just(0), st.integers(1, 4))
    row_step = width * point_step + _sometimes(draw, st.just(-1), st.integers(0, 7))
    size = row_step * height + _sometimes(draw, st.integers(-4, -1), st.integers(0, 3))
    data = draw(st.binary(min_size=max(size, 0), max_size=max(size, 0)))
    return dict(fields=fields, data=data, width=width, height=height, point_step=point_step,
                row_step=row_step, is_bigendian=draw(st.booleans()))


def malformation(fields, data, width, height, point_step, row_step, is_bigendian):
    """Why a layout cannot give points, from the message definition alone; None if it can."""
    by_name = {}
    for f in fields:
        by_name.setdefault(f.name, f)  # the first field of a name is the one that counts
    if any(name not in by_name for name in ("x", "y", "z")):
        return "no x, y or z field"
    for name in ("x", "y", "z"):
        f = by_name[name]
        if f.datatype not in STRUCT_CODES:
            return f"'{name}' has no PointField datatype"
        if f.offset + struct.calcsize(STRUCT_CODES[f.datatype]) > point_step:
            return f"'{name}' ends beyond point_step"
    if width * height == 0:
        return "no points"
    if row_step < width * point_step:
        return "rows overlap"
    if len(data) < row_step * height:
        return "fewer bytes than rows"
    if not len(reference_decode(fields, data, width, height, point_step, row_step, is_bigendian)):
        return "no finite point"
    return None


@settings(max_examples=400, deadline=None)
@given(layouts())
def test_valid_layouts_decode_as_per_point_and_only_malformed_ones_raise(layout):
    reason = malformation(**layout)
    if reason is not None:
        with pytest.raises(ValueError) as info:
            decode_xyz(**layout)
        assert str(info.value) and "\n" not in str(info.value), reason
        return
    points = decode_xyz(**layout)  # any integer datatype, any height, padding: no error
    assert points.dtype == np.float32 and points.shape[1] == 3
    np.testing.assert_array_equal(points, reference_decode(**layout))


@settings(max_examples=100, deadline=None)
@given(points=st.lists(st.tuples(*[st.floats(-1e4, 1e4, width=32)] * 3), min_size=1,
                       max_size=40),
       datatype=st.sampled_from([7, 8]), big=st.booleans(), pad=st.integers(0, 9),
       height=st.sampled_from([1, 2]))
def test_valid_clouds_decode_exactly(points, datatype, big, pad, height):
    xyz = np.array(points, dtype=np.float32)
    xyz = xyz[: len(xyz) // height * height] if len(xyz) >= height else np.repeat(xyz, height, 0)
    width = len(xyz) // height
    prefix, code = (">" if big else "<"), STRUCT_CODES[datatype]
    size = struct.calcsize(code)
    # z first, then y, then x: order in the message is not order of the fields list
    fields = [Field("x", 2 * size, datatype), Field("y", size, datatype), Field("z", 0, datatype)]
    point_step = 3 * size + pad
    row_step = width * point_step + pad
    data = bytearray(row_step * height)
    for i, (x, y, z) in enumerate(xyz):
        start = (i // width) * row_step + (i % width) * point_step
        struct.pack_into(prefix + code * 3, data, start, z, y, x)
    decoded = decode_xyz(fields, bytes(data), width=width, height=height,
                         point_step=point_step, row_step=row_step, is_bigendian=big)
    np.testing.assert_array_equal(decoded, xyz)


def _cloud(fields, rows, point_step, row_step, fmt):
    data = bytearray(row_step * len(rows))
    for r, row in enumerate(rows):
        for c, values in enumerate(row):
            struct.pack_into(fmt, data, r * row_step + c * point_step, *values)
    return dict(fields=fields, data=bytes(data), width=len(rows[0]), height=len(rows),
                point_step=point_step, row_step=row_step, is_bigendian=fmt.startswith(">"))


def test_integer_fields_decode_to_their_values():
    fields = [Field("x", 0, 1), Field("y", 1, 4), Field("z", 3, 5)]
    cloud = _cloud(fields, [[(-5, 60000, -70000)]], 7, 7, "<bHi")
    np.testing.assert_array_equal(decode_xyz(**cloud), [[-5, 60000, -70000]])


def test_nan_and_inf_points_are_dropped():
    fields = [Field("x", 0, 7), Field("y", 4, 7), Field("z", 8, 7)]
    rows = [[(1, 2, 3), (np.nan, 0, 0), (0, np.inf, 0)], [(4, 5, 6), (0, 0, -np.inf), (7, 8, 9)]]
    cloud = _cloud(fields, rows, 12, 40, "<fff")
    np.testing.assert_array_equal(decode_xyz(**cloud), [[1, 2, 3], [4, 5, 6], [7, 8, 9]])


@pytest.mark.parametrize("change, message", [
    (dict(fields=[Field("x", 0, 7), Field("y", 4, 7)]), "no 'z' field"),
    (dict(width=0), "empty"),
    (dict(data=bytes(20)), "fewer than row_step"),
    (dict(row_step=8), "row_step 8 is smaller"),
    (dict(fields=[Field("x", 0, 7), Field("y", 4, 7), Field("z", 10, 7)]), "outside point_step"),
    (dict(fields=[Field("x", 0, 7), Field("y", 4, 11), Field("z", 8, 7)]), "unknown datatype"),
])
def test_malformed_cloud_raises_one_clear_value_error(change, message):
    cloud = _cloud([Field("x", 0, 7), Field("y", 4, 7), Field("z", 8, 7)],
                   [[(1, 2, 3), (4, 5, 6)]], 12, 24, "<fff")
    cloud.update(change)
    with pytest.raises(ValueError, match=message):
        decode_xyz(**cloud)


def test_all_nan_cloud_raises_value_error():
    cloud = _cloud([Field("x", 0, 7), Field("y", 4, 7), Field("z", 8, 7)],
                   [[(np.nan, 0, 0)]], 12, 12, "<fff")
    with pytest.raises(ValueError, match="no finite point"):
        decode_xyz(**cloud)


def test_encoded_message_round_trips():
    require_modules("ros", "sensor_msgs.msg")
    xyz = np.random.default_rng(0).normal(size=(120, 4)).astype(np.float32)
    msg = xyz_to_cloud(xyz, frame_id="velodyne", height=4)
    assert (msg.height, msg.width, msg.header.frame_id) == (4, 30, "velodyne")
    np.testing.assert_array_equal(cloud_to_xyz(msg), xyz[:, :3])


# --- per-point time, for deskewing ---------------------------------------------------------
STAMP_S = 1_700_000_000.25  # an epoch stamp, as a driver's
TIME_FORMATS = {  # name -> (field, numpy type, PointField datatype, encode(s from the stamp))
    "ouster t, uint32 ns": ("t", "<u4", 6, lambda s: np.round(s * 1e9)),
    "velodyne time, float32 s": ("time", "<f4", 7, lambda s: s),
    "hesai timestamp, float64 absolute s": ("timestamp", "<f8", 8, lambda s: STAMP_S + s),
    "livox offset_time, uint32 ns": ("offset_time", "<u4", 6, lambda s: np.round(s * 1e9)),
    "time, float64 s": ("time", "<f8", 8, lambda s: s),
}


def _timed_layout(xyz: np.ndarray, times_s: np.ndarray, name: str, numpy_type: str,
                  datatype: int, encode):
    """A PointCloud2 layout of x y z float32 and a time field after 4 bytes of padding."""
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("pad", "<u4"),
                      (name, numpy_type)])
    table = np.zeros(len(xyz), dtype=dtype)
    for axis, column in enumerate("xyz"):
        table[column] = xyz[:, axis]
    table[name] = encode(times_s)
    fields = [Field("x", 0, 7), Field("y", 4, 7), Field("z", 8, 7),
              Field(name, dtype.fields[name][1], datatype)]
    return fields, table.tobytes(), dict(width=len(xyz), height=1, point_step=dtype.itemsize,
                                         row_step=dtype.itemsize * len(xyz), is_bigendian=False)


@pytest.mark.parametrize("time_format", TIME_FORMATS)
def test_each_time_format_decodes_and_deskew_restores_a_scan_moved_at_constant_velocity(
        time_format):
    """Points seen by a sensor moving at a known constant velocity over its 0.1 s sweep: each
    driver's time field decodes to seconds from the stamp, and deskew from it with that
    velocity puts every point back where it lies at the stamp."""
    from hregnet_core.deskew import Deskew, RevolutionMotion
    from hregnet_core.odometry import scale_motion

    rng = np.random.default_rng(7)
    truth = rng.uniform(-40, 40, size=(2000, 3))
    times_s = np.sort(rng.uniform(0.0, 0.1, size=2000))  # the stamp at the sweep's start
    turn = np.array([[np.cos(0.04), -np.sin(0.04), 0, 1.5], [np.sin(0.04), np.cos(0.04), 0, 0.1],
                     [0, 0, 1, 0], [0, 0, 0, 1]])
    motion = RevolutionMotion(turn, 0.1)
    seen = np.stack([np.linalg.inv(scale_motion(turn, t / 0.1)) @ [*p, 1.0]
                     for p, t in zip(truth, times_s)])[:, :3].astype(np.float32)
    seen[5] = np.nan  # a dropped return keeps the others' times in step
    fields, data, layout = _timed_layout(seen, times_s, *TIME_FORMATS[time_format])
    points, decoded = decode_points(fields, data, stamp_s=STAMP_S, **layout)
    keep = np.arange(2000) != 5
    np.testing.assert_allclose(decoded, times_s[keep], atol=1e-6)
    restored = Deskew("time").apply(points, decoded, motion)
    assert np.abs(seen[keep] - truth[keep]).max() > 0.5
    np.testing.assert_allclose(restored, truth[keep], atol=2e-3)


def test_a_cloud_without_a_time_field_has_no_times_and_a_foreign_clock_is_refused():
    xyz = np.ones((4, 3), np.float32)
    fields = [Field(n, 4 * i, 7) for i, n in enumerate("xyz")]
    _, times = decode_points(fields, xyz.tobytes(), width=4, height=1, point_step=12,
                             row_step=48, is_bigendian=False, stamp_s=STAMP_S)
    assert times is None
    # absolute times of another clock than the stamp's, or ms taken for s
    name, numpy_type, datatype, _ = TIME_FORMATS["velodyne time, float32 s"]
    fields, data, layout = _timed_layout(xyz, np.array([0.0, 20.0, 40.0, 60.0]), name,
                                         numpy_type, datatype, lambda s: s)
    with pytest.raises(ValueError, match="field 'time' puts a point 60 s from the header's "
                                         "stamp"):
        decode_points(fields, data, stamp_s=STAMP_S, **layout)


def test_a_message_gives_its_points_times_from_its_own_header_stamp():
    require_modules("ros", "sensor_msgs.msg")
    from builtin_interfaces.msg import Time

    from hregnet_ros.node.pointcloud2 import cloud_to_points, float32_cloud

    columns = np.random.default_rng(0).normal(size=(50, 4)).astype(np.float32)
    columns[:, 3] = np.linspace(-0.05, 0.05, 50)
    msg = float32_cloud(columns, ("x", "y", "z", "time"), frame_id="velodyne",
                        stamp=Time(sec=1_700_000_000, nanosec=250_000_000))
    points, times_s = cloud_to_points(msg)
    np.testing.assert_array_equal(points, columns[:, :3])
    np.testing.assert_allclose(times_s, columns[:, 3], atol=1e-7)
    assert cloud_to_points(xyz_to_cloud(columns[:, :3], frame_id="velodyne"))[1] is None

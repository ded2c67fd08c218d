"""``hregnet bench-node``: what registration_node costs beyond the registration, and how it
holds up when clouds come too fast and over a long run. Prints figures and, for each
target, PASS or FAIL (exit status 1 when one is missed).

    hregnet bench-node overhead                    # decode + odometry bookkeeping + publish
    hregnet bench-node overload --duration-s 60    # clouds at 3x the processing rate
    hregnet bench-node soak --scans 3000           # one scan at a time, memory/threads/fds

Clouds come from the simulator (``hregnet_core.simulator``), a short drive played forwards
and backwards so that any number of scans stays a plausible motion.
"""
from __future__ import annotations

import contextlib
import tempfile
import time
from dataclasses import dataclass

import numpy as np

HELP = "benchmark registration_node: per-scan overhead, overload at 3x, soak"
MODES = ("overhead", "overload", "soak")
OVERHEAD_TARGET_MS = 5.0
MEMORY_GROWTH_LIMIT_MB = 50.0
START_S = 1000.0
FRAME_PERIOD_S = 0.1
# the simulated drive's clouds are the LiDAR's, with no vehicle around it: the node's
# base_frame is the LiDAR's frame, and the mount the identity with no TF to wait for
LIDAR_FRAME = "velodyne"
BASE_FRAME_ARGS = ["-p", f"base_frame:={LIDAR_FRAME}"]


def add_arguments(parser) -> None:
    parser.add_argument("mode", choices=MODES)
    from hregnet_core.config import RegistrarConfig
    from hregnet_core.config import add_arguments as add_config_arguments

    # for overload and soak, which run the real node
    add_config_arguments(parser, RegistrarConfig, ["weights", "device", "num_points"])
    parser.add_argument("--points", type=int, default=120_000,
                        help="points per published cloud (overhead; default 120000)")
    parser.add_argument("--scans", type=int, default=None,
                        help="scans to run (overhead: 300, soak: 3000)")
    parser.add_argument("--duration-s", type=float, default=60.0, help="overload duration")
    parser.add_argument("--rate-factor", type=float, default=3.0,
                        help="overload publishing rate / processing rate")
    parser.add_argument("--frames", type=int, default=30, help="frames of the simulated drive")


def run(args) -> int:
    import rclpy

    rclpy.init()
    try:
        clouds = simulated_clouds(args.frames, args.points if args.mode == "overhead" else None)
        bench = {"overhead": bench_overhead, "overload": bench_overload, "soak": bench_soak}
        return bench[args.mode](args, clouds)
    finally:
        rclpy.try_shutdown()


def simulated_clouds(frames: int, num_points: int | None):
    """PointCloud2 of a simulated drive, ``num_points`` each when given (rows repeated)."""
    from hregnet_core.simulator import Simulator
    from hregnet_ros.node.pointcloud2 import xyz_to_cloud

    clouds = []
    for points, _ in Simulator(seed=0, frames=frames).drive():
        if num_points is not None:
            points = points[np.arange(num_points) % len(points)]
        clouds.append(xyz_to_cloud(points, frame_id=LIDAR_FRAME))
    return clouds


def back_and_forth(clouds, index: int):
    """Scan ``index`` of the drive played forwards, backwards, forwards...: a cloud stamped."""
    from hregnet_ros.harness.client import to_time

    period = 2 * len(clouds) - 2
    cloud = clouds[min(index % period, period - index % period)]
    cloud.header.stamp = to_time(START_S + index * FRAME_PERIOD_S)
    return cloud


def _verdict(name: str, ok: bool, detail: str) -> bool:
    print(f"  {'PASS' if ok else 'FAIL'}  {name}: {detail}")
    return ok


def _percentiles(values_ms) -> str:
    """One line of ``latency_summary``: median, p95 and max."""
    from hregnet_core.metrics import latency_summary

    s = latency_summary(values_ms)
    return f"median {s['p50']:.2f} ms, p95 {s['p95']:.2f} ms, max {s['max']:.2f} ms"


# --- overhead ------------------------------------------------------------------------------
@dataclass
class _Identity:
    transform: np.ndarray
    confidence: float = 1.0


class InstantRegistrar:
    """A registrar that costs nothing: what remains of a scan's time is the node's own."""

    device, weights_description = "cpu", "none (instant registrar)"

    def extract(self, points):
        """No features: None for any points."""
        return None

    def register(self, source, target):
        """The identity [4, 4], whatever the scans."""
        return _Identity(np.eye(4))


def bench_overhead(args, clouds) -> int:
    """Per scan: decode + odometry bookkeeping + publish, by the node's own code path."""
    from rclpy.parameter import Parameter
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import PointCloud2

    from hregnet_core.runtime import keep_freed_memory
    from hregnet_ros.node.pointcloud2 import cloud_to_xyz
    from hregnet_ros.node.registration_node import RegistrationNode

    scans = args.scans or 300
    keep_freed_memory()  # as registration_node's main() does
    node = RegistrationNode(registrar=InstantRegistrar(), parameter_overrides=[
        Parameter("base_frame", value=LIDAR_FRAME)])
    total_ms, decode_ms, transport_ms = [], [], []
    try:
        for i in range(scans):
            cloud = back_and_forth(clouds, i)
            start = time.perf_counter()
            node.process_cloud(cloud, time.monotonic())
            total_ms.append((time.perf_counter() - start) * 1e3)
            start = time.perf_counter()
            cloud_to_xyz(cloud)
            decode_ms.append((time.perf_counter() - start) * 1e3)
            wire = serialize_message(cloud)
            start = time.perf_counter()
            deserialize_message(wire, PointCloud2)
            transport_ms.append((time.perf_counter() - start) * 1e3)
    finally:
        node.stop()
        node.destroy_node()
    warm = slice(min(10, scans // 10), None)
    print(f"registration_node overhead per scan of {args.points} points ({scans} scans, "
          f"instant registrar, first {warm.start} left out)")
    print(f"  decode + odometry + publish: {_percentiles(total_ms[warm])}")
    print(f"    of which PointCloud2 decoding: {_percentiles(decode_ms[warm])}")
    print(f"  not node code, for reference: rclpy deserialisation before the callback: "
          f"{_percentiles(transport_ms[warm])}")
    p95 = float(np.percentile(total_ms[warm], 95))
    ok = _verdict("overhead", p95 <= OVERHEAD_TARGET_MS,
                  f"p95 {p95:.2f} ms (target <= {OVERHEAD_TARGET_MS} ms)")
    return 0 if ok else 1


# --- overload and soak: the installed node as a subprocess ----------------------------------
@contextlib.contextmanager
def running_node(args):
    """The installed registration_node and a NodeClient talking to it."""
    from hregnet_ros.harness.client import NodeClient, start_node

    # reliable: Fast DDS's default transports lose best-effort clouds of over ~1 MB between
    # processes (UDP fragments); drivers of big clouds need a tuned transport for sensor_data
    ros_args = ["-p", f"device:={args.device}", "-p", f"num_points:={args.num_points}",
                "-p", "qos:=reliable", *BASE_FRAME_ARGS]
    if args.weights:
        ros_args += ["-p", f"weights:={args.weights}"]
    with tempfile.NamedTemporaryFile("w+", prefix="registration_node_", suffix=".log") as log:
        proc = start_node(ros_args, log)
        client = NodeClient()
        try:
            client.wait(lambda: "ready:" in open(log.name).read() or proc.poll() is not None,
                        120.0, "the node's start-up line")
            if proc.poll() is not None:
                raise SystemExit(f"registration_node did not start:\n{open(log.name).read()}")
            client.wait_for_node()
            yield proc, client
        finally:
            client.close()
            proc.terminate()
            proc.wait(timeout=30)
            print(f"  node log: {sum(1 for _ in open(log.name))} lines, "
                  f"{open(log.name).read().count('WARN')} warnings")


def _closed_loop(client, clouds, first: int, count: int, published: set[float]) -> list[float]:
    """Publish scans one at a time, each after the last one's odometry: -> round trips in ms.

    Adds the stamps published to ``published``.
    """
    from hregnet_ros.harness.client import stamp_s

    round_trips_ms = []
    for i in range(first, first + count):
        cloud = back_and_forth(clouds, i)
        published.add(stamp_s(cloud))
        start = time.perf_counter()
        client.publish(cloud, wait_for_odom_s=120.0)
        round_trips_ms.append((time.perf_counter() - start) * 1e3)
    return round_trips_ms


def _poses_consistent(client, published_stamps: set[float]) -> tuple[bool, str]:
    from hregnet_ros.bags.messages import odometry_pose
    from hregnet_ros.harness.client import stamp_s

    stamps = [stamp_s(m) for m in client.odom]
    finite = all(np.isfinite(odometry_pose(m)).all() and np.isfinite(m.pose.covariance).all()
                 for m in client.odom)
    known = set(stamps) <= published_stamps
    ordered = all(a < b for a, b in zip(stamps, stamps[1:]))
    return finite and known and ordered, (f"{len(stamps)} poses: finite {finite}, each the stamp "
                                          f"of a published cloud {known}, increasing {ordered}")


def _usage_verdicts(samples: list[dict[str, float]], before_mb: float) -> list[bool]:
    """Growth between the first and the last sixth of ``samples``, by medians: RSS jitters
    with the clouds in flight, and DDS starts a short-lived thread now and then."""
    window = max(1, len(samples) // 6)
    first, last = samples[:window], samples[-window:]
    first_mb = float(np.median([u["rss_mb"] for u in first]))
    last_mb = float(np.median([u["rss_mb"] for u in last]))
    peak_mb = max(u["rss_mb"] for u in samples)
    print(f"  RSS {before_mb:.0f} MB before; median {first_mb:.0f} MB over the first "
          f"{window} samples, {last_mb:.0f} MB over the last {window}; peak {peak_mb:.0f} MB")
    return [
        _verdict("memory", last_mb - first_mb < MEMORY_GROWTH_LIMIT_MB,
                 f"RSS grew {last_mb - first_mb:+.1f} MB (limit {MEMORY_GROWTH_LIMIT_MB:g} MB)"),
        *(_verdict(name, np.median([u[key] for u in last]) <= max(u[key] for u in first),
                   f"{max(u[key] for u in first)} early, {np.median([u[key] for u in last]):g} "
                   f"late (median), {max(u[key] for u in samples)} at most")
          for name, key in (("threads", "threads"), ("file handles", "fds"))),
    ]


def bench_overload(args, clouds) -> int:
    """Publish clouds faster than the node processes them; -> 1 if a check fails, else 0."""
    from hregnet_ros.harness.client import process_usage, stamp_s

    print(f"registration_node overload: {args.rate_factor:g}x the processing rate for "
          f"{args.duration_s:g} s (num_points {args.num_points}, device {args.device})")
    with running_node(args) as (proc, client):
        published: set[float] = set()
        period_ms = float(np.median(_closed_loop(client, clouds, 0, 8, published)[3:]))
        rate_hz = args.rate_factor * 1e3 / period_ms
        before, before_mb, usage = client.status_values(), process_usage(proc.pid)["rss_mb"], []
        print(f"  processing: {period_ms:.0f} ms per scan -> publishing at {rate_hz:.1f} Hz")
        i, start = 8, time.monotonic()
        next_sample = start + 1.0
        while time.monotonic() - start < args.duration_s:
            cloud = back_and_forth(clouds, i)
            client.publish(cloud, wait_for_odom_s=None)
            published.add(stamp_s(cloud))
            i += 1
            if time.monotonic() >= next_sample:
                usage.append(process_usage(proc.pid))
                next_sample += 1.0
                if len(usage) % 10 == 0:
                    print(f"    {len(usage):4d} s: RSS {usage[-1]['rss_mb']:.0f} MB, threads "
                          f"{usage[-1]['threads']}, fds {usage[-1]['fds']}", flush=True)
            time.sleep(max(0.0, start + (i - 8) / rate_hz - time.monotonic()))
        time.sleep(3 * period_ms / 1e3)  # let the last one through
        after = client.status_values()
        consistent, detail = _poses_consistent(client, published)
    counts = {k: int(after[k]) - int(before[k]) for k in ("received", "processed", "dropped",
                                                          "bad_clouds", "errors")}
    latency_max_ms = float(after["latency_ms_max"])
    print(f"  published {i - 8}, node: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    print(f"  latency (arrival -> publication, last 100 scans): mean {after['latency_ms_mean']} ms,"
          f" max {latency_max_ms:.0f} ms")
    checks = [
        *_usage_verdicts(usage, before_mb),
        _verdict("latency", latency_max_ms < 3 * period_ms,
                 f"max {latency_max_ms:.0f} ms (bound: 3 processing periods, "
                 f"{3 * period_ms:.0f} ms)"),
        _verdict("drops counted", counts["dropped"] > 0 and counts["received"] ==
                 counts["processed"] + counts["dropped"] + counts["bad_clouds"],
                 f"{counts['dropped']} dropped; received = processed + dropped + bad"),
        _verdict("poses", consistent, detail),
    ]
    return 0 if all(checks) else 1


def bench_soak(args, clouds) -> int:
    """Scans one at a time, memory, threads and fds sampled; -> 1 if a check fails, else 0."""
    from hregnet_ros.harness.client import process_usage

    scans = args.scans or 3000
    warm_up = min(100, scans // 10)
    print(f"registration_node soak: {scans} scans one at a time (num_points {args.num_points}, "
          f"device {args.device}); usage sampled every 10 scans after {warm_up} warm-up scans")
    published: set[float] = set()
    with running_node(args) as (proc, client):
        round_trips_ms = _closed_loop(client, clouds, 0, warm_up, published)
        before_mb, usage = process_usage(proc.pid)["rss_mb"], []
        for first in range(warm_up, scans, 10):
            round_trips_ms += _closed_loop(client, clouds, first, min(10, scans - first),
                                           published)
            usage.append(process_usage(proc.pid))
            if len(usage) % 20 == 0:
                print(f"    {first + 10:5d} scans: RSS {usage[-1]['rss_mb']:.0f} MB, threads "
                      f"{usage[-1]['threads']}, fds {usage[-1]['fds']}", flush=True)
        consistent, detail = _poses_consistent(client, published)
        processed = len(client.odom)
    print(f"  scan round trip: {_percentiles(round_trips_ms)}")
    checks = [
        *_usage_verdicts(usage, before_mb),
        _verdict("poses", consistent and processed == scans, detail),
    ]
    return 0 if all(checks) else 1

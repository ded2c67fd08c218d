"""The registration node's parameters: one typed dataclass, the single source of truth.

Every field is a ROS parameter of the same name, declared with its default, description
and range; ``config/registration_node.yaml`` mirrors the defaults (a test keeps the two
from drifting). A parameter the node can apply while it runs is marked ``runtime``; every
other one is read-only, since the registrar, the odometry and the topics are built from it
when the node is configured (at start-up with ``autostart``). Units follow REP 103: metres,
radians, seconds.
"""
from __future__ import annotations

import math
import textwrap
from dataclasses import dataclass, field, fields, replace

import numpy as np

from hregnet_core.config import DEVICES, PRECISIONS, RegistrarConfig
from hregnet_core.deskew import DESKEW_MODES, SPINS
from hregnet_core.odometry import PlausibilityLimits, VerificationLimits
from hregnet_core.refinement import REFINEMENTS

QOS_PROFILES = ("sensor_data", "reliable")
SCHEDULES = ("online", "lockstep")

# The core's defaults are the node's too: each is written once, in its dataclass
REGISTRAR = RegistrarConfig()
LIMITS = PlausibilityLimits()
VERIFICATION = VerificationLimits()
HUGE = 1e9  # the upper end of a range that only needs a lower one
RESTART_PERIODS = 3  # a step back in stamps of more scan periods than this restarts the odometry


def _param(default, description: str, *, range_: tuple | None = None, runtime: bool = False):
    """A field with its parameter's description, range (from, to) and run-time changeability."""
    metadata = {"description": description, "range": range_, "runtime": runtime}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=metadata)
    return field(default=default, metadata=metadata)


def _registrar_param(name: str, **kwargs):
    """A parameter that is RegistrarConfig's field ``name``: its default and its help."""
    help_ = next(f.metadata["help"] for f in fields(RegistrarConfig) if f.name == name)
    return _param(getattr(REGISTRAR, name), help_, **kwargs)


@dataclass
class NodeConfig:
    """Parameters of ``registration_node`` with their defaults."""

    autostart: bool = _param(True, "true: the node configures and activates itself at "
                                   "start-up (ros2 run) | false: it waits unconfigured for a "
                                   "lifecycle manager (nav2's lifecycle_manager) to configure "
                                   "and activate it through ~/change_state")
    schedule: str = _param("online", "online: every scan's pose from the front end (GICP "
                                     "against the previous scan) at once, the network's "
                                     "frame-gap constraint fused in when it arrives, from a "
                                     "process of its own (network_process) | lockstep: "
                                     "every scan waits for its frame-gap registration "
                                     "(offline evaluation; always so with refinement none)")
    network_process: bool = _param(True, "With schedule online, the network runs in a process "
                                         "of its own, at a lower priority (false: on a thread "
                                         "of the node's, where it and the front end wait for "
                                         "each other's Python)")
    threads: int = _registrar_param("threads", range_=(0, 1024))
    online_detector_neighbours: float = _registrar_param("online_detector_neighbours",
                                                         range_=(0.01, 1.0))
    frame_gap: int = _param(10, "Scan k is registered against scan k - frame_gap (HRegNet's "
                                "KITTI protocol: 10)", range_=(1, 1000))
    weights: str = _registrar_param("weights")
    device: str = _registrar_param("device")
    precision: str = _param(REGISTRAR.matcher_precision, "Network MLPs, the feature "
                                                         "extractor's and the matchers': auto "
                                                         "(bfloat16 where the CPU or GPU runs "
                                                         "it natively, else float32) | float32 "
                                                         "(exact) | bfloat16")
    num_points: int = _registrar_param("num_points", range_=(1, 1 << 20))
    voxel_size: float = _registrar_param("voxel_size", range_=(0.0, 100.0))
    min_range: float = _registrar_param("min_range", range_=(0.0, HUGE))
    max_range: float = _registrar_param("max_range", range_=(0.0, HUGE))
    coarse_robust_m: float = _registrar_param("coarse_robust_m", range_=(0.0, HUGE))
    fine_robust_m: float = _registrar_param("fine_robust_m", range_=(0.0, HUGE))
    coarse_hypotheses: int = _registrar_param("coarse_hypotheses", range_=(0, 1 << 20))
    plane_m: float = _registrar_param("plane_m", range_=(0.0, HUGE))
    solve_revolution: bool = _registrar_param("solve_revolution")
    layer1_keypoints: int = _registrar_param("layer1_keypoints", range_=(1024, 1 << 20))
    retry_below_overlap: float = _registrar_param("retry_below_overlap", range_=(0.0, 1.0))
    retry_along_m: list = _registrar_param("retry_along_m")
    retry_turns: list = _param([math.radians(d) for d in REGISTRAR.retry_turns_deg],
                               "Then the source's turns about z that a retry tries, rad")
    retry_shifts_m: list = _registrar_param("retry_shifts_m")
    retry_budget_ms: float = _param(0.0, "The time a registration may spend on retries, ms: a "
                                         "retry starts only while the time spent retrying plus "
                                         "the longest retry so far fits in it | 0: one scan "
                                         "period, from the clouds' stamps", range_=(0.0, HUGE))
    odom_frame: str = _param("odom", "Frame of the published poses (REP 105)")
    base_frame: str = _param("base_link", "Frame whose pose is published (child frame)")
    lidar_frame: str = _param("", "Expected header.frame_id of the clouds; empty = the first "
                                  "cloud's frame_id. Clouds from another frame are skipped")
    base_to_lidar: list = _param([0.0] * 6, "Pose of the LiDAR in base_frame: x y z (m) roll "
                                            "pitch yaw (rad). All zero: looked up in TF "
                                            "(/tf_static and /tf, between any two frames of "
                                            "the tree) at the first scan and after each reset; "
                                            "any other value overrides TF")
    mount_timeout_s: float = _param(5.0, "While TF has no base_frame -> the clouds' frame "
                                         "(and base_to_lidar is all zero), scans are skipped "
                                         "for up to this long, then the identity is used, with "
                                         "a warning; 0 = wait forever, s",
                                    range_=(0.0, HUGE))
    initial_pose: list = _param([0.0] * 6, "Pose of base_frame in odom_frame at the first scan: "
                                           "x y z (m) roll pitch yaw (rad)")
    publish_tf: bool = _param(True, "Broadcast odom_frame -> base_frame on /tf (needs tf2_msgs)")
    publish_keypoints: bool = _param(True, "Publish ~/keypoints (PointCloud2 in the LiDAR "
                                           "frame): the network's layer-1 keypoints of each "
                                           "scan, with each one's sigma (detector uncertainty; "
                                           "lower is more salient); built only while subscribed")
    publish_registered_scan: bool = _param(True, "Publish ~/registered_scan (PointCloud2 in "
                                                 "odom_frame): the scan as registered (GICP's "
                                                 "voxelised cloud, or the network input), "
                                                 "moved by its pose; built only while "
                                                 "subscribed")
    invert_tf: bool = _param(False, "Broadcast base_frame -> odom_frame instead (when odom_frame "
                                    "already has a parent); the odom topic is unchanged",
                             runtime=True)
    position_covariance: float = _param(0.01, "Variance of x, y, z added to a refined "
                                              "registration's own covariance (the whole "
                                              "variance without refinement), m^2",
                                        range_=(0.0, HUGE), runtime=True)
    orientation_covariance: float = _param(0.001, "The same for roll, pitch, yaw, rad^2",
                                           range_=(0.0, HUGE), runtime=True)
    twist_covariance: list = _param([0.001, 0.0001], "Variances added to the twist's linear "
                                                     "(m/s)^2 and angular (rad/s)^2 components, "
                                                     "over the consecutive registration's own "
                                                     "covariance divided by dt^2",
                                    runtime=True)
    fallback_covariance_scale: float = _param(100.0, "Covariance multiplier for poses from the "
                                                     "constant-velocity fallback",
                                              range_=(1.0, HUGE), runtime=True)
    qos: str = _param("sensor_data", "Subscription QoS: sensor_data (best effort, keep last 5: "
                                     "matches every publisher, e.g. drivers and ros2 bag play of "
                                     "their recordings, which offers the QoS in the bag's "
                                     "metadata) | reliable (no loss, but matches only reliable "
                                     "publishers)")
    loop_reset_s: float = _param(3.0, "A cloud stamped before the last scan is dropped (out of "
                                      f"order) unless it is more than {RESTART_PERIODS} scan "
                                      "periods or this "
                                      "before it, or such clouds have kept coming for longer "
                                      "than this: then the odometry restarts (a looping bag, a "
                                      "clock set back; so does ROS time going back), s",
                                 range_=(0.0, HUGE), runtime=True)
    stale_input_s: float = _param(2.0, "Diagnostics WARN when no cloud arrived for this long, s; "
                                       "0 = never", range_=(0.0, HUGE), runtime=True)
    error_after_failures: int = _param(5, "Diagnostics ERROR once this many scans in a row fell "
                                          "back or failed; 0 = never", range_=(0, 1 << 30),
                                       runtime=True)
    hardware_id: str = _param("", "hardware_id of the diagnostics; empty = the LiDAR frame")
    max_speed: float = _param(LIMITS.max_speed_mps, "Registrations implying a faster motion are "
                                                    "rejected, m/s", range_=(0.0, HUGE),
                              runtime=True)
    max_yaw_rate: float = _param(LIMITS.max_yaw_rate_radps, "Registrations implying a faster "
                                                            "rotation are rejected, rad/s",
                                 range_=(0.0, HUGE), runtime=True)
    min_confidence: float = _param(LIMITS.min_confidence, "Registrations with a lower mean "
                                                          "matching confidence (0..1) are "
                                                          "rejected", range_=(0.0, 1.0),
                                   runtime=True)
    min_observability: float = _param(LIMITS.min_observability, "Scans whose surface normals "
                                      "constrain translation less (lambda_min / lambda_max, 0..1; "
                                      "a tunnel or an empty field: ~0) are not registered; "
                                      "0 = never", range_=(0.0, 1.0), runtime=True)

    deskew: str = _registrar_param("deskew")
    deskew_spin: str = _registrar_param("deskew_spin")
    deskew_start: float = _param(math.radians(REGISTRAR.deskew_start_deg),
                                 "With deskew azimuth, the azimuth where a revolution starts, "
                                 "rad (x forward, y left; KITTI's HDL-64E: pi, behind)")
    refinement: str = _param(REGISTRAR.refinement, "gicp: every registration refined by GICP "
                                                   "from the network's pose and a "
                                                   "constant-velocity prior, verified, and "
                                                   "linked to the previous scan | none: the "
                                                   "network alone (the paper), chained at "
                                                   "frame_gap")
    min_fitness: float = _param(VERIFICATION.min_fitness, "Refined registrations whose GICP "
                                                          "inlier share (0..1) is lower are "
                                                          "gated", range_=(0.0, 1.0),
                                runtime=True)
    max_disagreement_m: float = _param(VERIFICATION.max_disagreement_m, "The consecutive and "
                                       "the frame-gap estimate of a pose agree (and are fused) "
                                       "within this distance, m", range_=(0.0, HUGE),
                                       runtime=True)
    max_disagreement_rad: float = _param(VERIFICATION.max_disagreement_rad, "... and within "
                                         "this rotation, rad", range_=(0.0, math.pi),
                                         runtime=True)

    def validate(self) -> None:
        """Raise ValueError (one line) naming the first parameter with an impossible value."""
        checks = [
            (self.frame_gap >= 1, "frame_gap must be at least 1"),
            (self.device in DEVICES, f"device must be one of {', '.join(DEVICES)}"),
            (self.precision in PRECISIONS, f"precision must be one of {', '.join(PRECISIONS)}"),
            (self.refinement in REFINEMENTS,
             f"refinement must be one of {', '.join(REFINEMENTS)}"),
            (self.qos in QOS_PROFILES, f"qos must be one of {', '.join(QOS_PROFILES)}"),
            (self.schedule in SCHEDULES, f"schedule must be one of {', '.join(SCHEDULES)}"),
            (self.deskew in DESKEW_MODES, f"deskew must be one of {', '.join(DESKEW_MODES)}"),
            (self.deskew_spin in SPINS, f"deskew_spin must be one of {', '.join(SPINS)}"),
            (math.isfinite(self.deskew_start), "deskew_start must be finite"),
            (self.threads >= 0, "threads must not be negative"),
            (0 <= self.min_range < self.max_range, "need 0 <= min_range < max_range"),
            (self.voxel_size >= 0, "voxel_size must not be negative"),
            (len(self.base_to_lidar) == 6, "base_to_lidar needs 6 numbers: x y z roll pitch yaw"),
            (all(map(math.isfinite, [*self.retry_along_m, *self.retry_turns,
                                     *self.retry_shifts_m])),
             "retry_along_m, retry_turns and retry_shifts_m must be finite"),
            (math.isfinite(self.retry_budget_ms) and self.retry_budget_ms >= 0,
             "retry_budget_ms must be finite and not negative"),
            (len(self.initial_pose) == 6, "initial_pose needs 6 numbers: x y z roll pitch yaw"),
            (all(map(math.isfinite, [*self.base_to_lidar, *self.initial_pose])),
             "base_to_lidar and initial_pose must be finite"),
            (len(self.twist_covariance) == 2
             and all(math.isfinite(v) and v >= 0 for v in self.twist_covariance),
             "twist_covariance needs 2 finite variances, not negative: linear angular"),
            (self.position_covariance >= 0 and self.orientation_covariance >= 0,
             "covariances must not be negative"),
            (self.fallback_covariance_scale >= 1, "fallback_covariance_scale must be >= 1"),
            (self.loop_reset_s >= 0, "loop_reset_s must not be negative"),
            (self.mount_timeout_s >= 0, "mount_timeout_s must not be negative"),
            (self.stale_input_s >= 0, "stale_input_s must not be negative"),
            (self.error_after_failures >= 0, "error_after_failures must not be negative"),
            (self.max_speed > 0 and self.max_yaw_rate > 0,
             "max_speed and max_yaw_rate must be > 0"),
            (0 <= self.min_observability <= 1, "min_observability must be in 0..1"),
            (bool(self.odom_frame) and bool(self.base_frame),
             "odom_frame and base_frame must be set"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)


def pose_matrix(xyz_rpy) -> np.ndarray:
    """Pose [4, 4] of x y z (m) roll pitch yaw (rad) (rotation R = Rz(yaw) Ry(pitch) Rx(roll))."""
    from scipy.spatial.transform import Rotation

    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_euler("xyz", xyz_rpy[3:]).as_matrix()
    matrix[:3, 3] = xyz_rpy[:3]
    return matrix


def quaternion_pose(position, orientation) -> np.ndarray:
    """Pose [4, 4] of a message's position/translation (x, y, z) and orientation/rotation
    quaternion (x, y, z, w): a geometry_msgs Pose or Transform, ROS's or rosbags'."""
    from scipy.spatial.transform import Rotation

    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_quat([orientation.x, orientation.y, orientation.z,
                                         orientation.w]).as_matrix()
    matrix[:3, 3] = position.x, position.y, position.z
    return matrix


def plausibility_limits(config: NodeConfig) -> PlausibilityLimits:
    """The odometry's plausibility limits from the node's parameters."""
    return PlausibilityLimits(min_confidence=config.min_confidence,
                              max_speed_mps=config.max_speed,
                              max_yaw_rate_radps=config.max_yaw_rate,
                              min_observability=config.min_observability)


def verification_limits(config: NodeConfig) -> VerificationLimits:
    """The odometry's verification limits from the node's parameters."""
    return replace(VERIFICATION, min_fitness=config.min_fitness,
                   max_disagreement_m=config.max_disagreement_m,
                   max_disagreement_rad=config.max_disagreement_rad)


# A word parameter whose words ROS reads as booleans (``-p deskew:=off`` and an unquoted
# ``deskew: off`` in YAML are false): the boolean stands for its word
BOOLEAN_WORDS = {"deskew": {False: "off", True: "auto"}}


def parameter_descriptor(f):
    """The ParameterDescriptor of a NodeConfig field: description, range, read-only."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    descriptor = ParameterDescriptor(description=f.metadata["description"],
                                     read_only=not f.metadata["runtime"],
                                     dynamic_typing=f.name in BOOLEAN_WORDS)
    if f.metadata["range"] is not None:
        low, high = f.metadata["range"]
        if f.type == "int":
            descriptor.integer_range = [IntegerRange(from_value=low, to_value=high, step=1)]
        else:
            descriptor.floating_point_range = [FloatingPointRange(from_value=low, to_value=high)]
    return descriptor


def declare_parameters(node) -> None:
    """Declare every NodeConfig field on an rclpy node, with its default and descriptor.

    Raises ValueError (one line) for a given value of the wrong type or outside its range.
    """
    from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException

    defaults = NodeConfig()
    for f in fields(NodeConfig):
        default = getattr(defaults, f.name)
        try:
            node.declare_parameter(f.name, default, parameter_descriptor(f))
        except InvalidParameterTypeException:
            raise ValueError(f"parameter '{f.name}' has the wrong type: expected a value like "
                             f"{default!r}") from None
        except InvalidParameterValueException:
            low, high = f.metadata["range"]
            raise ValueError(f"parameter '{f.name}' is outside its range {low}..{high}") from None


def node_config(node) -> NodeConfig:
    """The values of an rclpy node's declared parameters now, validated.

    Raises ValueError (one line) naming the first parameter with an impossible value.
    """
    defaults, values = NodeConfig(), {}
    for f in fields(NodeConfig):
        value = node.get_parameter(f.name).value
        values[f.name] = list(value) if isinstance(getattr(defaults, f.name), list) else value
        if isinstance(value, bool) and f.name in BOOLEAN_WORDS:
            values[f.name] = BOOLEAN_WORDS[f.name][value]
    config = NodeConfig(**values)
    config.validate()
    return config


def updated(config: NodeConfig, parameters) -> NodeConfig:
    """``config`` with rclpy ``parameters`` of its fields applied (others ignored), validated.

    Raises ValueError (one line) when the result is impossible.
    """
    names = {f.name for f in fields(NodeConfig)}
    changes = {p.name: p.value for p in parameters if p.name in names}
    new = replace(config, **changes)
    new.validate()
    return new


def registrar_config(config: NodeConfig) -> RegistrarConfig:
    """The Registrar's settings from the node's parameters."""
    return replace(REGISTRAR, weights=config.weights, device=config.device,
                   num_points=config.num_points, voxel_size=config.voxel_size,
                   min_range=config.min_range, max_range=config.max_range,
                   matcher_precision=config.precision, feature_precision=config.precision,
                   coarse_robust_m=config.coarse_robust_m,
                   coarse_hypotheses=config.coarse_hypotheses, fine_robust_m=config.fine_robust_m,
                   plane_m=config.plane_m, solve_revolution=config.solve_revolution,
                   deskew=config.deskew, deskew_spin=config.deskew_spin,
                   deskew_start_deg=math.degrees(config.deskew_start),
                   layer1_keypoints=config.layer1_keypoints,
                   retry_below_overlap=config.retry_below_overlap,
                   retry_along_m=list(config.retry_along_m),
                   retry_turns_deg=[math.degrees(r) for r in config.retry_turns],
                   retry_shifts_m=list(config.retry_shifts_m),
                   retry_budget_ms=config.retry_budget_ms,
                   threads=config.threads, refinement=config.refinement,
                   online_detector_neighbours=config.online_detector_neighbours)


YAML_HEADER = """\
# registration_node parameters with their defaults, written from hregnet_ros/node/config.py by
# render_yaml() (test_node_config.py keeps the two equal). '/**' matches the node under any
# name or namespace. Use: ros2 run hregnet_ros registration_node
#   --ros-args --params-file config/registration_node.yaml
/**:
  ros__parameters:
"""


def render_yaml() -> str:
    """``config/registration_node.yaml``: every parameter, its description and default."""
    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return f'"{v}"'
        if isinstance(v, list):
            return "[" + ", ".join(repr(float(x)) for x in v) + "]"
        return repr(v)

    lines = [YAML_HEADER.rstrip("\n")]
    defaults = NodeConfig()
    for f in fields(NodeConfig):
        comment = f.metadata["description"] + ("" if f.metadata["runtime"] else " (read-only)")
        lines += textwrap.wrap(comment, 100, initial_indent="    # ", subsequent_indent="    # ",
                               break_on_hyphens=False)
        lines.append(f"    {f.name}: {value(getattr(defaults, f.name))}")
    return "\n".join(lines) + "\n"

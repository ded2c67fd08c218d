"""The registration node's parameters: one typed dataclass, the single source of truth.

Every field is a ROS parameter of the same name, declared with its default, description
and range; ``config/registration_node.yaml`` mirrors the defaults (a test keeps the two
from drifting). The registrar's settings are RegistrarConfig's own fields, with its
defaults, help and ranges (``REGISTRAR_PARAMETERS``), and a group of them (``network_alone``)
is a group of parameters, ``network_alone.plane_m`` and so on (nested in the YAML). A
parameter the node can apply while it runs is marked ``runtime``; every other one is
read-only, since the registrar, the odometry and the topics are built from it when the node
is configured (at start-up with ``autostart``). Units follow REP 103: metres, radians,
seconds.
"""
from __future__ import annotations

import math
import textwrap
from dataclasses import dataclass, field, fields, is_dataclass, make_dataclass, replace
from typing import NamedTuple

import numpy as np

from hregnet_core.config import RegistrarConfig, check_setting
from hregnet_core.odometry import PlausibilityLimits, VerificationLimits

QOS_PROFILES = ("sensor_data", "reliable")
SCHEDULES = ("online", "lockstep")

# The core's defaults are the node's too: each is written once, in its dataclass
REGISTRAR = RegistrarConfig()
LIMITS = PlausibilityLimits()
VERIFICATION = VerificationLimits()
HUGE = 1e9  # the upper end of a range that only needs a lower one
RESTART_PERIODS = 3  # a step back in stamps of more scan periods than this restarts the odometry
# RegistrarConfig's fields that are the node's parameters of the same names; the others (the
# seed, the kNN and FPS backends, fuse, GICP's settings) keep RegistrarConfig's defaults
REGISTRAR_PARAMETERS = ("weights", "device", "num_points", "voxel_size", "min_range",
                        "max_range", "precision", "coarse_robust_m", "fine_robust_m",
                        "retry_below_overlap", "retry_along_m", "retry_turns", "retry_shifts_m",
                        "retry_budget_ms", "threads", "online_detector_neighbours",
                        "refinement", "network_alone", "deskew", "deskew_spin", "deskew_start")


def _param(default, description: str, *, range_: tuple | None = None, runtime: bool = False,
           choices: tuple | None = None):
    """A field with its parameter's description, range (from, to), choices and run-time
    changeability (``RegistrarConfig``'s metadata keys: ``check_setting`` checks both)."""
    metadata = {"description": description, "range": range_, "runtime": runtime,
                "choices": choices}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=metadata)
    if is_dataclass(default):  # a group of parameters (frozen)
        return field(default_factory=lambda: default, metadata=metadata)
    return field(default=default, metadata=metadata)


def _ros_range(range_: tuple | None) -> tuple | None:
    """A RegistrarConfig range as a parameter's: no upper bound is HUGE."""
    if range_ is None:
        return None
    low, high = range_
    return low, HUGE if high is None else high


def _registrar_fields() -> list[tuple]:
    """``(name, type, field)`` of each registrar parameter: RegistrarConfig's field, with its
    default, its help as the description and its range, read-only."""
    return [(f.name, f.type, _param(getattr(REGISTRAR, f.name), f.metadata["help"],
                                    range_=_ros_range(f.metadata.get("range"))))
            for f in fields(RegistrarConfig) if f.name in REGISTRAR_PARAMETERS]


RegistrarParameters = make_dataclass("RegistrarParameters", _registrar_fields())
RegistrarParameters.__doc__ = "RegistrarConfig's fields named in REGISTRAR_PARAMETERS."


@dataclass
class NodeConfig(RegistrarParameters):
    """Parameters of ``registration_node`` with their defaults: the registrar's
    (``RegistrarParameters``, first), then the node's own."""

    autostart: bool = _param(True, "true: the node configures and activates itself at "
                                   "start-up (ros2 run) | false: it waits unconfigured for a "
                                   "lifecycle manager (nav2's lifecycle_manager) to configure "
                                   "and activate it through ~/change_state")
    schedule: str = _param("online", "online: every scan's pose from the front end (GICP "
                                     "against the previous scan) at once, the network's "
                                     "frame-gap constraint fused in when it arrives, from a "
                                     "process of its own (network_process) | lockstep: "
                                     "every scan waits for its frame-gap registration "
                                     "(offline evaluation; always so without GICP: refinement "
                                     "none or paper)", choices=SCHEDULES)
    network_process: bool = _param(True, "With schedule online, the network runs in a process "
                                         "of its own, at a lower priority (false: on a thread "
                                         "of the node's, where it and the front end wait for "
                                         "each other's Python)")
    frame_gap: int = _param(10, "Scan k is registered against scan k - frame_gap (HRegNet's "
                                "KITTI protocol: 10)", range_=(1, 1000))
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
                                     "publishers)", choices=QOS_PROFILES)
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
        """Raise ValueError (one line) naming the first parameter with an impossible value:
        the node's own here (each one's choices and range by ``check_setting``, as the
        registrar's), the registrar's by ``RegistrarConfig.validate``."""
        for f in fields(NodeConfig):
            if f.name not in REGISTRAR_PARAMETERS:
                check_setting(f.name, f, getattr(self, f.name))
        checks = [
            (len(self.base_to_lidar) == 6, "base_to_lidar needs 6 numbers: x y z roll pitch yaw"),
            (len(self.initial_pose) == 6, "initial_pose needs 6 numbers: x y z roll pitch yaw"),
            (all(map(math.isfinite, [*self.base_to_lidar, *self.initial_pose])),
             "base_to_lidar and initial_pose must be finite"),
            (len(self.twist_covariance) == 2
             and all(math.isfinite(v) and v >= 0 for v in self.twist_covariance),
             "twist_covariance needs 2 finite variances, not negative: linear angular"),
            (self.max_speed > 0 and self.max_yaw_rate > 0,
             "max_speed and max_yaw_rate must be > 0"),
            (bool(self.odom_frame) and bool(self.base_frame),
             "odom_frame and base_frame must be set"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)
        registrar_config(self).validate()


class Parameter(NamedTuple):
    """One ROS parameter of the node: a NodeConfig field, or a member of a group of them."""

    name: str  # a group's member: "group.member"
    default: object
    description: str
    range: tuple | None  # (from, to)
    runtime: bool  # may change while the node runs
    integer: bool


def node_parameters() -> list[Parameter]:
    """Every parameter of the node, in NodeConfig's order, a group's members in the group's."""
    out, defaults = [], NodeConfig()
    for f in fields(NodeConfig):
        default = getattr(defaults, f.name)
        if is_dataclass(default):
            out += [Parameter(f"{f.name}.{m.name}", getattr(default, m.name), m.metadata["help"],
                              _ros_range(m.metadata.get("range")), False, m.type == "int")
                    for m in fields(default)]
        else:
            out.append(Parameter(f.name, default, f.metadata["description"], f.metadata["range"],
                                 f.metadata["runtime"], f.type == "int"))
    return out


def with_values(config: NodeConfig, values: dict) -> NodeConfig:
    """``config`` with the parameters ``values`` (name -> value; a group's member as
    ``group.member``) set."""
    own, groups = {}, {}
    for name, value in values.items():
        group, _, member = name.rpartition(".")
        if group:
            groups.setdefault(group, {})[member] = value
        else:
            own[name] = value
    return replace(config, **own, **{group: replace(getattr(config, group), **members)
                                     for group, members in groups.items()})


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


def parameter_descriptor(parameter: Parameter):
    """The ParameterDescriptor of a parameter: description, range, read-only."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    descriptor = ParameterDescriptor(description=parameter.description,
                                     read_only=not parameter.runtime,
                                     dynamic_typing=parameter.name in BOOLEAN_WORDS)
    if parameter.range is not None:
        low, high = parameter.range
        if parameter.integer:
            descriptor.integer_range = [IntegerRange(from_value=low, to_value=high, step=1)]
        else:
            descriptor.floating_point_range = [FloatingPointRange(from_value=low, to_value=high)]
    return descriptor


def declare_parameters(node) -> None:
    """Declare every parameter of the node on an rclpy node, with its default and descriptor.

    Raises ValueError (one line) for a given value of the wrong type or outside its range.
    """
    from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException

    for parameter in node_parameters():
        try:
            node.declare_parameter(parameter.name, parameter.default,
                                   parameter_descriptor(parameter))
        except InvalidParameterTypeException:
            raise ValueError(f"parameter '{parameter.name}' has the wrong type: expected a "
                             f"value like {parameter.default!r}") from None
        except InvalidParameterValueException:
            low, high = parameter.range
            raise ValueError(f"parameter '{parameter.name}' is outside its range "
                             f"{low}..{high}") from None


def node_config(node) -> NodeConfig:
    """The values of an rclpy node's declared parameters now, validated.

    Raises ValueError (one line) naming the first parameter with an impossible value.
    """
    values = {}
    for parameter in node_parameters():
        value = node.get_parameter(parameter.name).value
        if isinstance(parameter.default, list):
            value = list(value)
        if isinstance(value, bool) and parameter.name in BOOLEAN_WORDS:
            value = BOOLEAN_WORDS[parameter.name][value]
        values[parameter.name] = value
    config = with_values(NodeConfig(), values)
    config.validate()
    return config


def updated(config: NodeConfig, parameters) -> NodeConfig:
    """``config`` with rclpy ``parameters`` of the node applied (others ignored), validated.

    Raises ValueError (one line) when the result is impossible.
    """
    names = {parameter.name for parameter in node_parameters()}
    new = with_values(config, {p.name: p.value for p in parameters if p.name in names})
    new.validate()
    return new


def registrar_config(config: NodeConfig) -> RegistrarConfig:
    """The Registrar's settings: RegistrarConfig's defaults with the node's parameters of
    the same names (``REGISTRAR_PARAMETERS``)."""
    values = {name: getattr(config, name) for name in REGISTRAR_PARAMETERS}
    return replace(REGISTRAR, **{name: list(value) if isinstance(value, list) else value
                                 for name, value in values.items()})


YAML_HEADER = """\
# registration_node parameters with their defaults, written from hregnet_ros/node/config.py by
# render_yaml() (test_node_config.py keeps the two equal). '/**' matches the node under any
# name or namespace. Use: ros2 run hregnet_ros registration_node
#   --ros-args --params-file config/registration_node.yaml
/**:
  ros__parameters:
"""


def render_yaml() -> str:
    """``config/registration_node.yaml``: every parameter, its description and default; a
    group's members nested under the group's name."""
    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return f'"{v}"'
        if isinstance(v, list):
            return "[" + ", ".join(repr(float(x)) for x in v) + "]"
        return repr(v)

    def comment(text: str, indent: str) -> list[str]:
        return textwrap.wrap(text, 100, initial_indent=indent + "# ",
                             subsequent_indent=indent + "# ", break_on_hyphens=False)

    lines = [YAML_HEADER.rstrip("\n")]
    groups = {f.name: f.metadata["description"] for f in fields(NodeConfig)
              if is_dataclass(getattr(REGISTRAR, f.name, None))}
    group = ""
    for parameter in node_parameters():
        name = parameter.name
        if "." in name and name.split(".")[0] != group:
            group = name.split(".")[0]
            lines += comment(groups[group] + " (read-only)", "    ")
            lines.append(f"    {group}:")
        indent = "      " if "." in name else "    "
        lines += comment(parameter.description + ("" if parameter.runtime else " (read-only)"),
                         indent)
        lines.append(f"{indent}{name.rpartition('.')[2]}: {value(parameter.default)}")
    return "\n".join(lines) + "\n"

"""``registration_node``: PointCloud2 in, HRegNet frame-gap odometry out.

    points (sensor_msgs/PointCloud2) -> front end: decode -> odometry -> publish
        odom (nav_msgs/Odometry), transform (geometry_msgs/TransformStamped), /tf,
        ~/keypoints and ~/registered_scan (sensor_msgs/PointCloud2, for RViz and Foxglove)
    network thread (schedule online): the newest scan's frame-gap registration, fused in

The subscription callback only queues the cloud (online up to three wait, lockstep the
newest only; a cloud pushed out of the queue is dropped and counted); one worker thread
places each scan. With ``schedule: online`` (the default) that is the front end of
``OnlineOdometry`` (GICP against the previous scan, about 25 ms), and a second thread runs
the network on the newest scan whenever it is free; with ``lockstep`` every scan waits for
its frame-gap registration (``FrameGapOdometry``).

Bad clouds are skipped with a throttled warning, implausible registrations replaced by a
constant-velocity prediction with inflated covariance, and nothing non-finite is ever
published. ``~/reset`` clears the state; ``/diagnostics``
reports about once a second. The LiDAR's mount in the base frame is looked up in TF
(``static_tf``) at the first scan, and again after each reset, unless ``base_to_lidar``
overrides it; until TF has it, scans are skipped (for up to ``mount_timeout_s``).

It is a managed (lifecycle) node: with ``autostart`` (the default) it configures and
activates itself at start-up; with ``autostart: false`` a lifecycle manager drives it
through ``~/change_state`` (configure loads the weights and warms up, activate subscribes).
"""
from __future__ import annotations

import re
import signal
import sys
import threading
import time
from collections import deque
from functools import partial
from operator import methodcaller

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TransformStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType, JumpThreshold
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from hregnet_core.errors import HRegNetError
from hregnet_core.network_worker import LocalNetwork, NetworkProcess
from hregnet_core.odometry import FrameGapOdometry, OdometryStep
from hregnet_core.online import HELD_GAPS, OnlineOdometry
from hregnet_core.runtime import keep_freed_memory
from hregnet_ros.node.config import (
    RESTART_PERIODS,
    NodeConfig,
    declare_parameters,
    node_config,
    plausibility_limits,
    pose_matrix,
    registrar_config,
    updated,
    verification_limits,
)
from hregnet_ros.node.dds import use_large_cloud_transport
from hregnet_ros.node.messages import (
    KEYPOINT_FIELDS,
    keypoints_message,
    odometry_message,
    registered_scan_message,
    transform_message,
)
from hregnet_ros.node.pointcloud2 import cloud_to_points, float32_cloud
from hregnet_ros.node.static_tf import same_mount, transform_lookup
from hregnet_ros.node.status import NodeStatus, effective_settings, status_name

NODE_NAME = "registration_node"
WARN_PERIOD_S = 5.0
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
SPIN_WAIT_S = 0.1
QUEUED_SCANS = 3  # online: clouds that may wait for the front end (see _on_cloud)


class StartupError(Exception):
    """The node cannot start (bad parameter, weights or device): one line for the user."""


class RegistrationNode(LifecycleNode):
    """The ROS 2 node, a managed one. ``registrar`` defaults to a Registrar built from the
    parameters.

    With ``autostart`` (the default) the constructor configures and activates it, and raises
    StartupError (or what else went wrong) when it cannot. Otherwise it waits unconfigured for
    a lifecycle manager: configure builds and warms up the registrar (and the network
    process) and makes the topics, activate subscribes to the clouds, deactivate unsubscribes
    (the odometry and the warm network stay), cleanup and shutdown undo configure.
    """

    def __init__(self, registrar=None, **node_kwargs):
        super().__init__(NODE_NAME, **node_kwargs)
        self._given_registrar = registrar  # configure's, every time
        self._slot = threading.Condition()   # the newest unprocessed cloud
        # clouds not yet placed, oldest first, with their arrival time: online a cloud waits
        # behind up to QUEUED_SCANS - 1 others (a front end slower than one period now and
        # then catches up, and every scan is placed); lockstep the newest only
        self._pending: deque[tuple[PointCloud2, float]] = deque()
        self._stopping = False
        self._started = threading.Event()  # the worker threads may take clouds
        self._state_lock = threading.Lock()  # odometry state: worker vs ~/reset, transitions
        self._active = False  # scans are placed and published (under the state lock)
        self._worker = self._front = self.network = self._time_jump = None
        self.subscription = None
        self._undo: list = []  # what destroys configure's entities, in the order made
        self._configure_error: Exception | None = None
        try:
            try:
                declare_parameters(self)
            except ValueError as exc:
                raise StartupError(str(exc)) from None
            self.autostart = self.get_parameter("autostart").value
            if self.autostart:
                self._configure_and_activate()
        except BaseException:
            # whatever was started goes now: the threads and the network process, then the
            # node's DDS entities, before the context shuts down (at interpreter exit their
            # teardown can hang)
            self.stop()
            self.destroy_node()
            raise

    def _configure_and_activate(self) -> None:
        """Configure and activate now, as a lifecycle manager would; raise what configure
        failed with."""
        if self.trigger_configure() != TransitionCallbackReturn.SUCCESS:
            raise self._configure_error
        if self.trigger_activate() != TransitionCallbackReturn.SUCCESS:
            raise StartupError("the node failed to activate")

    # --- lifecycle transitions (executor thread; the constructor's with autostart) -----
    def on_configure(self, state) -> TransitionCallbackReturn:
        """Read the parameters, build and warm up the registrar, make the topics, the service
        and the timers. A failure leaves nothing behind: configure may be tried again."""
        try:
            self._configure()
        except Exception as exc:  # with autostart the constructor raises it
            self._tear_down()
            self._configure_error = exc
            if not self.autostart:
                self.get_logger().error(f"configure failed: {exc}")
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state) -> TransitionCallbackReturn:
        """Publish, then subscribe to the clouds: each one's scan is placed from now on."""
        config = self.config
        with self._state_lock:
            self._active = True
            # the times waited for the mount and dropped late clouds start anew
            self._mount_wait_since_s = self._dropping_since_s = None
        result = super().on_activate(state)  # the lifecycle publishers publish from here on
        qos = qos_profile_sensor_data if config.qos == "sensor_data" else QoSProfile(
            depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.subscription = self.create_subscription(PointCloud2, "points", self._on_cloud, qos)
        self.get_logger().info(
            f"ready: {self.subscription.topic_name} ({config.qos}) -> "
            f"{self.odom_pub.topic_name}, {self.transform_pub.topic_name}"
            f"{', /tf' if self.tf_pub else ''}")
        return result

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        """Unsubscribe and drop the clouds that wait (counted); the odometry's state and the
        warm network stay, and the next activate goes on from them."""
        self._unsubscribe()
        self.get_logger().info("inactive: clouds are no longer taken; activate to go on")
        return super().on_deactivate(state)

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        """Undo configure: the threads, the network process and the topics go."""
        self._tear_down()
        self.get_logger().info("unconfigured: the threads and the network have stopped; "
                               "configure to start again")
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        """From any state: as deactivate (when active) and cleanup."""
        self._tear_down()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state) -> TransitionCallbackReturn:
        """A transition raised (rclpy keeps the exception to itself): back to unconfigured,
        with nothing left running."""
        self._tear_down()
        self.get_logger().error("a lifecycle transition failed: the node is unconfigured")
        return TransitionCallbackReturn.SUCCESS

    def _configure(self) -> None:
        try:
            self.config = node_config(self)
            registrar, warm_up_s = self._start_worker(self._given_registrar)
        except (ValueError, HRegNetError) as exc:
            raise StartupError(str(exc)) from None
        except RuntimeError as exc:  # e.g. out of device memory
            raise StartupError(f"the network failed its warm-up on device "
                               f"{self.config.device}: {exc}") from None
        self._set_up(registrar, warm_up_s)

    def _unsubscribe(self) -> None:
        """No clouds from now on: none taken, none waiting, none placed."""
        self.destroy_subscription(self.subscription)
        self.subscription = None
        with self._state_lock:  # after the scan being placed, if any: no pose goes out later
            self._active = False
        self._drop_pending()

    def _tear_down(self) -> None:
        """Stop the threads and the network process and destroy what configure made, so that
        configure may run again."""
        if self.subscription is not None:
            self._unsubscribe()
        self.stop()
        while self._undo:
            self._undo.pop()()
        with self._slot:
            self._pending.clear()
            self._stopping = False
        self._started.clear()

    def _made(self, entity, destroy):
        """``entity``, made by configure: ``destroy(entity)`` at cleanup."""
        self._undo.append(partial(destroy, entity))
        return entity

    def _publisher(self, message_type, topic: str, depth: int):
        """A lifecycle publisher, made by configure: it publishes only while the node is
        active."""
        return self._made(self.create_lifecycle_publisher(message_type, topic, depth),
                          self.destroy_lifecycle_publisher)

    def _set_up(self, registrar, warm_up_s: float) -> None:
        """The rest of configure, once the registrar is warm: odometry, topics, the front
        end's thread."""
        config = self.config
        self.status = NodeStatus(
            status_name(self.get_fully_qualified_name()), device=str(registrar.device),
            weights=registrar.weights_description,
            hardware_id=config.hardware_id or config.lidar_frame,
            stale_input_s=config.stale_input_s, error_after_failures=config.error_after_failures)
        self.registrar = registrar
        kind, extra = ((OnlineOdometry, {"network": self.network}) if self.online
                       else (FrameGapOdometry, {}))
        self.odometry = kind(
            registrar, config.frame_gap, initial_pose=pose_matrix(config.initial_pose),
            base_to_sensor=pose_matrix(config.base_to_lidar),
            limits=plausibility_limits(config), verification=verification_limits(config),
            **extra)
        self._headers: dict[int, object] = {}  # scan index -> header, for late keypoints
        self._lidar_frame = config.lidar_frame or None
        self._previous: OdometryStep | None = None
        self._period_s: float | None = None  # between the last two scans' stamps
        self._dropping_since_s: float | None = None  # received: the first of a run of drops
        self._last_warned: dict[str, float] = {}
        self._warned_once: set[str] = set()
        # where the odometry's mount came from: base_to_lidar | base_frame (the clouds' own) |
        # tf | none (the identity, after mount_timeout_s) | "" (none yet); since when the
        # first scan (after a reset: the next) has waited for it
        self.mount_source = ""
        self._mount_wait_since_s: float | None = None

        self.odom_pub = self._publisher(Odometry, "odom", 10)
        self.transform_pub = self._publisher(TransformStamped, "transform", 10)
        tf_message = _tf_message_type()
        if tf_message is None:
            self.get_logger().warn("tf2_msgs is not importable: no /tf, and the LiDAR mount "
                                   "comes from base_to_lidar alone; odom and transform are "
                                   "still published")
        self.tf_pub = (self._publisher(tf_message, "/tf", 100)
                       if config.publish_tf and tf_message else None)
        self.transforms = transform_lookup(self, tf_message)  # the mount's: None without TF
        if self.transforms is not None:
            self._made(self.transforms, methodcaller("close"))
        self.keypoints_pub = (self._publisher(PointCloud2, "~/keypoints", 5)
                              if config.publish_keypoints else None)
        self.registered_scan_pub = (self._publisher(PointCloud2, "~/registered_scan", 5)
                                    if config.publish_registered_scan else None)
        self.diagnostics_pub = self._publisher(DiagnosticArray, "/diagnostics", 10)
        self._made(self.create_service(Trigger, "~/reset", self._on_reset), self.destroy_service)
        self._made(self.create_timer(1.0, self._publish_diagnostics,
                                     clock=Clock(clock_type=ClockType.STEADY_TIME)),
                   self.destroy_timer)
        self.add_on_set_parameters_callback(self._made(self._on_set_parameters,
                                                       self.remove_on_set_parameters_callback))
        self._time_jump = self.get_clock().create_jump_callback(
            JumpThreshold(min_forward=None, min_backward=Duration(nanoseconds=-1),
                          on_clock_change=False), post_callback=self._on_time_jump)
        if self.online:  # the network's thread is the one that built it; the front end's:
            self._front = threading.Thread(target=self._work, args=(None,), name="front-end")
            self._front.start()
        self._started.set()  # the worker may take clouds now (activate subscribes to them)
        self.get_logger().info(
            f"configured: {'online' if self.online else 'lockstep'}, "
            f"frame_gap {config.frame_gap}, device {self.status.device}, "
            f"weights {self.status.weights}; warmed up in {warm_up_s:.1f} s")

    def _start_worker(self, registrar):
        """Start the worker thread, which builds the registrar (unless given), starts the
        network process (online, unless the registrar was given) and warms them up before
        it takes any cloud -> (registrar, warm-up seconds), or the error raised.

        The worker runs every computation of the network in this process: oneDNN's threads
        belong to the thread that first used them, and calls from another thread run
        markedly slower. Online, it is the network's thread and a second one (started by
        ``_set_up``) is the front end.
        """
        ready, outcome = threading.Event(), {}
        self._job_ready = False

        def prepare():
            try:
                made = registrar if registrar is not None else _make_registrar(self.config)
                self.online = self.config.schedule == "online" and runs_online(made)
                if self.online and registrar is None and self.config.network_process:
                    self.network = NetworkProcess(registrar_config(self.config),
                                                  kept=HELD_GAPS * self.config.frame_gap + 1)
                elif self.online:
                    self.network = LocalNetwork(made)
                # before subscribing: the first scan must not wait for kernels to compile
                in_process = not isinstance(self.network, NetworkProcess)
                outcome["result"] = made, (made.warm_up(network=in_process)
                                           if hasattr(made, "warm_up") else 0.0)
            except Exception as exc:  # re-raised on the constructing thread
                outcome["error"] = exc
            ready.set()
            return "result" in outcome

        self._worker = threading.Thread(target=self._work, args=(prepare,), name="registration")
        self._worker.start()
        ready.wait()
        if "error" in outcome:  # the worker has ended; stop() closes a network it started
            raise outcome["error"]
        return outcome["result"]

    # --- executor thread -------------------------------------------------------------
    def _on_cloud(self, msg: PointCloud2) -> None:
        """Queue the cloud for the worker; the oldest waiting one is dropped when the queue
        is full (one cloud lockstep, QUEUED_SCANS online)."""
        with self._slot:
            if len(self._pending) >= (QUEUED_SCANS if self.online else 1):
                self._pending.popleft()
                self.status.count("dropped")
            self._pending.append((msg, time.monotonic()))
            self.status.count("received")
            self._slot.notify_all()

    def _on_reset(self, request, response):
        with self._state_lock:
            self._reset_state()
        self._drop_pending()  # from before the reset
        self.get_logger().info("reset: state cleared; the next scan starts at initial_pose")
        response.success, response.message = True, "state cleared"
        return response

    def _drop_pending(self) -> None:
        """The clouds waiting for the worker are dropped (counted)."""
        with self._slot:
            for _ in self._pending:
                self.status.count("dropped")
            self._pending.clear()

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        """Apply a change of run-time parameters, or refuse it with the reason.

        Read-only parameters never get here: rclpy refuses a change to them first.
        """
        try:
            config = updated(self.config, parameters)
        except ValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        # attribute swaps: the worker reads each whole, no lock (which would stall the executor)
        self.odometry.limits = plausibility_limits(config)
        self.odometry.verification = verification_limits(config)
        self.status.stale_input_s = config.stale_input_s
        self.status.error_after_failures = config.error_after_failures
        self.config = config
        return SetParametersResult(successful=True)

    def _publish_diagnostics(self) -> None:
        if not self._active:  # (an inactive node reports nothing, and counts on)
            return
        settings = effective_settings(self.registrar, self.odometry)  # no lock: read-only
        settings["mount"] = self.mount_source or "waiting"
        self.diagnostics_pub.publish(
            self.status.diagnostics(self.get_clock().now().to_msg(), settings))

    # --- worker thread ---------------------------------------------------------------
    def _work(self, prepare) -> None:
        """Place each cloud; ``prepare`` (None: already done) builds the registrar first.
        Online, the thread that prepared runs the network instead."""
        if prepare is not None and not prepare():
            return
        self._started.wait()
        if prepare is not None and self.online:
            self._network_work()
            return
        while True:
            with self._slot:
                self._slot.wait_for(lambda: self._pending or self._stopping)
                if self._stopping:
                    return
                msg, received_s = self._pending.popleft()
            try:
                self.process_cloud(msg, received_s)
            except Exception as exc:  # never let one scan end the node
                self.status.count("errors")
                self._warn(f"scan skipped after an unexpected error: "
                           f"{type(exc).__name__}: {exc}")

    def _network_work(self) -> None:
        """Online: run the network on the newest scan whenever a new one has come."""
        while True:
            with self._slot:
                self._slot.wait_for(lambda: self._job_ready or self._stopping)
                if self._stopping:
                    return
                self._job_ready = False
            job = self.odometry.next_job()
            if job is None:
                continue
            start = time.perf_counter()
            try:
                correction = self.odometry.run_job(job)
            except Exception as exc:  # never let one scan end the node
                if self._stopping:  # e.g. a SIGTERM to the process group ended the network's
                    return
                self.status.count("errors")
                self._warn(f"frame-gap registration of scan {job.scan.index} failed: "
                           f"{type(exc).__name__}: {exc}")
                continue
            self.status.network(correction, self.odometry.coverage(),
                                (time.perf_counter() - start) * 1e3)
            header = self._headers.pop(job.scan.index, None)
            if header is not None and correction.keypoints is not None and \
                    self.keypoints_pub is not None and self.keypoints_pub.get_subscription_count():
                self.keypoints_pub.publish(float32_cloud(
                    correction.keypoints, KEYPOINT_FIELDS, frame_id=header.frame_id,
                    stamp=header.stamp))

    def process_cloud(self, msg: PointCloud2, received_s: float) -> None:
        """Validate, register and publish one cloud (``received_s``: time.monotonic()).

        A cloud touches the odometry only once it has passed every check (frame, stamp,
        decoding, preprocessing): a bad cloud, whatever its stamp, changes nothing.
        """
        stamp, stamp_s = msg.header.stamp, _stamp_s(msg)
        frame_id = msg.header.frame_id
        if self._lidar_frame is not None and frame_id != self._lidar_frame:
            self._bad_cloud(f"cloud skipped: frame_id '{frame_id}' is not the LiDAR frame "
                            f"'{self._lidar_frame}' (set lidar_frame or call ~/reset)")
            return
        step_back_s = self._step_back_s(stamp_s)
        restart = "" if step_back_s is None else self._restart_reason(step_back_s, received_s)
        if step_back_s is not None and not restart:
            self._drop_stamp(stamp_s, step_back_s, received_s)
            return
        mount = None
        if self.odometry.last_stamp_s is None or restart:  # a first scan: is its mount known?
            mount = self._mount(frame_id, received_s)
            if mount is None:
                return
        start = time.perf_counter()  # registration time: the extraction and the odometry
        try:
            # the registrar's extraction is the last check: a scan too sparse after its
            # preprocessing raises here, before any state is touched
            points, times_s = cloud_to_points(msg)
            features = self.odometry.extract(points, times_s)
        except ValueError as exc:
            self._bad_cloud(f"cloud skipped: {exc}")
            return
        with self._state_lock:
            if not self._active:  # deactivated meanwhile
                self.status.count("dropped")
                return
            if restart and self.odometry.last_stamp_s is not None:  # (not reset meanwhile)
                self.get_logger().warn(f"cloud stamp {stamp_s:.3f} s: {restart}: state reset")
                self._reset_state()
            last_s = self.odometry.last_stamp_s
            if last_s is None:  # the first scan: the mount may change
                mount = self._mount(frame_id, received_s) if mount is None else mount  # (reset)
                if mount is None:
                    return
                base_to_sensor, self.mount_source = mount
                self.odometry.set_base_to_sensor(base_to_sensor)
            else:
                self._set_retry_budget(stamp_s - last_s)
            step = self.odometry.process_extracted(features, stamp_s)
            self._period_s = None if last_s is None else stamp_s - last_s
            self._dropping_since_s = None
            registration_ms = (time.perf_counter() - start) * 1e3
            if self._lidar_frame is None:
                self._lidar_frame = frame_id
                self.status.hardware_id = self.config.hardware_id or frame_id
            self._publish_views(features, points, step, msg.header)  # before its pose
            # counted before its pose goes out, so that whoever has the odometry of a scan
            # finds the scan in the status (and in the next diagnostics report) too
            self.status.processed(step, registration_ms=registration_ms,
                                  latency_ms=(time.monotonic() - received_s) * 1e3)
            self._publish(step, stamp)
        if self.online:
            self._headers[step.index] = msg.header
            while len(self._headers) > self.odometry.frame_gap * 3:
                self._headers.pop(next(iter(self._headers)))
            with self._slot:
                self._job_ready = True
                self._slot.notify_all()
        if step.fallback:
            self._warn(f"registration of scan {step.index} against scan {step.target_index} "
                       f"rejected ({step.reason}): constant-velocity pose published, "
                       f"covariance inflated")

    def _set_retry_budget(self, period_s: float) -> None:
        """retry_budget_ms 0: the retries of a registration may take one scan period."""
        if self.config.retry_budget_ms == 0 and period_s > 0:
            self.registrar.retry_budget_ms = period_s * 1e3
        else:
            self.registrar.retry_budget_ms = self.config.retry_budget_ms

    def _step_back_s(self, stamp_s: float) -> float | None:
        """How far ``stamp_s`` is not after the last scan's stamp (0: the same); None if after."""
        last_s = self.odometry.last_stamp_s
        return None if last_s is None or stamp_s > last_s else last_s - stamp_s

    def _restart_step_back_s(self) -> float:
        """The step back in stamps beyond which the odometry restarts: RESTART_PERIODS scan
        periods, at most loop_reset_s (loop_reset_s while no period is known)."""
        limit_s = self.config.loop_reset_s
        return limit_s if self._period_s is None else min(limit_s,
                                                          RESTART_PERIODS * self._period_s)

    def _restart_reason(self, step_back_s: float, received_s: float) -> str:
        """Why a cloud stamped ``step_back_s`` before the last scan restarts the odometry
        ("": it is dropped as a duplicate or late cloud)."""
        limit_s = self._restart_step_back_s()
        if step_back_s > limit_s:
            return (f"{step_back_s:.3f} s before the last scan's, more than {limit_s:.3f} s "
                    f"({RESTART_PERIODS} scan periods, at most loop_reset_s), as when a bag "
                    f"loops or a clock is set back")
        since_s = self._dropping_since_s
        if since_s is not None and received_s - since_s > self.config.loop_reset_s:
            return (f"clouds stamped before the last scan's kept coming for "
                    f"{received_s - since_s:.1f} s, more than loop_reset_s "
                    f"{self.config.loop_reset_s} s")
        return ""

    def _on_time_jump(self, jump) -> None:
        """ROS time went back (use_sim_time, a bag played with --loop): a state of scans
        stamped after the new time restarts, and a waiting cloud of theirs is dropped."""
        now_s = self.get_clock().now().nanoseconds * 1e-9
        with self._state_lock:
            last_s = self.odometry.last_stamp_s
            if last_s is None or last_s - now_s <= self._restart_step_back_s():
                return
            self._reset_state()
        with self._slot:
            later = [cloud for cloud in self._pending if _stamp_s(cloud[0]) > now_s]
            for cloud in later:
                self._pending.remove(cloud)
                self.status.count("dropped")
        self.get_logger().warn(f"the clock went back {-jump.delta.nanoseconds * 1e-9:.3f} s to "
                               f"{now_s:.3f} s, before the last scan's stamp {last_s:.3f} s "
                               f"(a bag that loops): state reset")

    def _drop_stamp(self, stamp_s: float, step_back_s: float, received_s: float) -> None:
        """A repeated stamp or one a little before the last: a duplicate or late cloud."""
        if self._dropping_since_s is None:
            self._dropping_since_s = received_s
        if step_back_s == 0:
            self.status.count("duplicates")
            self._warn(f"cloud dropped: duplicate stamp {stamp_s:.3f} s (the last scan's)")
            return
        self.status.count("out_of_order")
        self._warn(f"cloud dropped: stamp {stamp_s:.3f} s is {step_back_s:.3f} s before the last "
                   f"scan's (out of order; a step back of more than "
                   f"{self._restart_step_back_s():.3f} s resets the state)")

    def _publish(self, step: OdometryStep, stamp) -> None:
        if not np.isfinite(step.pose).all():  # unreachable by construction; never publish NaN
            self.status.count("errors")
            return
        cfg = self.config
        odom = odometry_message(step, self._previous, stamp, cfg)
        transform = transform_message(step.pose, stamp, cfg.odom_frame, cfg.base_frame)
        self.odom_pub.publish(odom)
        self.transform_pub.publish(transform)
        if self.tf_pub is not None:
            self._publish_tf(step.pose, stamp)
        self._previous = step

    def _publish_tf(self, pose: np.ndarray, stamp) -> None:
        from tf2_msgs.msg import TFMessage

        cfg = self.config
        tf = (transform_message(np.linalg.inv(pose), stamp, cfg.base_frame, cfg.odom_frame)
              if cfg.invert_tf else transform_message(pose, stamp, cfg.odom_frame, cfg.base_frame))
        self.tf_pub.publish(TFMessage(transforms=[tf]))

    def _publish_views(self, features, points: np.ndarray, step: OdometryStep, header) -> None:
        """~/keypoints and ~/registered_scan, each built only while someone subscribes."""
        if self.keypoints_pub is not None and self.keypoints_pub.get_subscription_count():
            keypoints = keypoints_message(features, header)
            if keypoints is not None:
                self.keypoints_pub.publish(keypoints)
        scan_pub = self.registered_scan_pub
        if scan_pub is not None and scan_pub.get_subscription_count() and not step.fallback:
            refine_input = getattr(features, "refine_input", None)
            registered = (np.asarray(refine_input.cloud.points()) if refine_input is not None
                          else self.registrar.preprocess(points))  # GICP's cloud, or the net's
            sensor_pose = step.pose @ self.odometry.base_to_sensor
            scan_pub.publish(registered_scan_message(registered, sensor_pose, header.stamp,
                                                     self.config.odom_frame))

    def _mount(self, lidar_frame: str, received_s: float) -> tuple[np.ndarray, str] | None:
        """The LiDAR's pose [4, 4] in base_frame for a first scan (after a reset: anew) and
        where it came from: base_to_lidar when it is set, the identity for clouds in
        base_frame, else TF's. None while TF has none: the scan is skipped, counted, until
        mount_timeout_s has passed since the first one that waited; then the identity, with
        a warning."""
        cfg = self.config
        chain = f"{cfg.base_frame} -> {lidar_frame}"
        in_base = lidar_frame == cfg.base_frame
        from_tf = (None if in_base or self.transforms is None
                   else self.transforms.lookup(cfg.base_frame, lidar_frame))
        if any(cfg.base_to_lidar):
            mount = pose_matrix(cfg.base_to_lidar)
            if from_tf is not None and not same_mount(mount, from_tf):
                self._warn_once("mount disagrees", (
                    f"base_to_lidar {cfg.base_to_lidar} disagrees with TF's {chain} "
                    f"(xyz {np.round(from_tf[:3, 3], 3).tolist()}): base_to_lidar is used"))
            return mount, "base_to_lidar"
        if in_base:
            return np.eye(4), "base_frame"
        if from_tf is not None:
            self._mount_wait_since_s = None
            self.get_logger().info(f"LiDAR mount from TF: {chain}")
            return from_tf, "tf"
        if self._mount_wait_since_s is None:
            self._mount_wait_since_s = received_s
        waited_s, timeout_s = received_s - self._mount_wait_since_s, cfg.mount_timeout_s
        if self.transforms is not None and (timeout_s == 0 or waited_s < timeout_s):
            self.status.count("waiting_for_mount")
            self._warn(f"scan skipped: waiting for the LiDAR mount {chain} on /tf_static or "
                       f"/tf ({waited_s:.1f} s; the identity after mount_timeout_s "
                       f"{timeout_s} s, 0 = never), or set base_to_lidar")
            return None
        self._mount_wait_since_s = None
        self.get_logger().warn(
            f"no {chain} in TF after {waited_s:.1f} s (mount_timeout_s) and base_to_lidar is "
            f"not set: the identity is used, and the LiDAR's motion is published as "
            f"{cfg.base_frame}'s (publish the mount on /tf_static, set base_to_lidar, or set "
            f"base_frame to '{lidar_frame}')")
        return np.eye(4), "none"

    def _reset_state(self) -> None:
        """Caller holds the state lock."""
        self.odometry.reset()
        self._headers.clear()
        self._previous = None
        self._period_s = self._dropping_since_s = None
        self._lidar_frame = self.config.lidar_frame or None
        self._mount_wait_since_s = None  # (the mount is looked up anew at the next scan)
        self.status.count("resets")

    def _bad_cloud(self, message: str) -> None:
        self.status.count("bad_clouds")
        self._warn(message)

    def _warn_once(self, key: str, message: str) -> None:
        """A warning given once in the node's life for each ``key``."""
        if key not in self._warned_once:
            self._warned_once.add(key)
            self.get_logger().warn(message)

    def _warn(self, message: str) -> None:
        """A warning at most every WARN_PERIOD_S per kind of problem (the text, less numbers)."""
        kind, now = re.sub(r"[\d.]+", "#", message), time.monotonic()
        if now - self._last_warned.get(kind, -WARN_PERIOD_S) >= WARN_PERIOD_S:
            if len(self._last_warned) > 100:  # bounded, whatever the drivers send
                self._last_warned.clear()
            self._last_warned[kind] = now
            self.get_logger().warn(message)

    def stop(self) -> None:
        """Stop the worker threads, each once it has finished its scan or network run, then
        the network process. Before ``destroy_node``; may be called again."""
        with self._slot:
            self._stopping = True
            self._slot.notify_all()
        self._started.set()  # a configure that failed after the warm-up: let them see it
        if self._time_jump is not None:
            self._time_jump.unregister()
            self._time_jump = None
        for thread in (self._front, self._worker):
            if thread is not None:
                thread.join()
        if self.network is not None:
            self.network.close()
            self.network = None


def _stamp_s(msg) -> float:
    """A message's header stamp, s."""
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def _tf_message_type():
    """tf2_msgs/TFMessage, or None where tf2_msgs is not installed."""
    try:
        from tf2_msgs.msg import TFMessage
    except ImportError:
        return None
    return TFMessage


def runs_online(registrar) -> bool:
    """Whether ``registrar`` has what the online odometry needs: GICP refinement and the
    split extraction (``extract_front``); otherwise every scan waits for the network."""
    return (getattr(registrar, "refinement", "none") == "gicp"
            and all(callable(getattr(registrar, name, None)) for name in (
                "refine", "extract_front", "extract_pyramid", "network_registration", "sweep",
                "best_refined")))


def _make_registrar(config: NodeConfig):
    from hregnet_core.registrar import Registrar

    return Registrar(registrar_config(config))


def main(args=None) -> int:
    """Run registration_node until SIGINT or SIGTERM; -> exit status (2 when it cannot start).

    With ``autostart: false`` it cannot start only for a parameter of the wrong type or out of
    its range; a configure that fails leaves it running, unconfigured, for the manager.

    The node owns both signals: rclpy's own handler would shut the context down while the
    worker threads may still be publishing. Here a signal only ends the spin loop; the
    threads are stopped and joined, the node destroyed, and only then the context shut down.
    """
    keep_freed_memory()  # before any cloud arrives: one allocator policy for the whole process
    use_large_cloud_transport()
    stop = threading.Event()
    for signum in STOP_SIGNALS:  # from here on a stop request is a flag, never an exception
        signal.signal(signum, lambda *_: stop.set())
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = executor = None
    try:
        node = RegistrationNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while not stop.is_set() and rclpy.ok():
            # a signal's Python handler runs between waits: this bounds how late a stop is seen
            executor.spin_once(timeout_sec=SPIN_WAIT_S)
    except StartupError as exc:  # the constructor has cleaned up
        print(f"{NODE_NAME}: error: {exc}", file=sys.stderr, flush=True)
        return 2
    finally:
        if node is not None:
            node.stop()
            if executor is not None:
                executor.shutdown()
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())

# registration_node parameters with their defaults, written from hregnet_ros/node/config.py by
# render_yaml() (test_node_config.py keeps the two equal). '/**' matches the node under any
# name or namespace. Use: ros2 run hregnet_ros registration_node
#   --ros-args --params-file config/registration_node.yaml
/**:
  ros__parameters:
    # checkpoint: an official HRegNet .pth or a project .safetensors; empty = the shipped default
    # weights (read-only)
    weights: ""
    # auto (CUDA when available, else CPU) | cpu | cuda (read-only)
    device: "auto"
    # points fed to the network per scan, after voxelisation (the paper: 16384; at least its 1024
    # layer-1 keypoints) (read-only)
    num_points: 16384
    # voxel grid before sampling, m (the paper: 0.3) (read-only)
    voxel_size: 0.3
    # points closer to the LiDAR are ignored, m (read-only)
    min_range: 0.0
    # points farther from the LiDAR are ignored, m (read-only)
    max_range: 120.0
    # the network's MLPs: auto (bfloat16 where the hardware runs it natively, else float32) |
    # float32 (exact) | bfloat16 (the feature extractor's and the matchers') | bfloat16_matchers
    # (the matchers' only) (read-only)
    precision: "auto"
    # the coarse layer's pose solved again from every keypoint's candidates with robust
    # (Geman-McClure) weights at this residual scale, m | 0: one weighted SVD of the virtual points
    # (the paper) (read-only)
    coarse_robust_m: 6.0
    # the same for each fine layer's pose, at this scale, m | 0: the paper's weighted SVD
    # (read-only)
    fine_robust_m: 16.0
    # while the network's pose lands fewer than this share of the source's points within 1 m of a
    # target point, the network runs again from the source turned, then shifted (the retry turns and
    # shifts), and the pose that lands the most is kept | 0: never retry (read-only)
    retry_below_overlap: 0.6
    # first the fine layers alone, from the coarse layer's pose moved by each of these distances
    # along its own horizontal travel, m (no features computed again: cheap) (read-only)
    retry_along_m: [8.0]
    # then the turns of the source about z that a retry tries, in order, rad (read-only)
    retry_turns: [0.3490658503988659, -0.3490658503988659]
    # then the shifts of the source along x that it tries, m (read-only)
    retry_shifts_m: [-8.0, 8.0]
    # the time a registration may spend on retries, ms: a retry starts only while the time spent
    # retrying plus the longest retry so far fits in it | 0: one scan period where the scans' stamps
    # give it (the node, hregnet bench), else no limit (read-only)
    retry_budget_ms: 0.0
    # threads of every pool (PyTorch's, small_gicp's, numba's) | 0: the cores this process may run
    # on (read-only)
    threads: 0
    # the share of the paper's neighbours (64, 32, 16 a keypoint) that the keypoint detectors group
    # in the online schedule's network process, whose pose GICP refines: 0.5 costs 20-29 % less on a
    # CPU with the same refined accuracy (docs/experiments) | 1: the paper's (read-only)
    online_detector_neighbours: 0.5
    # gicp: GICP from the network's pose and any prior, the best fit kept | none: the network alone,
    # with the robust solves, the retries and the network_alone settings | paper: the network alone
    # as the paper solves it (one weighted SVD a layer, layer 1 point-to-point from 1024 keypoints,
    # no retries), whatever those settings say: one choice, since a run takes one path and the
    # paper's replaces them all (read-only)
    refinement: "gicp"
    # the network alone's solves beyond the paper, used only with refinement none (read-only)
    network_alone:
      # with coarse_robust_m, the coarse layer's solve starts from the pose that the most coarse
      # keypoints agree with (within 1.5 m of a candidate) among this many fits of three candidate
      # matches each (half drawn by confidence, half with every keypoint as likely), where more
      # agree with it than with the paper's pose, and keeps that start where the solve's pose has
      # fewer agreeing | 0: from the paper's pose (read-only)
      coarse_hypotheses: 2000
      # layer 1's pose solved point-to-plane from its candidates and the target's surface normals,
      # with robust weights at this distance from the plane, m (its matcher run three times, at 4, 2
      # and 1 times this scale) | 0: point-to-point, as layer 2 (read-only)
      plane_m: 0.3
      # with layer 1 point-to-plane, take each scan as a moving spinning LiDAR records it (KITTI's;
      # a revolution from behind, clockwise, its pose facing forward) and solve each scan's motion
      # during its revolution with the pose, from the two scans alone | false: the scans taken as
      # rigid there (read-only)
      solve_revolution: true
      # with layer 1 point-to-plane, the layer-1 keypoints that it matches: the paper's 1024 (which
      # layers 2 and 3 read) and more, sampled on from them (1024: the paper's only; at most
      # num_points) (read-only)
      layer1_keypoints: 2048
    # each scan's points moved to where the sensor saw them at its stamp, at the odometry's constant
    # velocity, before preprocessing: auto (from the cloud's per-point time field where it has one,
    # else not) | time (from that field; a scan without one is refused) | azimuth (from each point's
    # azimuth, one revolution a scan period, the stamp mid-revolution) | off (read-only)
    deskew: "auto"
    # with deskew azimuth, the LiDAR's turn seen from above (read-only)
    deskew_spin: "clockwise"
    # with deskew azimuth, the azimuth where a revolution starts, rad (x forward, y left; KITTI's
    # HDL-64E: pi, behind) (read-only)
    deskew_start: 3.141592653589793
    # true: the node configures and activates itself at start-up (ros2 run) | false: it waits
    # unconfigured for a lifecycle manager (nav2's lifecycle_manager) to configure and activate it
    # through ~/change_state (read-only)
    autostart: true
    # online: every scan's pose from the front end (GICP against the previous scan) at once, the
    # network's frame-gap constraint fused in when it arrives, from a process of its own
    # (network_process) | lockstep: every scan waits for its frame-gap registration (offline
    # evaluation; always so without GICP: refinement none or paper) (read-only)
    schedule: "online"
    # With schedule online, the network runs in a process of its own, at a lower priority (false: on
    # a thread of the node's, where it and the front end wait for each other's Python) (read-only)
    network_process: true
    # Scan k is registered against scan k - frame_gap (HRegNet's KITTI protocol: 10) (read-only)
    frame_gap: 10
    # Frame of the published poses (REP 105) (read-only)
    odom_frame: "odom"
    # Frame whose pose is published (child frame) (read-only)
    base_frame: "base_link"
    # Expected header.frame_id of the clouds; empty = the first cloud's frame_id. Clouds from
    # another frame are skipped (read-only)
    lidar_frame: ""
    # Pose of the LiDAR in base_frame: x y z (m) roll pitch yaw (rad). All zero: looked up in TF
    # (/tf_static and /tf, between any two frames of the tree) at the first scan and after each
    # reset; any other value overrides TF (read-only)
    base_to_lidar: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    # While TF has no base_frame -> the clouds' frame (and base_to_lidar is all zero), scans are
    # skipped for up to this long, then the identity is used, with a warning; 0 = wait forever, s
    # (read-only)
    mount_timeout_s: 5.0
    # Pose of base_frame in odom_frame at the first scan: x y z (m) roll pitch yaw (rad) (read-only)
    initial_pose: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    # Broadcast odom_frame -> base_frame on /tf (needs tf2_msgs) (read-only)
    publish_tf: true
    # Publish ~/keypoints (PointCloud2 in the LiDAR frame): the network's layer-1 keypoints of each
    # scan, with each one's sigma (detector uncertainty; lower is more salient); built only while
    # subscribed (read-only)
    publish_keypoints: true
    # Publish ~/registered_scan (PointCloud2 in odom_frame): the scan as registered (GICP's
    # voxelised cloud, or the network input), moved by its pose; built only while subscribed
    # (read-only)
    publish_registered_scan: true
    # Broadcast base_frame -> odom_frame instead (when odom_frame already has a parent); the odom
    # topic is unchanged
    invert_tf: false
    # Variance of x, y, z added to a refined registration's own covariance (the whole variance
    # without refinement), m^2
    position_covariance: 0.01
    # The same for roll, pitch, yaw, rad^2
    orientation_covariance: 0.001
    # Variances added to the twist's linear (m/s)^2 and angular (rad/s)^2 components, over the
    # consecutive registration's own covariance divided by dt^2
    twist_covariance: [0.001, 0.0001]
    # Covariance multiplier for poses from the constant-velocity fallback
    fallback_covariance_scale: 100.0
    # Subscription QoS: sensor_data (best effort, keep last 5: matches every publisher, e.g. drivers
    # and ros2 bag play of their recordings, which offers the QoS in the bag's metadata) | reliable
    # (no loss, but matches only reliable publishers) (read-only)
    qos: "sensor_data"
    # A cloud stamped before the last scan is dropped (out of order) unless it is more than 3 scan
    # periods or this before it, or such clouds have kept coming for longer than this: then the
    # odometry restarts (a looping bag, a clock set back; so does ROS time going back), s
    loop_reset_s: 3.0
    # Diagnostics WARN when no cloud arrived for this long, s; 0 = never
    stale_input_s: 2.0
    # Diagnostics ERROR once this many scans in a row fell back or failed; 0 = never
    error_after_failures: 5
    # hardware_id of the diagnostics; empty = the LiDAR frame (read-only)
    hardware_id: ""
    # Registrations implying a faster motion are rejected, m/s
    max_speed: 50.0
    # Registrations implying a faster rotation are rejected, rad/s
    max_yaw_rate: 3.0
    # Registrations with a lower mean matching confidence (0..1) are rejected
    min_confidence: 0.0
    # Scans whose surface normals constrain translation less (lambda_min / lambda_max, 0..1; a
    # tunnel or an empty field: ~0) are not registered; 0 = never
    min_observability: 0.025
    # Refined registrations whose GICP inlier share (0..1) is lower are gated
    min_fitness: 0.35
    # The consecutive and the frame-gap estimate of a pose agree (and are fused) within this
    # distance, m
    max_disagreement_m: 0.3
    # ... and within this rotation, rad
    max_disagreement_rad: 0.02

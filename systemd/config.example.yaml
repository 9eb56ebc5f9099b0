# Example configuration of the companion daemon (every key shown with its default).
# Copy to /etc/companion/config.yaml and edit at least mavlink.connection, camera.* and
# depth.model_path. Units are in the key names; unknown keys are rejected at start-up.
# Regenerate with: companion config --example > systemd/config.example.yaml
vehicle:
  kind: rover
  footprint_radius_m: 0.35
  max_speed_m_s: 2.0
  max_accel_m_s2: 1.5
  max_step_m: 0.15
  max_slope_deg: 20.0
  turning_radius_m: 0.8
  cruise_height_m: 3.0
  height_m: 0.8
mavlink:
  connection: tcp:127.0.0.1:5760
  baud: 921600
  source_component: 191
  target_system: 0
  imu_rate_hz: 200.0
  telemetry_rate_hz: 20.0
  heartbeat_timeout_s: 3.0
  target_component: 1
  request_streams: true
  imu_messages:
  - HIGHRES_IMU
  - RAW_IMU
  telemetry_streams:
  - ATTITUDE_QUATERNION
  - LOCAL_POSITION_NED
  - DISTANCE_SENSOR
  - POSITION_TARGET_GLOBAL_INT
  status_rate_hz: 2.0
  status_streams:
  - SYSTEM_TIME
  - EKF_STATUS_REPORT
  - EXTENDED_SYS_STATE
  - SYS_STATUS
  - GLOBAL_POSITION_INT
  - GPS_RAW_INT
  - HOME_POSITION
  - GPS_GLOBAL_ORIGIN
  - MISSION_CURRENT
  rate_ok_fraction: 0.8
  command_timeout_s: 1.0
  command_retries: 3
  mode_confirm_timeout_s: 3.0
  timesync_period_s: 1.0
  timesync_grace_s: 3.0
  setpoint_rate_hz: 10.0
  setpoint_max_age_s: 1.0
  imu_queue_size: 4000
  replay_speed: 1.0
  record_tlog: ''
  signing_key_hex: ''
  heartbeat_watchdog_s: 0.0
  speedup: 1.0
  clock_rate_tol: 0.02
camera:
  source: sim
  uri: tcp:127.0.0.1:5600
  calibration: ''
  position_body_m:
  - 0.2
  - 0.0
  - -0.5
  pitch_down_deg: 10.0
  stall_timeout_s: 1.0
  reconnect_after_stall_s: 5.0
  reconnect_initial_s: 0.5
  reconnect_max_s: 5.0
  frozen_after_frames: 5
  lockstep: false
  realtime: true
  width: 0
  height: 0
  fps: 0.0
  oak_stereo_depth: true
  oak_imu: true
depth:
  backend: onnx
  model_path: ''
  max_range_m: 20.0
  min_range_m: 0.2
  edge_mask: true
  smoothing: true
  model:
    input_hw:
    - 308
    - 406
    providers:
    - TensorRT
    - CUDA
    - CPU
    intra_op_threads: 0
    inter_op_threads: 1
    min_finite_fraction: 0.99
  fit:
    mode: scale_shift
    min_points: 20
    min_inliers: 15
    min_inlier_ratio: 0.4
    min_depth_m: 0.3
    max_depth_m: 30.0
    sigma_floor_rel: 0.02
    ransac_iterations: 64
    ransac_threshold: 3.0
    ransac_seed: 0
    irls_loss: tukey
    irls_iterations: 8
    huber_k: 1.345
    tukey_c: 4.685
    max_residual_rel: 0.25
    max_scale_sigma_rel: 0.1
    min_rel_spread: 1.0e-06
    max_shift_sigma: 0.01
  filter:
    kind: kalman
    ema_alpha: 0.2
    process_logs_per_sqrt_s: 0.03
    process_shift_per_sqrt_s: 0.003
    meas_floor_logs: 0.04
    meas_floor_shift: 0.02
    gate_chi2: 13.8
    reset_after_rejections: 5
    max_age_s: 1.0
    default_dt_s: 0.1
  edges:
    rel_threshold: 0.05
    dilate_radius_px: 6
    sky_rel_below: 0.0
    reference_width_px: 640
  sigma:
    model_sigma_rel: 0.05
    edge_sigma_rel: 0.2
    edge_decay_px: 6.0
  checks:
    mounting_height_m: 0.0
    ground_region_rows: 0.35
    ground_stride_px: 8
    ground_min_points: 80
    ground_inlier_m: 0.05
    ground_max_tilt_deg: 15.0
    ground_known_min_fraction: 0.5
    ground_tolerance_rel: 0.2
    rangefinder_tolerance_rel: 0.12
    rangefinder_plane_tolerance_rel: 0.25
    vio_min_baseline_m: 1.0
    vio_tolerance_rel: 0.1
    vio_ekf_sigma_m: 0.05
    max_scale_jump_rel: 0.25
vio:
  source: vio
  max_features: 200
  imu:
    min_rate_hz: 30.0
    max_gap_s: 0.1
    max_gap_fraction: 0.05
    reboot_backjump_s: 0.5
    max_accel_m_s2: 160.0
    max_gyro_rad_s: 35.0
    window_s: 1.0
    buffer_s: 10.0
  frontend:
    max_features: 200
    grid_rows: 6
    grid_cols: 8
    quality_level: 0.01
    min_distance_px: 15.0
    flat_gradient_grey_px: 1.8
    max_flat_fraction: 0.05
    klt_window_px: 15
    klt_levels: 3
    klt_levels_predicted: 1
    predict_flow: true
    affine_refine: true
    affine_window_px: 15
    affine_iterations: 15
    affine_eps_px: 0.02
    affine_max_last_step_px: 0.1
    affine_max_rms: 12.0
    affine_max_shift_px: 3.0
    affine_max_stretch: 3.0
    affine_reanchor_stretch: 1.3
    fb_max_px: 1.0
    ransac_px: 1.0
    rotation_check_px: 25.0
    keyframe_parallax_px: 12.0
    keyframe_min_tracks: 60
    opencv_threads: 1
  estimator:
    window_size: 12
    max_pending_frames: 3
    gyro_noise_rad_s_rt_hz: 0.002
    accel_noise_m_s2_rt_hz: 0.02
    gyro_bias_rw_rad_s2_rt_hz: 2.0e-05
    accel_bias_rw_m_s3_rt_hz: 0.0005
    pixel_sigma_px: 1.0
    huber_px: 2.0
    outlier_px: 6.0
    max_iterations: 4
    solver: lm_schur
    init_min_frames: 20
    init_attempt_every: 2
    init_retry_frames: 5
    init_window_frames: 24
    init_min_accel_std_m_s2: 0.15
    init_max_scale_rel_sigma: 0.25
    init_max_window_scale_rel_sigma: 0.05
    init_min_parallax_px: 15.0
    init_max_gyro_bias_rad_s: 0.03
    scale_min_accel_std_m_s2: 0.1
    scale_max_rel_sigma: 0.2
    min_landmark_obs: 3
    max_landmarks: 150
    min_depth_m: 0.3
    max_depth_m: 80.0
  ekf:
    min_observations: 3
    min_parallax_deg: 1.0
    max_rel_sigma: 0.2
    max_frames: 12
    pixel_sigma_px: 1.0
    pose_sigma_m: 0.02
    max_reproj_px: 3.0
  odometry:
    send: false
    max_scale_rel_sigma: 0.2
    jump_m: 0.5
  excitation:
    enabled: true
    period_s: 4.0
    depth: 0.8
mapping:
  resolution_m: 0.2
  size_m: 40.0
  cloud_stride_px: 4
  max_range_m: 15.0
  max_point_sigma_m: 0.3
  attitude_sigma_rad: 0.005
  min_range_m: 0.2
  ground_slope_limit_deg: 35.0
  obstacle_threshold_m: 0.12
  overhead_margin_m: 0.4
  ground_smoothing: true
  hidden_range_m: 10.0
  hidden_min_gap_m: 0.5
  hidden_spacing_factor: 3.0
  negative_obstacle_width_m: 0.8
  fusion_gate_sigma: 3.0
  ground_view_tol_deg: 3.0
  top_lower_min_points: 8
  top_lower_sparse_weight_inv: 10.0
  min_height_var_m2: 0.0004
  decay_var_rate_m2_s: 0.002
  unknown_var_m2: 0.36
  max_roughness_m: 0.08
  max_obstacle_height_m: 0.1
  hidden_cost: 3.0
  unknown_cost: 0.6
  unknown_allowance_m: 0.8
  copter_vertical_clearance_m: 0.8
  sigma_inflation_k: 1.0
  inflation_decay_m: 0.6
  inflation_weight: 1.0
planning:
  replan_hz: 5.0
  setpoint_hz: 10.0
  clearance_m: 0.3
  goal_tolerance_m: 0.5
  escape_radius_m: 2.0
  smoothing: true
  path_hysteresis: 0.3
  lookahead_m: 1.5
  min_lookahead_m: 0.4
  trusted_sigma_m: 0.3
  stop_margin_m: 0.5
  latency_s: 0.25
  min_trusted_range_m: 0.0
  max_lateral_accel_m_s2: 1.0
  max_climb_m_s: 1.0
  sharp_turn_deg: 45.0
  sharp_turn_speed_m_s: 0.5
  stuck_relax_after_s: 3.0
  recovery_clearance_m: 0.1
  no_route_back_up_after_s: 3.0
  no_route_back_up_m: 2.0
  no_progress_report_s: 10.0
safety:
  depth_max_age_s: 0.5
  depth_slow_age_s: 0.3
  map_max_age_s: 0.7
  pose_max_age_s: 0.3
  scale_max_age_s: 0.7
  vio_max_age_s: 0.5
  vio_attempt_max_age_s: 2.0
  imu_min_rate_hz: 30.0
  link_max_silence_s: 1.5
  vio_min_features: 20
  slow_speed_m_s: 0.5
  ekf_required_flags: 47
  ekf_bad_flags: 33920
  good_ticks_to_release: 10
  min_hold_s: 2.0
  descent_good_ticks: 5
  descent_max_slope_deg: 8.0
  descent_max_roughness_m: 0.05
  geofence_radius_m: 0.0
  geofence_max_height_m: 0.0
  guided_mode_names:
  - GUIDED
  hold_with_mode_change: false
  position_horizon_s: 1.0
  descent_max_obstacle_m: 0.15
  descent_min_known_fraction: 0.8
  descent_max_ground_sigma_m: 0.15
  descent_radius_m: 1.0

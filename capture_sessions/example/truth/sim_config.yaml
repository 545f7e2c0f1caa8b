# Simulator configuration that wrote this session.
seed: 0
name: example
room_size_m: [3.0, 2.5]
takes: 1
subject: sim-subject
outfits: [dark-jacket, white-shirt, red-sweater, blue-coat]
head_board: {dictionary: DICT_4X4_50, marker_length_m: 0.1, spacing_m: 0.2}
walker: {turning_rate: 0.15, step_min_m: 0.03, step_max_m: 0.04, step_hz: 25.0, margin_m: 0.4, head_height_m: 1.75,
  bob_m: 0.015, gait_hz: 1.8, tilt_max_rad: 0.08, board_yaw_offset_rad: 0.0}
ceiling:
  width_px: 800
  height_px: 600
  fps: 25.0
  codec: MJPG
  mount_height_m: 2.9
  distortion: [-0.12, 0.015, 0.0008, -0.0006, 0.0]
  mount_tilt_rad: 0.03
  noise_sigma: 1.5
  shutter: 0.35
  motion_blur: true
  drop_prob: 0.004
  drop_frames: []
  occlusions_per_min: 12.0
  timestamps: true
  supersample: 2
  rolling_shutter_readout: 0.0
wall: {width_px: 160, height_px: 120, fps: 25.0, codec: FFV1, region_width_m: 1.6, region_bottom_m: 0.2,
  camera_distance_m: 2.2, mean_level_dn: 120.0, noise_sigma: 2.0, flicker_amplitude: 0.0, flicker_hz: 0.35,
  rolling_shutter_readout: 0.0, timestamps: false, drop_prob: 0.0, lights: 3, grid_px: 10, ambient_ratio: 2.0,
  signal_gain: 1.0}
timing: {lead_in_s: 0.8, walk_s: 11.8, tail_s: 0.6, pulse_s: 0.2, pulses_per_mark: 3, train_gap_s: 0.213,
  start_spread_s: 0.8, max_drift_ppm: 200.0, host_latency_s: 0.012}
charuco_frames: 30

# Session manifest written by `rig simulate`. Paths are relative to this folder.
format_version: 1
name: example
room_size_m: [3.0, 2.5]
subject: sim-subject
notes: simulated by rig simulate (seed 0); ground truth in truth/
cameras:
  wall:
    source: 0
    fps: 25.0
    resolution: [160, 120]
    codec: FFV1
    settings: {auto_exposure: false, exposure_ms: 40.0, gain: 0.0, white_balance_k: 4500.0, autofocus: false}
    pulse_roi_px: [136, 96, 21, 21]
    rolling_shutter_readout: 0.0
    crop:
      square_px: [20, 0, 120]
  ceiling:
    source: 1
    fps: 25.0
    resolution: [800, 600]
    codec: MJPG
    settings: {auto_exposure: false, exposure_ms: 14.0, gain: 0.0, white_balance_k: 4500.0, autofocus: false}
    pulse_roi_px: [453, 144, 51, 51]
    rolling_shutter_readout: 0.0
boards: {head: calibration/head_board.yaml, floor: calibration/floor_board.yaml, charuco: calibration/charuco_board.yaml}
calibration: {ceiling_intrinsics: calibration/ceiling_camera_info.yaml, room: calibration/room.yaml, floor_image: calibration/floor_board.png,
  floor_board_pose: calibration/floor_board_pose.yaml, charuco_video: calibration/charuco.avi}
pulse_light: {port: /dev/ttyACM0, baud: 115200, pulse_s: 0.2, gap_s: 0.213, pulses: 3}
takes:
- {name: take01, wall: raw/take01/wall.mkv, ceiling: raw/take01/ceiling.avi, outfit: blue-coat, ceiling_timestamps: raw/take01/ceiling_timestamps.csv}

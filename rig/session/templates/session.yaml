# Session manifest of the nlos-rig capture rig: one per session folder.
# Layout: session.yaml (this file), calibration/ (boards, intrinsics, room.yaml), raw/<take>/ (videos).
# Paths are relative to this folder (absolute paths also work). Units: metres, seconds, pixels.
# Check it with `rig check <session folder>`; every mistake names the key and what was expected.

format_version: 1                  # manifest format; leave at 1
name: ""                           # session name, free text (rig init fills in the folder name)
subject: ""                        # default person carrying the head board (a take may override it)
outfit: ""                         # default clothing of that person (a take may override it)
notes: ""                          # free text: lighting, wall material, anything unusual

room_size_m: [4.0, 3.0]            # [W, D] metres: room extent along the relay wall (x) and away from it (y)
walking_area_m: null               # [x0, y0, x1, y1] room metres where people walk, inside the room; null: the
                                   # room less 0.4 m at every wall. rig check and rig calibrate room warn when
                                   # it is not all in the ceiling camera's view at head height, or the head
                                   # board's markers there are too small for the detector
subjects: {}                       # per person: {alice: {head_height_m: 1.62}} (the head board's height above
                                   # the floor, 0.3..2.5 m; a subject not listed here: 1.7 m)

cameras:                           # the two cameras of the rig, both required
  wall:                            # the camera filming the relay wall: the NLOS input
    source: 0                      # device index (0, 1, ...), device path (/dev/video0), video file or stream URL
    fps: 25.0                      # frames per second the camera is set to and the video is written at (> 0)
    resolution: [1280, 720]        # [width, height] pixels the camera delivers and the video holds
    codec: RAW                     # RAW (.rawv raw frames, lossless: keeps the faint wall signal; needs
                                   # W*H*3*fps bytes/s of disk, 69 MB/s at 720p25, 155 MB/s at 1080p25),
                                   # FFV1 (.mkv, lossless and about 2x smaller, but on a small PC it cannot
                                   # keep up live: about 22 fps at 720p on two cores; rig record checks),
                                   # MJPG (.avi, lossy), mp4v (.mp4, lossy, small; not for live recording)
    pixel_format: null             # pixel format asked of the device: YUYV (uncompressed), MJPG, ...; null: its default
    settings:                      # fixed camera settings; auto anything would change the wall's brightness mid-take
      auto_exposure: false         # keep false: auto exposure hides the signal the model looks for
      exposure_ms: 30.0            # fixed exposure in ms (> 0); at most the frame period 1000 / fps (40 ms at 25 fps)
      gain: 0.0                    # fixed sensor gain in device units (>= 0); 0 = least noise, raise only if too dark
      white_balance_k: 4600        # fixed white balance, colour temperature 1000..15000 K; null: the device's value
      autofocus: false             # keep false: focus hunting blurs frames
      focus: null                  # fixed focus in device units (>= 0); null: leave the device's value
    allow_auto_exposure: false     # true only to record with auto exposure on purpose (rig check flags it otherwise)
    pulse_roi_px: null             # [x, y, w, h] pixels: box where this camera sees the pulse light; null: not set yet
    rolling_shutter_readout: 0.0   # top-to-bottom readout time as a fraction of the frame period, in [0, 1);
                                   # 0: global shutter or unknown
    crop: null                     # wall region cut out for the dataset, pixels: {square_px: [x, y, size]}
                                   # (top-left corner and side) or {quad_px: [[x, y], [x, y], [x, y], [x, y]]}
                                   # (corners TL, TR, BR, BL); null: not set yet
  ceiling:                         # the camera on the ceiling looking down on the head board: the ground truth
    source: 1
    fps: 30.0
    resolution: [1920, 1080]       # must equal the image size of calibration.ceiling_intrinsics
    codec: MJPG                    # lossy is fine for marker tracking and keeps files small
    pixel_format: MJPG             # most USB cameras deliver 1080p30 only as MJPG
    settings:
      auto_exposure: false
      exposure_ms: 8.0             # short: sharp markers on a walking person
      gain: 0.0
      white_balance_k: 4600
      autofocus: false
      focus: null
    allow_auto_exposure: false
    pulse_roi_px: null             # [x, y, w, h] pixels where this camera sees the pulse light; null: not set yet
    rolling_shutter_readout: 0.0
    crop: null                     # not used for the ceiling camera

boards:                            # marker board YAML files (rig init writes these defaults; print them at 100 % scale)
  head: calibration/head_board.yaml        # board on the person's head; its origin is the tracked point
  floor: calibration/floor_board.yaml      # board laid on the floor to place the ceiling camera in the room; null: none
  charuco: calibration/charuco_board.yaml  # ChArUco board for the ceiling camera's intrinsics; null: none

# Calibration results and their inputs. Uncomment `calibration:` and each entry once that file exists.
# calibration:
#   ceiling_intrinsics: calibration/ceiling_camera_info.yaml   # ROS camera_info YAML of the ceiling camera
#   room: calibration/room.yaml                                # room size and ceiling camera pose in the room
#   charuco_video: calibration/charuco.mkv                     # ceiling video of the ChArUco board, moved around
#   floor_image: calibration/floor.png                         # ceiling image of the floor board
#   floor_board_pose: calibration/floor_board_pose.yaml        # where the floor board lies in the room frame

pulse_light:                       # the serial-driven light that flashes in both views to synchronise the streams
  port: /dev/ttyACM0               # serial port (Windows: COM3, ...)
  baud: 115200                     # serial baud rate (> 0)
  pulse_s: 0.2                     # how long each pulse stays on, seconds (> 0)
  gap_s: 1.0                       # dark time between pulses, seconds (>= 0)
  pulses: 1                        # pulses fired at each start and stop mark (a short train pins the sync
                                   # down when a camera's short exposure leaves gaps between frames)

quality:                           # what the labels must reach
  max_route_error_mm: 5.0          # a take whose expected route error (RMS, mm; `rig check`) exceeds this is flagged

# Recorded takes, in order. Replace [] with entries like this one (names: letters, digits, '_', '-', '.'):
#   - name: walk01
#     wall: raw/walk01/wall.rawv                         # wall video
#     ceiling: raw/walk01/ceiling.avi                    # ceiling video
#     wall_timestamps: raw/walk01/wall_timestamps.csv    # per-frame timestamps (live recordings); omit if none
#     ceiling_timestamps: raw/walk01/ceiling_timestamps.csv
#     subject: alice                                     # overrides the session's subject; omit to keep it
#     outfit: dark coat                                  # overrides the session's outfit; omit to keep it
#     notes: ""
#     exclude: "walker hid the pulse light"              # leave the take out of datasets (rig process says why)
takes: []                          # none recorded yet

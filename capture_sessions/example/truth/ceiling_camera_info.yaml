image_width: 800
image_height: 600
camera_name: ceiling
camera_matrix:
  rows: 3
  cols: 3
  data: [301.47, 0.0, 399.5, 0.0, 302.07294, 299.5, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.12, 0.015, 0.0008, -0.0006, 0.0]
notes: simulator ground truth

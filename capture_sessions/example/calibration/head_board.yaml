dictionary: DICT_4X4_50
marker_length_m: 0.1
markers:
- id: 0
  center_m: [-0.1, 0.1]
- id: 1
  center_m: [0.1, 0.1]
- id: 2
  center_m: [0.1, -0.1]
- id: 3
  center_m: [-0.1, -0.1]

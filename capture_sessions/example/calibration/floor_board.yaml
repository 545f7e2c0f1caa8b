dictionary: DICT_4X4_50
marker_length_m: 0.15
markers:
- id: 10
  center_m: [-0.2, 0.2]
- id: 11
  center_m: [0.2, 0.2]
- id: 12
  center_m: [0.2, -0.2]
- id: 13
  center_m: [-0.2, -0.2]

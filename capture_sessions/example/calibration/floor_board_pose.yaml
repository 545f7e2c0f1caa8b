board_to_room:
  rotation:
  - [0.9899692220599101, -0.14128318857562736, 0.0]
  - [0.14128318857562736, 0.9899692220599101, 0.0]
  - [0.0, 0.0, 1.0]
  translation_m: [1.3457920491256927, 1.317058277793087, 0.0]
notes: p_room = rotation @ p_board + translation_m; board u, v on the floor, w up

{squares_x: 7, squares_y: 5, square_length_m: 0.04, marker_length_m: 0.03, dictionary: DICT_5X5_100}

# GridWorld-CE at the tiny model's resolution (112x112, StreamVLN's squashed 640x480 / 79 deg intrinsics).
sim:
  height: 112
  width: 112

# RxR-CE as the RxR-Habitat challenge runs it (docs/streamvln_facts.md, "RxR-CE settings"), the Habitat worker's
# `--settings rxr-habitat`: 30 degree turns, camera (and agent) 0.88 m, no sliding, 500 steps, depth to 5 m.
# GridWorld-CE leaves two of the challenge's settings as they are: its navigable floor is eroded by the 0.1 m
# radius its scenes are built with (the challenge's agent is 0.18 m), and its depth starts at 0 m (0.5 m there).
sim:
  height: 480
  width: 640
  squash_from: [480, 640]
  turn_angle: 30.0
  camera_height: 0.88
  allow_sliding: false
  max_steps: 500
  max_depth: 5.0

# RxR-CE as StreamVLN scores it (docs/streamvln_facts.md, "RxR-CE settings"): its R2R simulator settings, the
# Habitat worker's `--settings streamvln`. 640x480 observations, hfov 79, 15 degree turns, camera 1.25 m,
# sliding on, 500 steps, depth to 10 m.
sim:
  height: 480
  width: 640
  squash_from: [480, 640]
  turn_angle: 15.0
  camera_height: 1.25
  allow_sliding: true
  max_steps: 500
  max_depth: 10.0

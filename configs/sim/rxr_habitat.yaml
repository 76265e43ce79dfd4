# RxR-CE as the RxR-Habitat challenge runs it (docs/streamvln_facts.md, "RxR-CE settings"), the Habitat worker's
# `--settings rxr-habitat`: 30 degree turns, camera (and agent) 0.88 m, agent radius 0.18 m (the navigable floor
# is computed for it when a scene loads), no sliding, 500 steps, depth 0.5-5 m. The agent's depth range is the
# sensor's, so voxel pruning treats both clip values as no surface (docs/streamvln_facts.md, "Depth sensor").
sim:
  height: 480
  width: 640
  squash_from: [480, 640]
  turn_angle: 30.0
  camera_height: 0.88
  agent_radius: 0.18
  allow_sliding: false
  max_steps: 500
  min_depth: 0.5
  max_depth: 5.0
agent:
  min_depth: 0.5
  max_depth: 5.0

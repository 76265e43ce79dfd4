# Habitat-shaped observations (docs/streamvln_facts.md, "Habitat settings"): 640x480, hfov 79, no squash.
sim:
  height: 480
  width: 640
  squash_from: [480, 640]

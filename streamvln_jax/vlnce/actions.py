"""Habitat's discrete VLN-CE actions (docs/streamvln_facts.md, "Actions"): the ids every back-end, the
dialogue text and the wire protocol share."""

STOP, FORWARD, LEFT, RIGHT = 0, 1, 2, 3
NUM_ACTIONS = 4
ACTION_NAMES = ("STOP", "FORWARD", "TURN LEFT", "TURN RIGHT")  # indexed by id

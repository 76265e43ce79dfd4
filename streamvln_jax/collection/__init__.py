"""Training data from the simulator: oracle and DAgger trajectories in the StreamVLN trajectory format
(docs/data_format.md), which the training pipeline reads unchanged.

    collection.episode   one trajectory: the expert's labels, DAgger's policy turns, DART-style noise
    collection.log       the resumable collection log of a trajectory folder (the commit point of every episode)
    collection.collect   `collect`: a folder's claim, lock, episodes to do, and the loop that writes them
    collection.cli       the `streamvln-jax collect` subcommand
"""

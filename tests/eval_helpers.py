"""Shared fixtures of the eval tests, built once per pytest process: a small GridWorld-CE dataset (2 scenes) and
tiny random checkpoints (model.yaml + params/ + tokenizer)."""

from __future__ import annotations

import functools
import os
import tempfile

from streamvln_jax.testing import ONE_LAYER, tiny_config, write_tiny_checkpoint
from streamvln_jax.vlnce.episodes import load_episodes


@functools.lru_cache(maxsize=None)
def dataset() -> str:
    """2 scenes x 4 episodes: train (scene 0) and val_unseen (scene 1)."""
    from streamvln_jax.sim.episodes_gen import make_dataset

    out = tempfile.mkdtemp(prefix="eval_ds_")
    make_dataset(out, num_scenes=2, episodes_per_scene=4, seed=11, val_fraction=0.5, progress=False)
    return out


def episodes_path(split: str = "val_unseen") -> str:
    return os.path.join(dataset(), "episodes", split, f"{split}.json.gz")


def scenes_dir() -> str:
    return os.path.join(dataset(), "scenes")


def all_episodes() -> list:
    """Both splits, so batches mix the two scenes."""
    return load_episodes(episodes_path("train")) + load_episodes(episodes_path("val_unseen"))


# The checkpoints' model has one layer each (tests/test_agent.py checks the 2-layer model's cached turns against a
# full recomputation).
CHECKPOINT_MODEL = tiny_config(*ONE_LAYER).model


@functools.lru_cache(maxsize=None)
def checkpoint(never_stop: bool = True) -> str:
    return write_tiny_checkpoint(tempfile.mkdtemp(prefix="eval_ckpt_"), CHECKPOINT_MODEL, never_stop=never_stop)


def assert_ran_to_the_end(records: list, max_steps: int) -> None:
    """Every episode ran to its STOP or to its own step limit (sim.max_steps), never short of both."""
    for r in records:
        assert r["steps"] == len(r["actions"]), r["episode_id"]
        assert r["steps"] == max_steps or r["actions"][-1:] == [0], (r["episode_id"], r["steps"], r["actions"][-3:])

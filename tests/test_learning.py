"""Training learns from pixels: the trainer, on a trajectory folder whose every frame's colour names the action
taken after it, fits the first action of every turn, and its choices follow the frames when two windows trade
them. A change that breaks the path from pixels to actions (frames, placeholders, the vision tower, the splice,
the labels, the optimizer) fails here."""

from __future__ import annotations

import numpy as np
import pytest

from streamvln_jax import testing
from streamvln_jax.data.pipeline import geometry_from_config, make_train_pipeline
from streamvln_jax.data.trajectories import load_trajectories
from streamvln_jax.model import load_pretrained
from streamvln_jax.text.tokenizer import load_tokenizer
from streamvln_jax.train import probes
from streamvln_jax.train.trainer import RunOptions, run_training
from train_helpers import small_window_config, write_action_coded_dataset, write_tokenizer

STEPS = 60


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    root = tmp_path_factory.mktemp("learning")
    data = write_action_coded_dataset(root / "data", episodes=8, length=8)  # one 2-turn window each
    tokenizer = load_tokenizer(write_tokenizer(root / "tokenizer"))
    config = small_window_config(*testing.ONE_LAYER, "train.batch_size=8", f"train.steps={STEPS}",
                         f"train.checkpoint_every={STEPS}", "train.warmup_ratio=0.1")
    pipeline = make_train_pipeline(config, tokenizer, [data], batch_size=8)
    run_training(config, lambda: iter(pipeline.dataset), root / "run",
                 RunOptions(total_steps=STEPS, progress=False, async_checkpoints=False), tokenizer)
    model_cfg, params = load_pretrained(str(root / "run"), "float32")
    episodes = load_trajectories([data]).episodes
    samples = probes.window_samples(episodes, tokenizer, geometry_from_config(config), max(config.data.length_buckets))
    return config, model_cfg, params, tokenizer, samples


def test_fits_the_first_action_of_every_turn(fitted):
    config, model_cfg, params, tokenizer, samples = fitted
    forward = probes.action_forward(model_cfg)
    report = probes.teacher_forced(forward, params, samples, tokenizer, config)
    assert report["windows"] == 8 and int(np.sum(report["first_of_turn_confusion"])) == 16
    assert report["first_of_turn_accuracy"] == 1.0, report["first_of_turn_confusion"]


def test_choices_follow_swapped_frames(fitted):
    """Each window takes the frames of another: a model that reads its frames changes
    its first action exactly where the partner's frame shows another colour (the label is the colour)."""
    config, model_cfg, params, tokenizer, samples = fitted
    partner = probes.swap_partners(samples)
    assert all(j >= 0 for j in partner)
    first_labels = [_first_of_turn_labels(s, tokenizer) for s in samples]
    expected = np.mean(np.concatenate([first_labels[i] != first_labels[j] for i, j in enumerate(partner)]))
    assert expected > 0.3  # the data gives the check something to see
    report = probes.frame_swap_sensitivity(probes.action_forward(model_cfg), params, samples, tokenizer, config)
    assert report["first_of_turn_tokens"] == 16
    assert report["sensitivity"] == pytest.approx(expected, abs=1 / 16)


def _first_of_turn_labels(sample: dict, tokenizer) -> np.ndarray:
    """The action index of the first supervised action token of each turn, read from the sample's labels."""
    from streamvln_jax.text.tokenizer import action_token_ids

    to_action = {int(t): a for a, t in enumerate(action_token_ids(tokenizer))}
    labels = np.asarray(sample["labels"])
    is_action = np.isin(labels, list(to_action))
    starts = is_action & ~np.concatenate([[False], is_action[:-1]])
    return np.array([to_action[int(t)] for t in labels[starts]])

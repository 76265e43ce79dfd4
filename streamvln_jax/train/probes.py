"""What a trained model has learned, measured teacher-forced on window samples built as the trainer builds them.

* `teacher_forced`: the greedy choice among the 4 action tokens at every supervised action token against its
  label (confusion matrix, per-action recall, the first action of each turn apart) and the cross-entropy of the
  action tokens and of the other supervised tokens.
* `frame_swap_sensitivity`: the share of first-of-turn choices that change when two windows with the same text
  frame roles trade their frames. About 0 means the model ignores its pictures and answers from the text alone.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Callable, Iterator, NamedTuple, Sequence

import numpy as np

from streamvln_jax.vlnce import actions

ACTION_NAMES = tuple(name.removeprefix("TURN ") for name in actions.ACTION_NAMES)  # STOP FORWARD LEFT RIGHT


def action_forward(model_cfg) -> Callable:
    """A jitted fn(params, batch, action_ids) -> (per-token CE, shifted targets, greedy action index)."""
    import jax
    import jax.numpy as jnp

    from streamvln_jax.model import logits_from_hidden
    from streamvln_jax.train.step import forward_hidden, shift_labels

    @jax.jit
    def fn(params, batch, action_ids):
        hidden = forward_hidden(model_cfg, params, batch)
        logits = logits_from_hidden(model_cfg, params, hidden)
        targets = shift_labels(batch["labels"])
        picked = jnp.take_along_axis(logits, jnp.maximum(targets, 0)[..., None], axis=-1)[..., 0]
        ce = jax.nn.logsumexp(logits, axis=-1) - picked
        choice = jnp.argmax(logits[..., action_ids], axis=-1)  # the agent decodes over the 4 action tokens
        return ce, targets, choice

    return fn


def window_samples(episodes, tokenizer, geometry, max_tokens: int, seed: int = 0) -> list[dict]:
    """Every window sample of `episodes`, built as the training pipeline builds them (no augmentation); the
    conjunction phrases come from a fixed seed per sample so every checkpoint sees the same tokens."""
    from streamvln_jax.data.pipeline import WindowBuilder
    from streamvln_jax.data.windows import window_specs

    builder = WindowBuilder(episodes=episodes, tokenizer=tokenizer, geometry=geometry, max_tokens=max_tokens)
    specs = window_specs([e.actions for e in episodes], [len(e.instructions) for e in episodes],
                         geometry.num_frames)
    out = []
    for k, spec in enumerate(specs):
        sample = builder(np.asarray(spec, np.int64), np.random.default_rng([seed, k]))
        if "skipped" not in sample:
            out.append(sample)
    return out


class TokenChoices(NamedTuple):
    """One sample's teacher-forced answers, per token position."""

    ce: np.ndarray  # float [T]
    label: np.ndarray  # int [T]: action index 0..3 of the target, -1 where the target is no action token
    choice: np.ndarray  # int [T]: greedy action index
    first_of_turn: np.ndarray  # bool [T]: the target is the first action token of a turn
    supervised: np.ndarray  # bool [T]


def _choices(forward, params, samples: Sequence[dict], tokenizer, config, batch_size: int) -> Iterator[TokenChoices]:
    import jax.numpy as jnp

    from streamvln_jax.data.windows import collate
    from streamvln_jax.text.dialogue import IGNORE_INDEX
    from streamvln_jax.text.tokenizer import action_token_ids, special_ids
    from streamvln_jax.train.step import select_batch

    action_ids = np.asarray(action_token_ids(tokenizer), np.int32)
    lookup = np.full(int(max(action_ids.max(), config.model.llm.vocab_size)) + 1, -1, np.int64)
    lookup[action_ids] = np.arange(4)
    pad = special_ids(tokenizer).pad
    for i in range(0, len(samples), batch_size):
        group = list(samples[i: i + batch_size])
        real = len(group)
        group += [group[-1]] * (batch_size - real)  # one batch shape; the repeats are dropped below
        batch = collate(group, config.data.length_buckets, config.data.max_frames_per_sample,
                        config.model.vision.image_size, pad)
        ce, targets, choice = map(np.asarray, forward(params, {k: jnp.asarray(v) for k, v in select_batch(batch).items()},
                                                      jnp.asarray(action_ids)))
        for row in range(real):
            label = np.where(targets[row] >= 0, lookup[np.maximum(targets[row], 0)], -1)
            # the first action token of a turn: the token before it (its input) is not an action token
            first = (label >= 0) & ~np.isin(batch["input_ids"][row], action_ids)
            yield TokenChoices(ce[row], label, choice[row], first, targets[row] != IGNORE_INDEX)


def accuracy(confusion: np.ndarray) -> float:
    return float(np.trace(confusion) / max(confusion.sum(), 1))


def recall(confusion: np.ndarray) -> dict:
    return {name: (float(confusion[a, a] / confusion[a].sum()) if confusion[a].sum() else None)
            for a, name in enumerate(ACTION_NAMES)}


def teacher_forced(forward, params, samples: Sequence[dict], tokenizer, config, batch_size: int = 8) -> dict:
    """Confusion matrices (label x greedy choice) at every supervised action token and at the first action of
    each turn, their accuracy and per-action recall, and the mean CE of action and of other supervised tokens."""
    confusion = np.zeros((4, 4), np.int64)
    first = np.zeros((4, 4), np.int64)
    ce_action = ce_other = 0.0
    n_action = n_other = 0
    for t in _choices(forward, params, samples, tokenizer, config, batch_size):
        is_action = t.label >= 0
        other = t.supervised & ~is_action
        ce_action += float(t.ce[is_action].sum())
        ce_other += float(t.ce[other].sum())
        n_action += int(is_action.sum())
        n_other += int(other.sum())
        np.add.at(confusion, (t.label[is_action], t.choice[is_action]), 1)
        np.add.at(first, (t.label[t.first_of_turn], t.choice[t.first_of_turn]), 1)
    return {"confusion": confusion.tolist(), "first_of_turn_confusion": first.tolist(),
            "accuracy": accuracy(confusion), "first_of_turn_accuracy": accuracy(first),
            "recall": recall(confusion), "first_of_turn_recall": recall(first),
            "ce_action_tokens": ce_action / max(n_action, 1), "ce_other_tokens": ce_other / max(n_other, 1),
            "action_tokens": n_action, "other_tokens": n_other, "windows": len(samples)}


def swap_partners(samples: Sequence[dict]) -> list[int]:
    """For each sample, another sample with as many frames in the same roles (memory frames exist exactly in the
    windows that start after step 0) whose frames differ, cycling within each such group; -1 where there is
    none. Trading frames keeps each sample's own tokens: its placeholder slots index frame slots, not pixels."""
    groups = defaultdict(list)
    for i, s in enumerate(samples):
        groups[(len(s["frames"]), int(s["sample_id"][2]) > 0)].append(i)
    partner = [-1] * len(samples)
    for members in groups.values():
        for k, i in enumerate(members):
            for step in range(1, len(members)):
                j = members[(k + step) % len(members)]
                if not np.array_equal(samples[i]["frames"], samples[j]["frames"]):
                    partner[i] = j
                    break
    return partner


def frame_swap_sensitivity(forward, params, samples: Sequence[dict], tokenizer, config, batch_size: int = 8) -> dict:
    """The share of first-of-turn greedy choices that change when each window's frames are replaced by those of
    a partner window (`swap_partners`); the text, labels and positions stay."""
    partner = swap_partners(samples)
    kept = [i for i, j in enumerate(partner) if j >= 0]
    if not kept:
        return {"sensitivity": None, "first_of_turn_tokens": 0, "windows": 0}
    original = [samples[i] for i in kept]
    swapped = [dict(samples[i], frames=samples[partner[i]]["frames"]) for i in kept]
    changed = total = 0
    for a, b in zip(_choices(forward, params, original, tokenizer, config, batch_size),
                    _choices(forward, params, swapped, tokenizer, config, batch_size)):
        changed += int((a.choice[a.first_of_turn] != b.choice[b.first_of_turn]).sum())
        total += int(a.first_of_turn.sum())
    return {"sensitivity": changed / max(total, 1), "first_of_turn_tokens": total, "windows": len(kept)}

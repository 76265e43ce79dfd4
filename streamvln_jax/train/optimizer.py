"""AdamW with per-part learning rates, the official warm-up + cosine-with-min-lr schedule, clipping, freezing.

Parts are the top-level names of the params tree: vision, projector, llm (model/params.py). The official
`mm_tunable_parts` names select which parts train (docs/streamvln_facts.md, "Training hyper-parameters"); a frozen part
goes through `optax.set_to_zero` inside `optax.multi_transform`, so it holds no optimizer state.

Vision-tower LR (docs/streamvln_facts.md, "Training hyper-parameters" caveat): the release script asks for 5e-6, but
DeepSpeed's single param group means the tower very likely trained at 2e-5. `train.vision_learning_rate` gives either:
5e-6 (the script's intent, our default) or 2e-5 (what probably ran).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import optax

from streamvln_jax.config import ModelConfig, TrainConfig
from streamvln_jax.errors import UserError

# The official mm_tunable_parts names -> our top-level params keys
# (docs/streamvln_facts.md, "Training hyper-parameters").
TUNABLE_PARTS = {"mm_vision_tower": "vision", "mm_mlp_adapter": "projector", "mm_language_model": "llm"}
PARTS = ("vision", "projector", "llm")
FROZEN = "frozen"


def trainable_parts(train_cfg: TrainConfig) -> tuple[str, ...]:
    unknown = sorted(set(train_cfg.tunable_parts) - set(TUNABLE_PARTS))
    if unknown:
        raise UserError(f"train.tunable_parts: unknown {unknown}; use any of {sorted(TUNABLE_PARTS)}")
    chosen = {TUNABLE_PARTS[name] for name in train_cfg.tunable_parts}
    if not chosen:
        raise UserError("train.tunable_parts is empty: nothing would train")
    return tuple(p for p in PARTS if p in chosen)


def part_learning_rates(train_cfg: TrainConfig) -> dict[str, float]:
    return {"vision": train_cfg.vision_learning_rate, "projector": train_cfg.projector_learning_rate,
            "llm": train_cfg.learning_rate}


def warmup_steps(train_cfg: TrainConfig, total_steps: int) -> int:
    # docs/streamvln_facts.md, "Training hyper-parameters": warm-up steps = ceil(warmup_ratio * total).
    return math.ceil(train_cfg.warmup_ratio * total_steps)


def lr_lambda(train_cfg: TrainConfig, total_steps: int):
    """The multiplier of HF's `cosine_with_min_lr` (docs/streamvln_facts.md, "Training hyper-parameters"), a function of
    the update count (0-based): linear from 0 over the warm-up, then min_rate + (1 - min_rate) * 0.5 * (1 + cos(pi *
    progress)), min_rate = min_learning_rate / learning_rate, shared by every part."""
    warm = warmup_steps(train_cfg, total_steps)
    min_rate = train_cfg.min_learning_rate / train_cfg.learning_rate

    def multiplier(step):
        step = jnp.asarray(step, jnp.float32)
        warm_mult = step / max(1, warm)
        progress = (step - warm) / max(1, total_steps - warm)
        cosine = min_rate + (1.0 - min_rate) * 0.5 * (1.0 + jnp.cos(jnp.pi * progress))
        return jnp.where(step < warm, warm_mult, cosine)

    return multiplier


def schedules(train_cfg: TrainConfig, total_steps: int) -> dict[str, optax.Schedule]:
    mult = lr_lambda(train_cfg, total_steps)
    return {part: (lambda step, peak=peak: peak * mult(step)) for part, peak in part_learning_rates(train_cfg).items()}


def _param_tree(model_cfg: ModelConfig) -> dict:
    from streamvln_jax.model.params import abstract_params

    return abstract_params(model_cfg)


def decay_mask(model_cfg: ModelConfig) -> dict:
    """HF decays everything except biases and norm weights; with weight_decay 0 (the default) it is moot.
    Trees (not callables) so `optax.tree_map_params` can walk the state."""
    def keep(path, _):
        name = jax.tree_util.keystr(path)
        return not any(tag in name for tag in ("bias", "norm", "ln1", "ln2"))

    return jax.tree_util.tree_map_with_path(keep, _param_tree(model_cfg))


def param_labels(model_cfg: ModelConfig, train_cfg: TrainConfig) -> dict:
    chosen = trainable_parts(train_cfg)
    return {part: jax.tree.map(lambda _, p=part: p if p in chosen else FROZEN, sub)
            for part, sub in _param_tree(model_cfg).items()}


def make_optimizer(train_cfg: TrainConfig, total_steps: int, model_cfg: ModelConfig) -> optax.GradientTransformation:
    """optax chain: global-norm clipping, then AdamW per trainable part; frozen parts set_to_zero.

    Frozen parts reach the optimizer as zero gradients (the train step differentiates only the trainable parts),
    so the clipping norm is the norm over the trainable parameters, as with HF (frozen params have no grads)."""
    if total_steps <= 0:
        raise UserError(f"train.steps: the schedule needs a positive number of steps, got {total_steps}")
    if train_cfg.grad_clip < 0:
        raise UserError(f"train.grad_clip must be >= 0, got {train_cfg.grad_clip}")
    chosen = trainable_parts(train_cfg)
    scheds = schedules(train_cfg, total_steps)
    mask = decay_mask(model_cfg)
    transforms = {FROZEN: optax.set_to_zero()}
    for part in chosen:
        transforms[part] = optax.adamw(scheds[part], b1=train_cfg.b1, b2=train_cfg.b2, eps=train_cfg.eps,
                                       weight_decay=train_cfg.weight_decay, mask=mask)
    clip = optax.clip_by_global_norm(train_cfg.grad_clip) if train_cfg.grad_clip > 0 else optax.identity()
    return optax.chain(clip, optax.multi_transform(transforms, param_labels(model_cfg, train_cfg)))


def learning_rates_at(train_cfg: TrainConfig, total_steps: int, step) -> dict[str, jax.Array]:
    return {part: sched(step) for part, sched in schedules(train_cfg, total_steps).items()}

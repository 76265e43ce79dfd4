"""Optimizer: the official schedule (docs/streamvln_facts.md, "Training hyper-parameters"),
per-part learning rates, freezing, clipping."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from streamvln_jax.config import TrainConfig, load_config
from streamvln_jax.errors import UserError
from streamvln_jax.model.params import abstract_params
from streamvln_jax.train import optimizer as opt_lib
from train_helpers import TINY

MODEL = load_config(TINY).model


def reference_lr(step, total, peak, min_lr, ratio):
    """HF get_cosine_with_min_lr_schedule_with_warmup, written out
    (docs/streamvln_facts.md, "Training hyper-parameters")."""
    warm = math.ceil(ratio * total)
    if step < warm:
        return peak * step / max(1, warm)
    progress = (step - warm) / max(1, total - warm)
    min_rate = min_lr / 2e-5
    return peak * (min_rate + (1 - min_rate) * 0.5 * (1 + math.cos(math.pi * progress)))


def test_official_schedule_matches_reference_formula():
    tc = TrainConfig()  # the paper's numbers: 2e-5 / 5e-6, warm-up 0.075, min 1.85e-5
    total = 1000
    sched = opt_lib.schedules(tc, total)
    assert opt_lib.warmup_steps(tc, total) == 75  # ceil(0.075 * 1000)
    for step in [0, 1, 37, 74, 75, 76, 500, 999, 1000]:
        for part, peak in [("llm", 2e-5), ("vision", 5e-6), ("projector", 2e-5)]:
            want = reference_lr(step, total, peak, 1.85e-5, 0.075)
            assert float(sched[part](step)) == pytest.approx(want, rel=1e-5, abs=1e-12), (part, step)
    assert float(sched["llm"](total)) == pytest.approx(1.85e-5, rel=1e-5)  # decays only to min_lr


def _random_grads(seed=0):
    shapes = abstract_params(MODEL, "float32")
    leaves, treedef = jax.tree.flatten(shapes)
    rng = np.random.default_rng(seed)
    return jax.tree.unflatten(treedef, [jnp.asarray(rng.standard_normal(s.shape), jnp.float32) for s in leaves])


def _first_update(tc, grads):
    opt = opt_lib.make_optimizer(tc, total_steps=10, model_cfg=MODEL)

    @jax.jit  # one compile instead of one eager op per leaf
    def first(grads):
        params = jax.tree.map(jnp.zeros_like, grads)
        state = opt.init(params)
        return state, opt.update(grads, state, params)[0]

    state, updates = first(grads)
    return opt, state, updates


def test_first_adam_step_uses_each_parts_learning_rate():
    # Adam's first update is -lr * g / (|g| + eps) (bias-corrected moments), with g clipped to global norm 1.
    tc = TrainConfig(learning_rate=3e-4, vision_learning_rate=1e-4, projector_learning_rate=2e-4,
                     min_learning_rate=3e-5, warmup_ratio=0.0)
    grads = _random_grads()
    _, _, updates = _first_update(tc, grads)
    norm = np.sqrt(sum(np.sum(np.square(np.asarray(g, np.float64))) for g in jax.tree.leaves(grads)))
    scale = min(1.0, 1.0 / norm)
    for part, lr in [("vision", 1e-4), ("projector", 2e-4), ("llm", 3e-4)]:
        for u, g in zip(jax.tree.leaves(updates[part]), jax.tree.leaves(grads[part])):
            g = np.asarray(g, np.float64) * scale
            np.testing.assert_allclose(np.asarray(u), -lr * g / (np.abs(g) + 1e-8), rtol=1e-4, atol=1e-10)


def test_frozen_parts_get_zero_updates_and_no_state():
    tc = TrainConfig(tunable_parts=("mm_mlp_adapter", "mm_language_model"), warmup_ratio=0.0)
    grads = _random_grads()
    opt, state, updates = _first_update(tc, grads)
    assert all(float(jnp.abs(u).max()) == 0.0 for u in jax.tree.leaves(updates["vision"]))
    assert any(float(jnp.abs(u).max()) > 0.0 for u in jax.tree.leaves(updates["llm"]))
    n_vision = sum(x.size for x in jax.tree.leaves(grads["vision"]))
    n_trainable = sum(x.size for x in jax.tree.leaves(grads)) - n_vision
    state_size = sum(x.size for x in jax.tree.leaves(state) if x.ndim > 0)
    assert state_size == 2 * n_trainable  # Adam mu + nu for trainable params only


def test_clipping_bounds_the_global_norm():
    # make_optimizer clips first: an all-vision-frozen update of huge grads equals Adam on the clipped grads.
    tc = TrainConfig(grad_clip=1.0, warmup_ratio=0.0, learning_rate=1.0, min_learning_rate=1.0,
                     projector_learning_rate=1.0, vision_learning_rate=1.0, eps=1.0)
    grads = jax.tree.map(lambda g: 10.0 * g, _random_grads())
    _, _, updates = _first_update(tc, grads)
    norm = np.sqrt(sum(np.sum(np.square(np.asarray(g, np.float64))) for g in jax.tree.leaves(grads)))
    for u, g in zip(jax.tree.leaves(updates), jax.tree.leaves(grads)):
        g = np.asarray(g, np.float64) / norm  # clipped to global norm 1
        np.testing.assert_allclose(np.asarray(u), -g / (np.abs(g) + 1.0), rtol=1e-4, atol=1e-9)


def test_bad_tunable_parts_and_steps_are_named():
    with pytest.raises(UserError, match="tunable_parts"):
        opt_lib.trainable_parts(TrainConfig(tunable_parts=("mm_vision",)))
    with pytest.raises(UserError, match="train.steps"):
        opt_lib.make_optimizer(TrainConfig(), 0, MODEL)
    both = dataclasses.replace(TrainConfig(), tunable_parts=("mm_language_model",))
    assert opt_lib.trainable_parts(both) == ("llm",)

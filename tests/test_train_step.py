"""The train step: blockwise, shifted, masked CE against a plain full-logits reference; a (2,2,2) mesh with gradient
accumulation equals the single-device step."""

import jax
import numpy as np
import pytest

from streamvln_jax.model.params import host_init_params
from streamvln_jax.train import optimizer as opt_lib
from streamvln_jax import sharding as shd
from streamvln_jax.train import step as step_lib
from streamvln_jax.train.synthetic import SyntheticWindows
from streamvln_jax.testing import ONE_LAYER
from train_helpers import small_window_config


def reference_loss(hidden_logits: np.ndarray, labels: np.ndarray, weights: dict | None = None) -> tuple[float, float]:
    """HF causal-LM loss written out: position j predicts labels[j+1]; -100 ignored; mean over the batch, each
    target weighted by weights.get(target, 1)."""
    total, count = 0.0, 0.0
    b, t, _ = hidden_logits.shape
    for row in range(b):
        for j in range(t - 1):
            target = labels[row, j + 1]
            if target == -100:
                continue
            logits = hidden_logits[row, j].astype(np.float64)
            log_z = np.log(np.sum(np.exp(logits - logits.max()))) + logits.max()
            w = (weights or {}).get(int(target), 1.0)
            total += w * (log_z - logits[target])
            count += w
    return total / count, count


def test_blocked_loss_matches_full_logits_reference():
    config = small_window_config()
    batch = next(SyntheticWindows(config, batch_size=2, num_windows=2, frames=2))
    params = host_init_params(config.model, 0, "float32")

    @jax.jit
    def both(params, batch):
        hidden = step_lib.forward_hidden(config.model, params, batch)
        from streamvln_jax.model import logits_from_hidden

        full = logits_from_hidden(config.model, params, hidden)
        blocked = step_lib.loss_sum(config.model, params, batch, block=8)
        return full, blocked, step_lib.supervised_count(batch["labels"])

    full, blocked, count = jax.device_get(both(params, step_lib.select_batch(batch)))
    want, want_count = reference_loss(np.asarray(full), batch["labels"])
    assert step_lib.block_size(batch["labels"].shape[1], 8) < batch["labels"].shape[1]  # several blocks ran
    assert int(count) == want_count
    assert float(blocked) / float(count) == pytest.approx(want, rel=1e-5)  # float32 logsumexp vs float64


def test_weighted_tokens_give_the_weighted_mean_and_the_step_reports_the_plain_count():
    """train.stop_loss_weight's mechanism: one token id's CE counts w times in the sum and in the denominator."""
    config = small_window_config("train.batch_size=2", *ONE_LAYER)
    batch = next(SyntheticWindows(config, batch_size=2, num_windows=2, frames=2))
    params = host_init_params(config.model, 0, "float32")
    targets = batch["labels"][:, 1:]
    token = int(np.bincount(targets[targets >= 0]).argmax())  # the most frequent supervised token
    weighted = ((token, 4.0),)

    @jax.jit
    def both(params, batch):
        hidden = step_lib.forward_hidden(config.model, params, batch)
        from streamvln_jax.model import logits_from_hidden

        return (logits_from_hidden(config.model, params, hidden),
                step_lib.loss_sum(config.model, params, batch, block=8, weighted_tokens=weighted),
                step_lib.supervised_count(batch["labels"], weighted))

    full, total, count = jax.device_get(both(params, step_lib.select_batch(batch)))
    want, want_count = reference_loss(np.asarray(full), batch["labels"], {token: 4.0})
    plain, plain_count = reference_loss(np.asarray(full), batch["labels"])
    assert float(count) == pytest.approx(want_count) and want_count > plain_count
    assert float(total) / float(count) == pytest.approx(want, rel=1e-5)
    assert abs(want - plain) > 1e-3  # the weight changed the loss

    mesh = shd.make_mesh(config.mesh, jax.devices()[:1])
    optimizer = opt_lib.make_optimizer(config.train, 10, config.model)
    step = step_lib.make_train_step(config, mesh, optimizer, 10, weighted_tokens=weighted)
    state = step_lib.init_state(config, mesh, optimizer, params=params)
    _, metrics = jax.device_get(step(state, shd.global_batch(mesh, step_lib.select_batch(batch))))
    assert metrics["loss"] == pytest.approx(want, rel=1e-5)
    assert metrics["supervised_tokens"] == plain_count


def _one_step(config, devices, batch):
    mesh = shd.make_mesh(config.mesh, devices)
    optimizer = opt_lib.make_optimizer(config.train, 10, config.model)
    state = step_lib.init_state(config, mesh, optimizer)
    step = step_lib.make_train_step(config, mesh, optimizer, 10)
    state, metrics = step(state, shd.global_batch(mesh, step_lib.select_batch(batch)))
    return jax.device_get(state.params), jax.device_get(metrics)


def test_mesh_222_with_accumulation_equals_single_device_step():
    common = ["train.batch_size=8", "train.warmup_ratio=0", "train.eps=1e-3", *ONE_LAYER]
    single = small_window_config(*common, "mesh.data=1", "mesh.fsdp=1", "mesh.tensor=1")
    sharded = small_window_config(*common, "mesh.data=2", "mesh.fsdp=2", "mesh.tensor=2", "train.grad_accum=2")
    batch = next(SyntheticWindows(single, batch_size=8, num_windows=8, frames=2))
    p1, m1 = _one_step(single, jax.devices()[:1], batch)
    p8, m8 = _one_step(sharded, jax.devices()[:8], batch)
    assert m8["loss"] == pytest.approx(m1["loss"], rel=1e-5)
    assert m8["grad_norm"] == pytest.approx(m1["grad_norm"], rel=1e-4)
    assert m8["supervised_tokens"] == m1["supervised_tokens"]
    # Tolerance 1e-4 * lr (observed max 3e-8 at lr 1e-3): float32 reductions in another order; eps=1e-3 keeps
    # the first Adam step well conditioned for near-zero gradients.
    lr = single.train.learning_rate
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(p1)[0], jax.tree.leaves(p8)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=1e-4 * lr,
                                   err_msg=jax.tree_util.keystr(path))
    moved = max(float(np.abs(a - b).max()) for a, b in
                zip(jax.tree.leaves(p1), jax.tree.leaves(host_init_params(single.model, 42, "float32"))))
    assert moved > 0.5 * lr  # the step really updated the params


def test_stop_loss_weight_names_the_key_when_it_cannot_apply():
    from streamvln_jax.errors import UserError
    from streamvln_jax.train.trainer import weighted_tokens

    assert weighted_tokens(small_window_config(), None) == ()  # the default weight needs nothing
    with pytest.raises(UserError, match="train.stop_loss_weight needs the tokenizer"):
        weighted_tokens(small_window_config("train.stop_loss_weight=3"), None)
    with pytest.raises(UserError, match="train.stop_loss_weight must be > 0"):
        weighted_tokens(small_window_config("train.stop_loss_weight=0"), None)

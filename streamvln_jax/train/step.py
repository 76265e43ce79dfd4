"""The train step: the inference model functions (encode_frames, splice_visual, decoder_hidden,
logits_from_hidden), a blockwise float32 cross-entropy, gradient accumulation, AdamW; jitted with explicit
shardings and a donated state.

Loss normalisation: the summed token cross-entropy over the supervised tokens of the GLOBAL batch (all
micro-batches, all devices) divided by their count (with train.stop_loss_weight: the weighted sum over the summed
weights). The official run
(docs/streamvln_facts.md, "Training hyper-parameters") averaged per micro-batch of 2 windows, divided by the
accumulation steps and averaged over 32 ranks, which weights a token in a short window more than one in a long window.
The global token mean is independent of how the batch is split (devices, accumulation), which is what makes the mesh and
accumulation tests exact; the two differ only in the per-window weighting.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from streamvln_jax.config import Config, ModelConfig
from streamvln_jax.model import decoder_hidden, embed_tokens, encode_frames, logits_from_hidden, splice_visual
from streamvln_jax.model.params import abstract_params, host_init_params
from streamvln_jax.text.dialogue import IGNORE_INDEX
from streamvln_jax.train import optimizer as opt_lib
from streamvln_jax import sharding as shd

# Sequence positions per float32 logits block (B * 128 * 152064 * 4 bytes at 7B). Supervised positions come
# first, so it is also the granularity of the skipping: the collected windows supervise 72 tokens on average
# (tools/bench_train.py --padding).
LOGITS_BLOCK = 128

# The batch contract of the data pipeline: key -> ndim (fixed shapes per bucket).
BATCH_KEYS = {"input_ids": 2, "labels": 2, "attention_mask": 2, "positions": 2, "visual_index": 2, "frames": 5,
              "frame_mask": 2}


class TrainState(NamedTuple):
    step: jax.Array  # int32 scalar: updates done
    params: dict  # master weights (TrainConfig.master_dtype)
    opt_state: Any


# ------------------------------------------------------------------------------------------------ forward + loss


def _no_constraint(x: jax.Array) -> jax.Array:
    return x


def batch_constraint(mesh: Mesh | None):
    """Pin activations to batch sharding over (data, fsdp). Without it GSPMD may shard the hidden dim like the
    FSDP-sharded weights and replicate the batch (8x the activation memory on 8 devices)."""
    if mesh is None:
        return _no_constraint

    def constrain(x):
        return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, P(shd.BATCH_AXES)))

    return constrain


def encode_used_frames(cfg: ModelConfig, params: dict, frames: jax.Array, frame_mask: jax.Array,
                       constrain=_no_constraint) -> jax.Array:
    """Visual tokens [B, F * tokens_per_frame, D] of every frame slot (unused slots are never gathered). All slots
    go through the tower: with the unused second half skipped under a lax.cond on frame_mask, the two-process
    tensor-parallel launch test (tests/test_launch_scripts.py) gave NaN losses in one of three runs, from the first
    step whose rows disagreed about that half; the cond stays out until that is understood."""
    b, f, s = frames.shape[:3]
    out = encode_frames(cfg, params, constrain(frames.reshape(b * f, s, s, 3)))  # uint8: normalised on the device
    return constrain(out.reshape(b, f * cfg.tokens_per_frame, -1))


def forward_hidden(cfg: ModelConfig, params: dict, batch: dict, constrain=_no_constraint) -> jax.Array:
    """Final-normed hidden [B, T, D] of a training window: the used frame slots through the tower, spliced into
    the token embeddings, one causal forward."""
    visual = encode_used_frames(cfg, params, batch["frames"], batch["frame_mask"], constrain)
    embeds = constrain(splice_visual(embed_tokens(cfg, params, batch["input_ids"]), visual, batch["visual_index"]))
    return constrain(decoder_hidden(cfg, params, embeds, batch["attention_mask"], batch["positions"]))


def shift_labels(labels: jax.Array) -> jax.Array:
    """targets[j] = labels[j + 1] (HF shifts inside the loss, docs/streamvln_facts.md, "Dialogue template and labels");
    the last position is ignored."""
    pad = jnp.full_like(labels[:, :1], IGNORE_INDEX)
    return jnp.concatenate([labels[:, 1:], pad], axis=1)


def block_size(length: int, limit: int = LOGITS_BLOCK) -> int:
    """The largest divisor of the sequence length that is at most `limit`."""
    return max(c for c in range(1, min(length, limit) + 1) if length % c == 0)


def cross_entropy_rows(cfg: ModelConfig, params: dict, hidden: jax.Array, targets: jax.Array,
                       block: int = LOGITS_BLOCK, weighted_tokens: tuple = ()) -> jax.Array:
    """Summed float32 token CE over targets != IGNORE_INDEX (each weighted by `token_weights`), logits built one
    sequence block at a time and recomputed in the backward pass, so the [B, T, vocab] logits never exist at
    once. float32 [B], one sum per row.

    Each row's supervised positions are first moved to its front (a stable sort; the sum does not depend on the
    order). The first block always runs; the others (a plain scan) only when some row supervises more than one
    block's worth of tokens (one lax.cond): a window supervises its few reply tokens, so the lm_head usually
    runs on one block instead of the whole window. One cond around the rest, not one per block: with a cond per block
    and one per frame slot, XLA:CPU's step at Qwen2-0.5B widths held 12.7 GiB of temporaries instead of 4.8 (a
    cond inside a loop keeps what it closes over, the weights, once per iteration for the backward pass)."""
    b, t, d = hidden.shape
    c = block_size(t, block)
    order = jnp.argsort(targets == IGNORE_INDEX, axis=1, stable=True)  # supervised (False) first
    hidden = jnp.take_along_axis(hidden, order[..., None], axis=1)
    targets = jnp.take_along_axis(targets, order, axis=1)

    @jax.checkpoint
    def block_loss(h, tgt):
        logits = logits_from_hidden(cfg, params, h)  # float32
        picked = jnp.take_along_axis(logits, jnp.maximum(tgt, 0)[..., None], axis=-1)[..., 0]
        per_token = jax.nn.logsumexp(logits, axis=-1) - picked
        return jnp.sum(token_weights(tgt, weighted_tokens) * per_token, axis=-1)

    def blocks_loss(h, tgt):
        n = h.shape[1] // c
        xs = (h.reshape(b, n, c, d).swapaxes(0, 1), tgt.reshape(b, n, c).swapaxes(0, 1))
        total, _ = jax.lax.scan(lambda acc, x: (acc + block_loss(*x), None), jnp.zeros((b,), jnp.float32), xs)
        return total

    first = block_loss(hidden[:, :c], targets[:, :c])
    if c == t:
        return first
    rest = jax.lax.cond(jnp.any(targets[:, c:] != IGNORE_INDEX), blocks_loss,
                        lambda h, tgt: jnp.zeros((b,), jnp.float32), hidden[:, c:], targets[:, c:])
    return first + rest


def cross_entropy_sum(cfg: ModelConfig, params: dict, hidden: jax.Array, targets: jax.Array,
                      block: int = LOGITS_BLOCK, weighted_tokens: tuple = ()) -> jax.Array:
    return jnp.sum(cross_entropy_rows(cfg, params, hidden, targets, block, weighted_tokens))


def token_weights(targets: jax.Array, weighted_tokens: tuple = ()) -> jax.Array:
    """float32 loss weight per target: 0 for IGNORE_INDEX, `w` for a target in `weighted_tokens` ((id, w)
    pairs, e.g. the STOP action token's), 1 otherwise."""
    weights = (targets != IGNORE_INDEX).astype(jnp.float32)
    for token_id, weight in weighted_tokens:
        weights = jnp.where(targets == token_id, jnp.float32(weight), weights)
    return weights


def loss_rows(cfg: ModelConfig, params: dict, batch: dict, block: int = LOGITS_BLOCK,
              constrain=_no_constraint, weighted_tokens: tuple = ()) -> jax.Array:
    """The summed CE of every row, float32 [B]."""
    hidden = forward_hidden(cfg, params, batch, constrain)
    return cross_entropy_rows(cfg, params, hidden, shift_labels(batch["labels"]), block, weighted_tokens)


def loss_sum(cfg: ModelConfig, params: dict, batch: dict, block: int = LOGITS_BLOCK,
             constrain=_no_constraint, weighted_tokens: tuple = ()) -> jax.Array:
    return jnp.sum(loss_rows(cfg, params, batch, block, constrain, weighted_tokens))


def source_metrics(batch: dict, row_loss: jax.Array, weighted_tokens: tuple, num_sources: int) -> dict:
    """float32 [num_sources] sums by batch["source"]: summed CE and loss weight (their ratio is the source's
    loss), real tokens and rows."""
    def by_source(x):
        return jax.ops.segment_sum(x, batch["source"], num_segments=num_sources)

    weights = jnp.sum(token_weights(shift_labels(batch["labels"]), weighted_tokens), axis=1)
    return {"source_loss_sum": by_source(row_loss), "source_weight": by_source(weights),
            "source_tokens": by_source(jnp.sum(batch["attention_mask"], axis=1).astype(jnp.float32)),
            "source_samples": by_source(jnp.ones_like(row_loss))}


def supervised_count(labels: jax.Array, weighted_tokens: tuple = ()) -> jax.Array:
    """The loss's denominator: the summed weights of the supervised targets (their count when unweighted)."""
    return jnp.sum(token_weights(shift_labels(labels), weighted_tokens))


# ------------------------------------------------------------------------------------------------ the step


def cast_tree(tree: Any, dtype: str) -> Any:
    dt = jnp.dtype(dtype)
    return jax.tree.map(lambda x: x.astype(dt) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def split_micro_batches(batch: dict, accum: int, mesh: Mesh | None) -> dict:
    """[B, ...] -> [accum, B/accum, ...] with micro-batch a = rows a, a+accum, ..., so every device keeps
    its own rows in every micro-batch (no resharding when the batch is split over data/fsdp)."""
    def split(x):
        y = x.reshape(x.shape[0] // accum, accum, *x.shape[1:]).swapaxes(0, 1)
        if mesh is not None:
            y = jax.lax.with_sharding_constraint(y, NamedSharding(mesh, P(None, shd.BATCH_AXES)))
        return y

    return {k: split(v) for k, v in batch.items()}


def train_step(state: TrainState, batch: dict, *, config: Config, optimizer: optax.GradientTransformation,
               total_steps: int, mesh: Mesh | None = None, block: int = LOGITS_BLOCK, weighted_tokens: tuple = (),
               num_sources: int = 1):
    """One update. weighted_tokens: (token id, loss weight) pairs (train.stop_loss_weight); the loss is the
    weighted mean over the global batch's supervised tokens. num_sources > 1: the batch has "source" [B] and the
    metrics add `source_metrics`."""
    cfg, tc = config.model, config.train
    trainable = opt_lib.trainable_parts(tc)
    frozen = {k: cast_tree(v, cfg.dtype) for k, v in state.params.items() if k not in trainable}
    count = jnp.maximum(supervised_count(batch["labels"], weighted_tokens), 1.0)
    constrain = batch_constraint(mesh)

    def micro_loss(train_params, micro):
        params = {**cast_tree(train_params, cfg.dtype), **frozen}  # bf16 compute, float32 grads
        rows = loss_rows(cfg, params, micro, block, constrain, weighted_tokens)
        return jnp.sum(rows) / count, rows

    grad_fn = jax.value_and_grad(micro_loss, has_aux=True)
    train_params = {k: state.params[k] for k in trainable}
    if tc.grad_accum == 1:
        (loss, rows), grads = grad_fn(train_params, batch)
    else:
        def body(carry, micro):
            loss_acc, grad_acc = carry
            (loss_m, rows_m), grads_m = grad_fn(train_params, micro)
            return (loss_acc + loss_m, jax.tree.map(jnp.add, grad_acc, grads_m)), rows_m

        zeros = jax.tree.map(jnp.zeros_like, train_params)
        micro = split_micro_batches(batch, tc.grad_accum, mesh)
        (loss, grads), rows = jax.lax.scan(body, (jnp.zeros((), jnp.float32), zeros), micro)
        rows = rows.swapaxes(0, 1).reshape(-1)  # [accum, B/accum] back to batch rows (split_micro_batches)

    full_grads = {k: grads[k] if k in trainable else jax.tree.map(jnp.zeros_like, v)
                  for k, v in state.params.items()}
    updates, opt_state = optimizer.update(full_grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    lrs = opt_lib.learning_rates_at(tc, total_steps, state.step)
    metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads), "lr": lrs["llm"], "lr_vision": lrs["vision"],
               "supervised_tokens": supervised_count(batch["labels"]),  # the plain count, whatever the weights
               "tokens": jnp.sum(batch["attention_mask"]).astype(jnp.float32)}
    if num_sources > 1:
        metrics |= source_metrics(batch, rows, weighted_tokens, num_sources)
    return TrainState(state.step + 1, params, opt_state), metrics


# ------------------------------------------------------------------------------------------------ shardings + jit


def state_shardings(config: Config, mesh: Mesh, optimizer: optax.GradientTransformation) -> TrainState:
    """Params FSDP/tensor-sharded by the rules table; optimizer moments follow their params; counts replicated."""
    params_sh = shd.param_shardings(config.model, mesh)
    abstract = abstract_params(config.model, config.train.master_dtype)
    opt_abstract = jax.eval_shape(optimizer.init, abstract)
    rep = shd.replicated(mesh)
    by_path = {_dict_keys(path): (leaf, sh) for path, leaf, sh in _leaves_with_paths(abstract, params_sh)}

    def follow_param(path, leaf):
        # An optimizer leaf whose dict-key path ends with a param's path and has its shape is that param's moment.
        keys = _dict_keys(path)
        for start in range(len(keys)):
            match = by_path.get(keys[start:])
            if match is not None and match[0].shape == leaf.shape:
                return match[1]
        return rep

    opt_sh = jax.tree_util.tree_map_with_path(follow_param, opt_abstract)
    return TrainState(rep, params_sh, opt_sh)


def _dict_keys(path) -> tuple:
    return tuple(k.key for k in path if isinstance(k, jax.tree_util.DictKey))


def _leaves_with_paths(tree: Any, shardings: Any):
    paths_leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    for (path, leaf), sh in zip(paths_leaves, jax.tree.leaves(shardings)):
        yield path, leaf, sh


def abstract_state(config: Config, optimizer: optax.GradientTransformation, shardings: TrainState) -> TrainState:
    abstract = abstract_params(config.model, config.train.master_dtype)
    shapes = TrainState(jax.ShapeDtypeStruct((), jnp.int32), abstract, jax.eval_shape(optimizer.init, abstract))
    return jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), shapes, shardings)


def batch_keys(num_sources: int = 1) -> dict:
    """BATCH_KEYS, with "source" [B] for a mixture of several sources."""
    return {**BATCH_KEYS, "source": 1} if num_sources > 1 else BATCH_KEYS


def batch_shardings(mesh: Mesh, num_sources: int = 1) -> dict:
    return {k: shd.batch_sharding(mesh, nd) for k, nd in batch_keys(num_sources).items()}


def check_batch_size(config: Config, mesh: Mesh) -> None:
    from streamvln_jax.errors import UserError

    rows, accum, dp = config.train.batch_size, config.train.grad_accum, shd.data_parallel_size(mesh)
    if accum < 1 or rows % (accum * dp):
        raise UserError(f"train.batch_size={rows} must divide by train.grad_accum ({accum}) x data*fsdp ({dp})")


def make_train_step(config: Config, mesh: Mesh, optimizer: optax.GradientTransformation, total_steps: int,
                    shardings: TrainState | None = None, block: int = LOGITS_BLOCK, weighted_tokens: tuple = (),
                    num_sources: int = 1):
    """jit(train_step) with explicit in/out shardings; the state argument is donated."""
    check_batch_size(config, mesh)
    shardings = shardings or state_shardings(config, mesh, optimizer)
    fn = functools.partial(train_step, config=config, optimizer=optimizer, total_steps=total_steps, mesh=mesh,
                           block=block, weighted_tokens=tuple(weighted_tokens), num_sources=num_sources)
    return jax.jit(fn, in_shardings=(shardings, batch_shardings(mesh, num_sources)),
                   out_shardings=(shardings, shd.replicated(mesh)), donate_argnums=0)


def init_state(config: Config, mesh: Mesh, optimizer: optax.GradientTransformation, params: dict | None = None,
               shardings: TrainState | None = None) -> TrainState:
    """A fresh state: random params from train.seed, or the given (already loaded) params; optimizer init."""
    shardings = shardings or state_shardings(config, mesh, optimizer)
    master = config.train.master_dtype

    def build(p):
        return TrainState(jnp.zeros((), jnp.int32), p, optimizer.init(p))

    if params is None:
        params = host_init_params(config.model, config.train.seed, master)
    params = place(cast_tree(params, master), shardings.params)
    return jax.jit(build, in_shardings=(shardings.params,), out_shardings=shardings)(params)


def place(tree: Any, shardings: Any) -> Any:
    """Host arrays (identical on every process) -> global arrays with the given shardings (multi-host safe)."""
    def put(x, sharding):
        if isinstance(x, jax.Array):
            return jax.device_put(x, sharding)  # already global (a loaded checkpoint): reshard on device
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree.map(put, tree, shardings)


def select_batch(batch: dict, num_sources: int = 1) -> dict:
    """The keys the step consumes (a pipeline may add bookkeeping keys)."""
    keys = batch_keys(num_sources)
    missing = sorted(set(keys) - set(batch))
    if missing:
        from streamvln_jax.errors import UserError

        raise UserError(f"batch: missing key(s) {missing}; expected {sorted(keys)}")
    return {k: batch[k] for k in keys}

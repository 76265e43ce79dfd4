"""StreamVLN as a Flax NNX module: a thin view over our param dict, for Flax users (the `[flax]` extra).

The path map is the identity: the `nnx.Param` at attribute path `vision.layers.q_kernel` holds the array
`params["vision"]["layers"]["q_kernel"]`, for every leaf of `model.param_specs` (attribute names are the dict's
keys; nothing is renamed or reshaped; JAX arrays are held as they are, NumPy ones, as `load_pretrained` returns,
are put on the default device). `StreamVLN.params()` gives the dict back. Every call runs our
functional model (`streamvln_jax.model`, and the training forward and loss of `streamvln_jax.train.step`), so
the sharding rules, the converter, the exporter and the optimizer's part labels all apply to it unchanged.
This is the only module that imports flax (docs/architecture.md, "Flax NNX").
"""

from __future__ import annotations

import os

import jax
import optax
from flax import nnx

from streamvln_jax import model as M
from streamvln_jax.config import ModelConfig
from streamvln_jax.train import step as train_step


class ParamGroup(nnx.Module):
    """One level of the params dict: a sub-dict becomes a ParamGroup attribute, an array an nnx.Param."""

    def __init__(self, tree: dict):
        for key, value in tree.items():
            setattr(self, key, ParamGroup(value) if isinstance(value, dict) else nnx.Param(jax.numpy.asarray(value)))


class StreamVLN(nnx.Module):
    """`StreamVLN(config, params)` over an existing params dict, `StreamVLN(config, rngs=nnx.Rngs(0))` with
    `model.init_params`, or `StreamVLN.from_pretrained(folder)` (a folder `model.load_pretrained` reads)."""

    def __init__(self, config: ModelConfig, params: dict | None = None, *, rngs: nnx.Rngs | None = None):
        if params is None:
            if rngs is None:
                raise ValueError("StreamVLN needs params or rngs (nnx.Rngs) to initialise them")
            params = M.init_params(config, rngs.params())
        self.config = config  # a frozen dataclass: static
        for part, tree in params.items():
            setattr(self, part, ParamGroup(tree))

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, dtype: str | None = None) -> StreamVLN:
        config, params = M.load_pretrained(path, dtype)
        return cls(config, params)

    def params(self) -> dict:
        """Our params dict of the current values (the arrays the nnx.Params hold)."""
        return nnx.to_pure_dict(nnx.state(self, nnx.Param))

    def __call__(self, batch: dict) -> jax.Array:
        """Final-normed hidden states [B, T, D] of a training window (frames, input_ids, visual_index,
        attention_mask, positions: `train.step.forward_hidden`)."""
        return train_step.forward_hidden(self.config, self.params(), batch)

    def logits(self, hidden: jax.Array) -> jax.Array:
        return M.logits_from_hidden(self.config, self.params(), hidden)

    def encode_frames(self, pixels: jax.Array) -> jax.Array:
        """uint8 frames [N, S, S, 3] -> visual tokens [N, tokens_per_frame, D]."""
        return M.encode_frames(self.config, self.params(), pixels)

    def loss(self, batch: dict, frozen: tuple[str, ...] = (), weighted_tokens: tuple = ()) -> jax.Array:
        """The trainer's loss: weighted mean cross-entropy over the batch's supervised tokens; the parts named
        in `frozen` ("vision", "projector", "llm") get no gradient, as the trainer's frozen parts."""
        params = {k: jax.lax.stop_gradient(v) if k in frozen else v for k, v in self.params().items()}
        count = jax.numpy.maximum(train_step.supervised_count(batch["labels"], weighted_tokens), 1.0)
        return train_step.loss_sum(self.config, params, batch, weighted_tokens=weighted_tokens) / count


def over_state(tx: optax.GradientTransformation) -> optax.GradientTransformation:
    """Our optax transformation (`train.optimizer.make_optimizer`: labels and masks are dicts shaped like the
    params) applied to the nnx.State of StreamVLN's Params, which is what `nnx.Optimizer` passes it: each State
    is read as our params dict and the updates are put back in the State's structure. Same maths, same state."""

    def init(params):
        return tx.init(nnx.to_pure_dict(params))

    def update(updates, state, params=None):
        pure = None if params is None else nnx.to_pure_dict(params)
        new, state = tx.update(nnx.to_pure_dict(updates), state, pure)
        out = jax.tree.map(lambda x: x, updates)  # a new State of the same structure
        nnx.replace_by_pure_dict(out, new)
        return out, state

    return optax.GradientTransformation(init, update)

"""Small fixtures shared by the tests and tools/: the tiny config, random weights, the never-stop head and a tiny
checkpoint folder that `eval --policy`, `collect --policy` and `serve --checkpoint` load.

Random weights here are for exercising code paths (shapes, caches, windows), not for any quality number.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from streamvln_jax.config import Config, ModelConfig, load_config

TINY_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "tiny.yaml"
# Overrides for tests where depth adds nothing (two paths through the same layers, or the machinery around the
# model): every program compiles about a third faster. The layer axis is still stacked, scanned and sharded.
ONE_LAYER = ("model.llm.num_layers=1", "model.vision.num_layers=1")


def tiny_config(*overrides: str) -> Config:
    """configs/tiny.yaml (a 2-layer model, 112 px frames) with `section.key=value` overrides."""
    return load_config(str(TINY_CONFIG), list(overrides))


def random_params(model_config: ModelConfig, seed: int = 0, scale: float = 0.1) -> dict:
    """model.init_params' distribution (normal * scale; ones / zeros where the spec says), float32 NumPy leaves
    drawn on the host: jax.random per leaf costs tens of seconds of compiles on a busy 2-core machine."""
    from streamvln_jax.model.params import _is_spec, param_specs

    rng = np.random.default_rng(seed)
    leaves, treedef = jax.tree.flatten(param_specs(model_config), is_leaf=_is_spec)

    def make(spec):
        if spec.init in ("zeros", "ones"):
            return np.full(spec.shape, 1.0 if spec.init == "ones" else 0.0, np.float32)
        return (scale * rng.standard_normal(spec.shape)).astype(np.float32)

    return jax.tree.unflatten(treedef, [make(s) for s in leaves])


def never_stop_head(params: dict, tokenizer) -> dict:
    """The same model with a head whose greedy choice is never STOP: STOP's lm_head column is 0 and LEFT's minus
    FORWARD's, so max(FORWARD, LEFT) >= 0 = STOP's logit. Episodes run to the step limit (window starts, memory,
    many turns); the rest of the network stays random. NumPy or JAX leaves (also under jit)."""
    from streamvln_jax.text.tokenizer import action_token_ids

    stop, forward, left, _ = action_token_ids(tokenizer)
    head = params["llm"]["lm_head"]
    if isinstance(head, jax.Array):
        head = head.at[:, stop].set(0).at[:, left].set(-head[:, forward])
    else:
        head = np.array(head)
        head[:, stop] = 0
        head[:, left] = -head[:, forward]
    return {**params, "llm": {**params["llm"], "lm_head": head}}


def write_tiny_checkpoint(path: str, model_config: ModelConfig, never_stop: bool = True, seed: int = 0,
                          scale: float = 0.1) -> str:
    """model.yaml + params/ (model.save_pretrained) + a tiny tokenizer trained on the GridWorld-CE instruction
    corpus; random_params(seed, scale), with never_stop_head unless never_stop=False."""
    from streamvln_jax.model import save_pretrained
    from streamvln_jax.sim.episodes_gen import instruction_corpus
    from streamvln_jax.text.tokenizer import build_tiny_tokenizer

    tokenizer = build_tiny_tokenizer(instruction_corpus(), vocab_size=model_config.llm.vocab_size, out_dir=path)
    params = random_params(model_config, seed, scale)
    if never_stop:
        params = never_stop_head(params, tokenizer)
    save_pretrained(path, model_config, params)
    return str(path)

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
    corpus; float32 host_init_params(seed, scale), with never_stop_head unless never_stop=False."""
    from streamvln_jax.model import host_init_params, save_pretrained
    from streamvln_jax.sim.episodes_gen import instruction_corpus
    from streamvln_jax.text.tokenizer import build_tiny_tokenizer

    tokenizer = build_tiny_tokenizer(instruction_corpus(), vocab_size=model_config.llm.vocab_size, out_dir=path)
    params = host_init_params(model_config, seed, "float32", scale)
    if never_stop:
        params = never_stop_head(params, tokenizer)
    save_pretrained(path, model_config, params)
    return str(path)


def camera_like(rng, height: int = 480, width: int = 640) -> np.ndarray:
    """uint8 [H, W, 3]: a smooth random colour field plus fine noise, so JPEG and H.264 work on it as on a camera
    image."""
    from PIL import Image

    coarse = rng.integers(0, 256, (height // 32 + 2, width // 32 + 2, 3)).astype(np.uint8)
    smooth = np.asarray(Image.fromarray(coarse).resize((width, height), Image.BICUBIC), np.int16)
    return np.clip(smooth + rng.integers(-12, 13, smooth.shape), 0, 255).astype(np.uint8)

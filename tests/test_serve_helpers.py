"""Helpers for the server and worker tests (no tests here): a tiny random checkpoint folder written quickly."""

import jax
import numpy as np

from streamvln_jax import model as M
from streamvln_jax.model.params import _is_spec, param_specs
from streamvln_jax.text.tokenizer import action_token_ids, build_tiny_tokenizer

CORPUS = ["walk past the red sofa and stop at the door.", "turn left into the kitchen and stop.",
          "go up to the table then turn right.", "exit the bedroom and wait by the plant."]


def numpy_params(model_config, seed: int = 0, scale: float = 0.1) -> dict:
    """model.init_params' distribution (normal * scale, ones / zeros where the spec says) drawn with NumPy:
    jax.random per leaf costs ~30 s of compiles on a busy 2-core machine."""
    rng = np.random.default_rng(seed)
    specs = param_specs(model_config)
    leaves, treedef = jax.tree.flatten(specs, is_leaf=_is_spec)

    def make(spec):
        if spec.init in ("zeros", "ones"):
            return np.full(spec.shape, 1.0 if spec.init == "ones" else 0.0, np.float32)
        return (scale * rng.standard_normal(spec.shape)).astype(np.float32)

    return jax.tree.unflatten(treedef, [make(s) for s in leaves])


def write_tiny_checkpoint(path: str, model_config, never_stop: bool = True) -> str:
    """model.yaml + params/ + a tiny tokenizer. never_stop: STOP's lm_head column is 0 and LEFT's minus
    FORWARD's, so greedy decoding never picks STOP and sessions run many turns."""
    tokenizer = build_tiny_tokenizer(CORPUS, vocab_size=model_config.llm.vocab_size, out_dir=path)
    params = numpy_params(model_config)
    if never_stop:
        stop, forward, left, _ = action_token_ids(tokenizer)
        head = params["llm"]["lm_head"]
        head[:, stop] = 0.0
        head[:, left] = -head[:, forward]
    M.save_pretrained(path, model_config, params)
    return path

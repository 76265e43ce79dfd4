"""Converted checkpoints: a folder with `model.yaml` (our ModelConfig), `params/` (orbax) and tokenizer files."""

from __future__ import annotations

import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import yaml

from streamvln_jax.config import ConfigError, ModelConfig, model_config_from_dict, to_dict
from streamvln_jax.errors import UserError
from streamvln_jax.model.params import abstract_params
from streamvln_jax.vlnce.files import atomic_write

MODEL_CONFIG_FILE = "model.yaml"
PARAMS_DIR = "params"


def save_params(path: str | os.PathLike, params: dict) -> None:
    import orbax.checkpoint as ocp

    with ocp.StandardCheckpointer() as ckpt:
        ckpt.save(Path(path).absolute(), params)


def save_pretrained(path: str | os.PathLike, cfg: ModelConfig, params: dict) -> None:
    """Write model.yaml and params/ under path (which must not hold params yet)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    with atomic_write(str(path / MODEL_CONFIG_FILE)) as f:
        yaml.safe_dump(to_dict(cfg), f, sort_keys=False)
    save_params(path / PARAMS_DIR, params)


def load_model_config(path: str | os.PathLike) -> ModelConfig:
    file = Path(path) / MODEL_CONFIG_FILE
    if not file.is_file():
        raise UserError(f"{path}: not a converted checkpoint (no {MODEL_CONFIG_FILE}); run `streamvln-jax convert`")
    with open(file) as f:
        try:
            return model_config_from_dict(yaml.safe_load(f) or {}, str(file))
        except ConfigError as e:
            raise UserError(str(e)) from None


def load_pretrained(path: str | os.PathLike, dtype: str | None = None, shardings=None) -> tuple[ModelConfig, dict]:
    """(config, params) of a converted checkpoint; params cast to `dtype` (default the config's param_dtype):
    global arrays laid out by `shardings` (a pytree like params) when given, else host NumPy arrays for the
    caller to place (StreamingAgent puts them on its device or mesh). Never the layout the checkpoint was saved
    with: that ties the arrays to the writer's mesh, which this machine may not have, and a trained and an
    untrained checkpoint of one model would compile separate executables of the same program."""
    import orbax.checkpoint as ocp

    cfg = load_model_config(path)
    params_dir = Path(path).absolute() / PARAMS_DIR
    if not params_dir.is_dir():
        raise UserError(f"{path}: no {PARAMS_DIR}/ folder in the checkpoint")
    target = abstract_params(cfg, dtype)
    if shardings is None:
        target = jax.tree.map(lambda a: np.empty(a.shape, a.dtype), target)  # restores as NumPy
    else:
        target = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), target, shardings)
    with ocp.StandardCheckpointer() as ckpt:
        params = ckpt.restore(params_dir, target)
    if dtype is not None:
        params = jax.tree.map(lambda x: x.astype(jnp.dtype(dtype)), params)
    return cfg, params

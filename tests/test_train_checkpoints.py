"""Starting from a converted checkpoint (params only): the train state holds its params as float32 master weights
with fresh optimizer state; a checkpoint of another shape is refused with a message naming it."""

import dataclasses

import jax
import numpy as np
import pytest

from streamvln_jax.errors import UserError
from streamvln_jax.model import save_pretrained
from streamvln_jax.train import checkpoints as ckpt_lib
from streamvln_jax.model.params import host_init_params
from streamvln_jax.train import optimizer as opt_lib
from streamvln_jax import sharding as shd
from streamvln_jax.train import step as step_lib
from streamvln_jax.train.synthetic import SyntheticWindows
from streamvln_jax.train.trainer import _restore_or_init
from train_helpers import small_window_config


def _init_from(tmp_path, config, saved_cfg):
    params = host_init_params(saved_cfg.model, 7, "bfloat16")
    save_pretrained(tmp_path / "converted", saved_cfg.model, params)
    config = dataclasses.replace(config, train=dataclasses.replace(config.train,
                                                                   init_checkpoint=str(tmp_path / "converted")))
    mesh = shd.make_mesh(config.mesh, jax.devices()[:2])
    optimizer = opt_lib.make_optimizer(config.train, 10, config.model)
    shardings = step_lib.state_shardings(config, mesh, optimizer)
    manager = ckpt_lib.TrainCheckpoints(tmp_path / "ckpts", every=5, keep=1, async_save=False)
    try:
        state, resumed = _restore_or_init(config, mesh, optimizer, shardings, manager,
                                          SyntheticWindows(config, 2, num_windows=2))
    finally:
        manager.close()
    return params, state, resumed


def test_init_checkpoint_gives_params_and_fresh_optimizer(tmp_path):
    config = small_window_config("mesh.fsdp=2")
    saved, state, resumed = _init_from(tmp_path, config, config)
    assert resumed is None and int(state.step) == 0
    for a, b in zip(jax.tree.leaves(saved), jax.tree.leaves(state.params)):
        assert b.dtype == np.float32
        np.testing.assert_array_equal(np.asarray(b), np.asarray(a, np.float32))  # bf16 -> f32 is exact
    assert all(float(np.abs(np.asarray(x)).max()) == 0.0 for x in jax.tree.leaves(state.opt_state) if x.ndim > 0)
    q = state.params["llm"]["layers"]["q_kernel"]
    assert q.sharding.spec == jax.sharding.PartitionSpec(None, "fsdp", None, None)  # placed FSDP-sharded


def test_init_checkpoint_of_another_shape_is_refused(tmp_path):
    config = small_window_config("mesh.fsdp=2")
    other = small_window_config("model.llm.num_layers=1")
    with pytest.raises(UserError, match="init_checkpoint"):
        _init_from(tmp_path, config, other)

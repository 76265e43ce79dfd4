"""Equal work: one train step of ours and one of the official approach (transformers' LlavaOnevision, its causal-LM
loss, torch.optim.AdamW; train/torch_step.py) from the same weights on the same real batch give the same loss and
the same updated params. The weights are a random checkpoint written by transformers and converted by ours."""

from pathlib import Path

import jax
import numpy as np
import pytest

pytest.importorskip("torch")

from streamvln_jax import sharding as shd
from streamvln_jax.convert.converter import convert
from streamvln_jax.convert.tiny_writer import write_with_transformers
from streamvln_jax.data.pipeline import make_train_iterator
from streamvln_jax.model import load_pretrained
from streamvln_jax.testing import ONE_LAYER
from streamvln_jax.text.tokenizer import load_tokenizer
from streamvln_jax.train import optimizer as opt_lib, step as step_lib, torch_step
from train_helpers import small_window_config, write_action_coded_dataset, write_tokenizer

LR = 1e-3  # Adam's first step moves every weight with a clear gradient by about the learning rate


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    root = tmp_path_factory.mktemp("vs_torch")
    config = small_window_config(*ONE_LAYER, "train.batch_size=2", "train.warmup_ratio=0", "mesh.fsdp=1",
                         f"train.learning_rate={LR}", f"train.vision_learning_rate={LR / 2}",
                         f"train.projector_learning_rate={LR / 4}")
    tokenizer = load_tokenizer(write_tokenizer(root / "tok"))
    batch = next(make_train_iterator(config, tokenizer, [write_action_coded_dataset(root / "data")], batch_size=2,
                                     seed=0))
    (root / "torch").mkdir()
    write_with_transformers(Path(root / "torch"), config.model, "hf5", 0, "float32", 1, {})
    convert(root / "torch", root / "ours", dtype="float32", progress=False)
    return config, batch, root


def test_one_step_of_ours_equals_one_step_of_transformers_and_torch_adamw(case):
    config, batch, root = case
    model = torch_step.load_model(root / "torch")
    initial = torch_step.our_params(config.model, model)
    theirs_loss = torch_step.TorchTrainStep(model, config.train, 10).step(
        torch_step.torch_inputs(batch, config.model.tokens_per_frame))
    theirs = torch_step.our_params(config.model, model)

    _, params = load_pretrained(root / "ours")
    mesh = shd.make_mesh(config.mesh, jax.devices()[:1])
    optimizer = opt_lib.make_optimizer(config.train, 10, config.model)
    state = step_lib.init_state(config, mesh, optimizer, params)
    fn = step_lib.make_train_step(config, mesh, optimizer, 10)
    state, metrics = fn(state, shd.global_batch(mesh, step_lib.select_batch(batch)))
    ours = jax.tree.map(np.asarray, state.params)

    assert float(metrics["loss"]) == pytest.approx(theirs_loss, rel=1e-5)
    moved = {"vision": LR / 2, "projector": LR / 4, "llm": LR}
    for part, rate in moved.items():
        for (path, d_ours), d_theirs, before in zip(
                jax.tree_util.tree_leaves_with_path(ours[part]), jax.tree.leaves(theirs[part]),
                jax.tree.leaves(initial[part])):
            up_ours, up_theirs = d_ours - before, d_theirs - before
            # Adam's first step moves a weight by rate * g / (|g| + eps): about the whole rate where the gradient
            # is clear, which must agree within 2 % of the rate. A gradient of float-noise size (K biases: softmax
            # ignores a per-query constant; an embedding entry whose contributions cancel) near eps moves its
            # weight by a noise-dependent part of the rate on each side (measured: 0.05 against 0.11 of it for
            # one embedding entry on an AMD EPYC host), so there the bound is a fifth of the rate. A wrong rate,
            # mask or gradient moves a weight by the whole rate on one side only.
            diff, key = np.abs(up_ours - up_theirs), (part, jax.tree_util.keystr(path))
            clear = np.maximum(np.abs(up_ours), np.abs(up_theirs)) > 0.2 * rate
            assert diff.max() <= 0.2 * rate and diff[clear].max(initial=0.0) <= 0.02 * rate, key
        largest = max(np.abs(o - b).max() for o, b in zip(jax.tree.leaves(theirs[part]),
                                                            jax.tree.leaves(initial[part])))
        assert largest == pytest.approx(rate, rel=0.01)  # the part's own rate moved it

"""streamvln_jax.nnx: the NNX module is a view over our params dict (identity path map, both ways), its calls are
the functional model's, one nnx.Optimizer step is our trainer's update, its state saved with orbax is a
checkpoint `load_pretrained` reads, and nnx.jit of its forward compiles once."""

import ast
import functools

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest
import yaml
from flax import nnx

from streamvln_jax import model as M
from streamvln_jax.config import to_dict
from streamvln_jax.model.params import _is_spec
from streamvln_jax.nnx import StreamVLN, over_state
from streamvln_jax.model.params import host_init_params
from streamvln_jax.testing import ONE_LAYER, tiny_config
from streamvln_jax.train import step as step_lib
from streamvln_jax.train.optimizer import PARTS, make_optimizer, trainable_parts
from streamvln_jax.train.synthetic import SyntheticWindows
from test_architecture import imported_names, module_files

# the vision tower frozen (both of the trainer's paths: trained and frozen parts); no warmup, so the first step moves
CONFIG = tiny_config(*ONE_LAYER, "train.tunable_parts=[mm_mlp_adapter,mm_language_model]", "train.warmup_ratio=0")
CFG = CONFIG.model
TOTAL_STEPS = 10


def paths(tree) -> list[tuple[str, ...]]:
    return [tuple(k.key for k in path) for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]


@pytest.fixture(scope="module")
def params():
    return jax.tree.map(jax.numpy.asarray, host_init_params(CFG, 1, "float32", 0.1))


@pytest.fixture(scope="module")
def batches():
    windows = SyntheticWindows(CONFIG, batch_size=2, num_windows=4, seed=2)
    return [next(windows), next(windows)]


def test_variable_paths_are_the_param_paths_both_ways(params):
    model = StreamVLN(CFG, params)
    flat = dict(nnx.to_flat_state(nnx.state(model, nnx.Param)))
    assert sorted(flat) == sorted(paths(params)) == sorted(paths(jax.tree.map(
        lambda s: 0, M.param_specs(CFG), is_leaf=_is_spec)))
    for path, variable in flat.items():  # module -> dict: the same array objects, nothing copied
        value = functools.reduce(lambda node, key: node[key], path, params)
        assert variable.get_value() is value, path
    assert jax.tree.all(jax.tree.map(lambda a, b: a is b, model.params(), params))
    new = jax.numpy.asarray(np.asarray(params["llm"]["final_norm"]) + 1)
    model.llm.final_norm.set_value(new)  # dict <- module: a variable's new value
    assert model.params()["llm"]["final_norm"] is new
    # built from a config (our init_params with the Rngs' key): the same tree, shapes and dtypes
    fresh = nnx.eval_shape(lambda: StreamVLN(CFG, rngs=nnx.Rngs(params=7)))
    assert jax.tree.map(lambda a: (a.shape, a.dtype), fresh.params()) == jax.tree.map(
        lambda a: (a.shape, a.dtype), M.abstract_params(CFG))


def count_compilations(events):
    def listener(event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            events.append(event)
    return listener


def test_forward_is_the_functional_forward_and_compiles_once(params, batches):
    model = StreamVLN(CFG, params)
    forward = nnx.jit(lambda m, batch: m.logits(m(batch)))
    doubled = np.asarray(params["llm"]["final_norm"]) * 2
    events: list = []
    listener = count_compilations(events)
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        outputs = [forward(model, batches[0])]
        compiled = len(events)
        outputs.append(forward(model, batches[1]))
        model.llm.final_norm.set_value(jax.numpy.asarray(doubled))  # new values, same shapes
        outputs.append(forward(model, batches[1]))
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert compiled >= 1 and len(events) == compiled  # the later calls reuse the first call's executable
    functional = jax.jit(lambda p, b: M.logits_from_hidden(CFG, p, step_lib.forward_hidden(CFG, p, b)))
    assert np.array_equal(outputs[0], functional(params, batches[0]))
    assert np.array_equal(outputs[1], functional(params, batches[1]))
    assert not np.array_equal(outputs[1], outputs[2])


def test_one_nnx_optimizer_step_is_our_trainers_update(params, batches):
    tx = make_optimizer(CONFIG.train, TOTAL_STEPS, CFG)
    frozen = tuple(p for p in PARTS if p not in trainable_parts(CONFIG.train))
    assert frozen == ("vision",)

    @jax.jit  # one program for both updates of the same inputs (one compile, not two)
    def both_updates(params, batch):
        start = step_lib.TrainState(jax.numpy.zeros((), jax.numpy.int32), params, tx.init(params))
        trained, metrics = step_lib.train_step(start, batch, config=CONFIG, optimizer=tx, total_steps=TOTAL_STEPS)
        model = StreamVLN(CFG, params)
        optimizer = nnx.Optimizer(model, over_state(tx), wrt=nnx.Param)
        loss, grads = nnx.value_and_grad(lambda m: m.loss(batch, frozen))(model)
        optimizer.update(model, grads)
        return trained.params, metrics["loss"], model.params(), loss

    expected, expected_loss, got, loss = both_updates(params, batches[0])
    assert float(loss) == pytest.approx(float(expected_loss), rel=1e-6)
    worst = max(float(np.max(np.abs(a - b))) / max(float(np.max(np.abs(b))), 1e-12)
                for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(expected)))
    assert worst < 1e-6, worst
    assert jax.tree.all(jax.tree.map(np.array_equal, got["vision"], params["vision"]))  # frozen
    assert not np.array_equal(got["llm"]["embed"], params["llm"]["embed"])  # trained: the step moved it


def test_nnx_state_saved_with_orbax_loads_with_load_pretrained(params, tmp_path):
    model = StreamVLN(CFG, params)
    with ocp.StandardCheckpointer() as ckpt:
        ckpt.save((tmp_path / "params").absolute(), nnx.to_pure_dict(nnx.state(model, nnx.Param)))
    (tmp_path / "model.yaml").write_text(yaml.safe_dump(to_dict(CFG), sort_keys=False))
    cfg, loaded = M.load_pretrained(tmp_path)
    assert cfg == CFG
    assert jax.tree.all(jax.tree.map(np.array_equal, loaded, params))
    again = StreamVLN.from_pretrained(tmp_path)
    assert jax.tree.all(jax.tree.map(np.array_equal, again.params(), params))


def test_flax_is_imported_only_by_the_nnx_module():
    modules = module_files()
    mentions = {m: entry for m, entry in modules.items() if "flax" in entry[0].read_text()}  # only these can
    importers = {module for module, (path, is_package) in mentions.items()
                 if any(name.split(".")[0] == "flax"
                        for name, _ in imported_names(ast.parse(path.read_text()), module, is_package, modules))}
    assert importers == {"streamvln_jax.nnx"}

"""Sharded inference on 8 fake CPU devices: params and state laid out by the trainer's rules (tensor parallel over
heads / MLP / vocab, rows over data) give the same actions as one device, keep their layout turn to turn without
recompiling, and need less memory per device (XLA's memory analysis of the compiled turn)."""

import sys
from pathlib import Path

import jax
import numpy as np
from jax.sharding import PartitionSpec as P

from streamvln_jax.agent import StreamingAgent
from streamvln_jax.sharding import make_mesh
from streamvln_jax.config import MeshConfig, load_config
from streamvln_jax.model.params import host_init_params
from streamvln_jax.text.tokenizer import build_tiny_tokenizer
from test_agent import count_compilations, frames_for, never_stop
from test_agent_prefix import CFG as SMALL  # 1 layer, 2-turn windows, 2 memory frames, 2 prefill buckets

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import aot_memory  # noqa: E402

CFG = load_config("configs/tiny.yaml")
INSTRUCTIONS = ["walk past the red sofa and stop at the door.", "turn left into the kitchen and stop.",
                "go up the stairs and wait by the window.", "leave the bathroom and stop in the hall."]
MESH = MeshConfig(data=4, fsdp=1, tensor=2)
TOL = 1e-4  # relative L2 of the decision hidden states; float32, only the reduction order differs


def test_sharded_agent_equals_one_device_and_keeps_its_layout():
    assert len(jax.devices()) == 8, "conftest.py provides 8 fake CPU devices"
    tokenizer = build_tiny_tokenizer(INSTRUCTIONS, vocab_size=SMALL.model.llm.vocab_size)
    params = never_stop(host_init_params(SMALL.model, 0, "float32", 0.1), tokenizer)
    mesh = make_mesh(MESH)
    one = StreamingAgent(SMALL, params, tokenizer, batch_size=4)
    sharded = StreamingAgent(SMALL, params, tokenizer, batch_size=4, mesh=mesh)
    assert sharded.params["llm"]["layers"]["gate_kernel"].sharding.spec == P(None, None, "tensor")
    s1, s8 = one.reset(INSTRUCTIONS), sharded.reset(INSTRUCTIONS)
    worst = 0.0
    with count_compilations() as compiles:
        for t in range(4):  # window starts at turns 0 and 2 (the second with memory), later turns 1 and 3
            if t == 2:
                compiles.clear()  # warm: a window start and a later turn compiled
            turn1, turn8 = one.turn(s1, frames_for(t, 4)), sharded.turn(s8, frames_for(t, 4))
            s1, s8 = turn1.state, turn8.state
            np.testing.assert_array_equal(turn8.actions, turn1.actions)
            h1, h8 = np.asarray(turn1.hidden), np.asarray(turn8.hidden)
            worst = max(worst, float(np.linalg.norm(h8 - h1) / np.linalg.norm(h1)))
    assert worst < TOL, worst
    assert compiles == [], f"{len(compiles)} compilations after warm-up"
    assert s8.cache.k.sharding.spec == P(None, "data", None, "tensor", None)
    assert s8.store_tokens.sharding.spec == P("data", None, None, None)


def test_per_device_memory_shrinks_on_the_mesh():
    # One layer each: the same turn program with fewer layer bodies to compile.
    cfg = aot_memory.probe_config("configs/tiny.yaml", "float32", ["agent.cache_capacity=4096", "model.llm.num_layers=1",
                                                                   "model.vision.num_layers=1"])
    one = aot_memory.agent_turn(cfg, 8)
    sharded = aot_memory.agent_turn(cfg, 8, make_mesh(MESH))
    # Per device: the cache is split 8 ways (rows over data=4, kv heads over tensor=2), the params about 2 ways.
    cache_share = sharded["cache"] / 8
    assert sharded["args"] < 0.5 * one["args"] + cache_share, (one, sharded)
    assert sharded["args"] + sharded["temp"] < 0.5 * (one["args"] + one["temp"]), (one, sharded)


def test_the_server_and_eval_shard_a_checkpoints_agent_by_mesh(tmp_path):
    # `serve --mesh` (serve.cli.load_agent) and `eval --mesh` (runner.build_policy) hand the mesh to the agent, so
    # its params and state follow the same rules as above (the actions were compared there).
    from streamvln_jax.eval import runner
    from streamvln_jax.serve.cli import load_agent
    from streamvln_jax.testing import write_tiny_checkpoint

    checkpoint = write_tiny_checkpoint(str(tmp_path / "ckpt"), CFG.model)
    overrides = [f"mesh.data={MESH.data}", f"mesh.fsdp={MESH.fsdp}", f"mesh.tensor={MESH.tensor}"]
    served = load_agent(checkpoint, "configs/tiny.yaml", overrides, 4, mesh=True)
    policy = runner.build_policy(checkpoint, load_config("configs/tiny.yaml", overrides), 4, mesh=make_mesh(MESH))
    for agent in (served, policy.jitted.agent):
        assert dict(agent.mesh.shape) == {"data": 4, "fsdp": 1, "tensor": 2}
        assert agent.params["llm"]["layers"]["gate_kernel"].sharding.spec == P(None, None, "tensor")
        assert agent.initial_state().cache.k.sharding.spec == P(None, "data", None, "tensor", None)
    assert policy.params is policy.jitted.agent.params  # what the jitted rollout is given

"""Ahead-of-time memory of the big executables at 7B shapes, from XLA's own buffer assignment (no weights, no run).

    python tools/aot_memory.py                                  # agent turn at batch 1, 8, 32; rollout turn; train
    python tools/aot_memory.py --parts agent --batches 32       # one row of the table
    python tools/aot_memory.py --config configs/tiny.yaml       # seconds; what tests/test_aot_memory.py checks

Each executable is `jax.jit(...).lower(abstract inputs).compile().memory_analysis()` on the default backend,
with the layers stacked and scanned as on a GPU or TPU (on the CPU, StreamingAgent unrolls them for batch-1
speed; that variant is not what this probe is for):
  agent    one `agent_step` with the state donated (as StreamingAgent and the server run it)
  rollout  two agent turns inside a jitted lax.scan over turns, state carried and donated (how the jitted
           evaluation runs the agent; the simulator is left out, it is small next to the model)
  train    one train step (forward, backward, AdamW) with the state donated, at --train-batch x --train-seq

Columns (GB = 1e9 bytes): args (inputs), out (outputs), alias (outputs that reuse donated inputs), temp (XLA's
scratch: everything live at once beyond the arguments and outputs), cache (the KV cache in the state) and
temp/cache. The turn needs args + out - alias + temp at its peak; temp/cache near 0 means the cache is updated in
place, 1 means one whole extra copy of it per turn.

Why float32 (--dtype, default float32 on CPU): XLA's CPU backend runs bf16 matmuls by converting weights and
activations to float32 copies inside the executable, so a bf16 probe's temp is dominated by those copies and
says nothing about the cache (measured: the 7B batch-1 turn reports 54.9 GB of temp in bfloat16, 1.47 GB in
float32, and took 716 s to compile against 35 s). With float32 everywhere nothing is converted and temp
is what the program itself needs, at twice bf16's bytes; on a GPU or TPU run the probe in bfloat16 (the default
there).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

INSTRUCTION = "walk out of the bedroom, turn left and stop in front of the wooden door at the end of the hallway."
GB = 1e9


def probe_config(path: str, dtype: str, overrides=()):
    from streamvln_jax.config import load_config

    cfg = load_config(path, list(overrides))
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, dtype=dtype, param_dtype=dtype))


def nbytes(tree) -> int:
    import jax

    return sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree))


def analysis_row(name: str, batch: int, compiled, cache_bytes: int, seconds: float, mesh=None) -> dict:
    m = compiled.memory_analysis()
    row = {"name": name, "batch": batch, "args": m.argument_size_in_bytes, "out": m.output_size_in_bytes,
           "alias": m.alias_size_in_bytes, "temp": m.temp_size_in_bytes, "cache": cache_bytes,
           "compile_s": seconds}
    row["temp_over_cache"] = row["temp"] / cache_bytes if cache_bytes else None
    if mesh is not None:
        row["devices"] = int(mesh.devices.size)
    return row


def make_agent(cfg, batch: int, mesh=None):
    from streamvln_jax.agent import StreamingAgent
    from streamvln_jax.model import abstract_params
    from streamvln_jax.text.tokenizer import build_tiny_tokenizer

    tokenizer = build_tiny_tokenizer([INSTRUCTION], vocab_size=min(1024, cfg.model.llm.vocab_size))
    params = abstract_params(cfg.model)
    return StreamingAgent(cfg, params, tokenizer, batch_size=batch, mesh=mesh)


def agent_inputs(agent):
    import jax
    import jax.numpy as jnp

    b, size = agent.batch_size, agent.config.model.vision.image_size
    state = jax.eval_shape(agent.initial_state)
    pixels = jax.ShapeDtypeStruct((b, size, size, 3), jnp.uint8)
    rows = jax.ShapeDtypeStruct((b,), jnp.bool_)
    params = agent.abstract_params()
    if agent.mesh is None:  # the stacked layers GPUs and TPUs scan over (StreamingAgent unrolls them on the CPU)
        from streamvln_jax.model import abstract_params

        params = abstract_params(agent.config.model)
    return params, agent.abstract_state(state), pixels, rows


def agent_turn(cfg, batch: int, mesh=None) -> dict:
    import jax

    from streamvln_jax.agent import agent_step

    agent = make_agent(cfg, batch, mesh)
    params, state, pixels, rows = agent_inputs(agent)
    began = time.perf_counter()
    step = jax.jit(functools.partial(agent_step, agent.static), donate_argnums=1,
                   **agent.step_shardings())
    compiled = step.lower(params, state, pixels, rows).compile()
    return analysis_row("agent turn", batch, compiled, nbytes(state.cache), time.perf_counter() - began, mesh)


def rollout_turn(cfg, batch: int, turns: int = 2) -> dict:
    import jax
    import jax.numpy as jnp

    from streamvln_jax.agent import agent_step

    agent = make_agent(cfg, batch)
    params, state, pixels, rows = agent_inputs(agent)
    frames = jax.ShapeDtypeStruct((turns,) + pixels.shape, jnp.uint8)

    def episode(params, state, frames, rows):
        def body(state, pixels):
            turn = agent_step(agent.static, params, state, pixels, rows)
            return turn.state, turn.actions

        return jax.lax.scan(body, state, frames)

    began = time.perf_counter()
    compiled = jax.jit(episode, donate_argnums=1).lower(params, state, frames, rows).compile()
    return analysis_row(f"rollout ({turns} turns, scan)", batch, compiled, nbytes(state.cache),
                        time.perf_counter() - began)


def train_step(cfg, batch: int, seq: int) -> dict:
    import jax
    import jax.numpy as jnp

    from streamvln_jax.train import optimizer as opt_lib
    from streamvln_jax import sharding as shd
    from streamvln_jax.train import step as step_lib

    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, batch_size=batch, grad_accum=1,
                                                              master_dtype=cfg.model.dtype),
                              mesh=dataclasses.replace(cfg.mesh, data=1, fsdp=1, tensor=1))
    mesh = shd.make_mesh(cfg.mesh, jax.devices()[:1])
    optimizer = opt_lib.make_optimizer(cfg.train, 1000, cfg.model)
    shardings = step_lib.state_shardings(cfg, mesh, optimizer)
    state = step_lib.abstract_state(cfg, optimizer, shardings)
    frames, size = cfg.data.num_frames, cfg.model.vision.image_size
    shapes = {"input_ids": (batch, seq), "labels": (batch, seq), "attention_mask": (batch, seq),
              "positions": (batch, seq), "visual_index": (batch, seq), "frames": (batch, frames, size, size, 3),
              "frame_mask": (batch, frames)}
    dtypes = {"attention_mask": jnp.bool_, "frames": jnp.uint8, "frame_mask": jnp.bool_}
    batch_in = {k: jax.ShapeDtypeStruct(s, dtypes.get(k, jnp.int32)) for k, s in shapes.items()}
    began = time.perf_counter()
    compiled = step_lib.make_train_step(cfg, mesh, optimizer, 1000, shardings).lower(state, batch_in).compile()
    row = analysis_row(f"train step (seq {seq})", batch, compiled, 0, time.perf_counter() - began)
    row["state"] = nbytes(state)
    return row


def print_table(rows: list[dict], header: str) -> None:
    print(header)
    print(f"{'executable':<28}{'batch':>6}{'args GB':>10}{'out GB':>9}{'alias GB':>10}{'temp GB':>10}"
          f"{'cache GB':>10}{'temp/cache':>12}{'compile s':>11}")
    for r in rows:
        ratio = f"{r['temp_over_cache']:.2f}" if r["temp_over_cache"] is not None else "-"
        print(f"{r['name']:<28}{r['batch']:>6}{r['args'] / GB:>10.3f}{r['out'] / GB:>9.3f}{r['alias'] / GB:>10.3f}"
              f"{r['temp'] / GB:>10.3f}{r['cache'] / GB:>10.3f}{ratio:>12}{r['compile_s']:>11.0f}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(ROOT / "configs" / "streamvln_7b.yaml"))
    parser.add_argument("--dtype", default=None, help="params/activations/cache dtype (default: float32 on CPU, "
                        "bfloat16 elsewhere)")
    parser.add_argument("--parts", default="agent,rollout,train", help="comma list of agent, rollout, train")
    parser.add_argument("--batches", default="1,8,32", help="agent-turn batch sizes")
    parser.add_argument("--rollout-batch", type=int, default=8)
    parser.add_argument("--train-batch", type=int, default=1)
    parser.add_argument("--train-seq", type=int, default=2048)
    parser.add_argument("--json", default=None, help="also write the rows here")
    args = parser.parse_args(argv)
    import jax

    backend = jax.default_backend()
    dtype = args.dtype or ("float32" if backend == "cpu" else "bfloat16")
    cfg = probe_config(args.config, dtype)
    parts = set(args.parts.split(","))
    rows = []
    if "agent" in parts:
        rows += [agent_turn(cfg, int(b)) for b in args.batches.split(",")]
    if "rollout" in parts:
        rows.append(rollout_turn(cfg, args.rollout_batch))
    if "train" in parts:
        rows.append(train_step(cfg, args.train_batch, args.train_seq))
    print_table(rows, f"{Path(args.config).name}, {dtype}, backend {backend} ({jax.devices()[0].device_kind}); "
                      f"XLA memory_analysis of the compiled executables")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"config": args.config, "dtype": dtype, "backend": backend,
                                               "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Evaluation throughput: episodes per hour, the jitted batched rollout against the imperative Python loop over
GridEnv (one episode at a time, the same policy and simulator), for the oracle and the tiny model.

    python tools/bench_eval.py [--max-steps 40] [--out bench_eval.json]            # CPU: batch 1, 8, 32
    python tools/bench_eval.py --gpu-7b [--max-steps 64] [--with-batch1]            # 7B shapes, random weights

CPU mode keeps the run short (a few minutes on 2 cores): few episodes, short max_steps (default 40 = 10 turns, so
one window start with memory), compile time excluded (each program runs once before it is timed). The tiny model
is a random checkpoint that never STOPs, so every episode runs to max_steps. The imperative loop renders every
step (as a habitat env does); the jitted rollout renders once per turn (the agent looks once per turn).

--gpu-7b: Qwen2-7B + SigLIP shapes (configs/streamvln_7b.yaml model section) with random bf16 weights, 384x384
frames, batch 32 episodes on one device, against the official setup's one episode at a time per GPU: the paper's
0.27 s per model call (docs/streamvln_facts.md, "Throughput anchors"), and with --with-batch1 our own jitted rollout at
batch 1. Prints a table and writes JSON."""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import tempfile
import time

import jax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from streamvln_jax.config import load_config  # noqa: E402
from streamvln_jax.eval import policies, rollout, runner  # noqa: E402
from streamvln_jax.vlnce.episodes import load_episodes  # noqa: E402
from streamvln_jax.sim.episodes_gen import make_dataset  # noqa: E402
from streamvln_jax.sim.gridenv import GridEnv  # noqa: E402
from streamvln_jax.testing import never_stop_head, write_tiny_checkpoint  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# docs/streamvln_facts.md, "Throughput anchors": StreamVLN on an RTX 4090, one call = 4 actions
PAPER_SECONDS_PER_CALL = 0.27


def make_episodes(folder: str, scenes: int, per_scene: int) -> tuple[list, str]:
    make_dataset(folder, num_scenes=scenes, episodes_per_scene=per_scene, seed=5, val_fraction=0.0, progress=False)
    return load_episodes(os.path.join(folder, "episodes", "train", "train.json.gz")), os.path.join(folder, "scenes")


def cycle(episodes: list, count: int) -> list:
    return list(itertools.islice(itertools.cycle(episodes), count))


def time_jitted(bundle, config, episodes, scenes_dir, batch: int, max_steps: int) -> dict:
    env = runner.env_params_for(bundle.config, bundle.name, bundle.jitted.needs_rgb)
    store = rollout.SceneStore(scenes_dir, [e.scene_id for e in episodes])
    program = rollout.Rollout(env, bundle.jitted, bundle.params, max_steps)
    batch_eps = cycle(episodes, batch)
    began = time.perf_counter()
    program(rollout.make_batch(store, batch_eps, batch))  # compile + first run
    compile_s = time.perf_counter() - began
    prepared = rollout.make_batch(store, batch_eps[::-1], batch)
    began = time.perf_counter()
    records = program(prepared)
    seconds = time.perf_counter() - began
    steps = sum(r["steps"] for r in records)
    return {"episodes_per_hour": 3600 * batch / seconds, "seconds": seconds, "compile_s": compile_s,
            "steps": steps, "batch_episodes": batch, "compiles": program.compiles}


def time_imperative(bundle, episodes, scenes_dir, count: int) -> dict:
    env = GridEnv(episodes, scenes_dir, runner.env_params_for(bundle.config, bundle.name, bundle.jitted.needs_rgb))
    policy = bundle.make_imperative()
    runner.run_imperative(env, policy, episodes[:1])  # compile
    began = time.perf_counter()
    records = runner.run_imperative(env, policy, cycle(episodes[1:] or episodes, count))
    seconds = time.perf_counter() - began
    return {"episodes_per_hour": 3600 * count / seconds, "seconds": seconds, "steps": sum(r["steps"] for r in records),
            "batch_episodes": count}


def cpu_mode(args) -> dict:
    work = tempfile.mkdtemp(prefix="bench_eval_")
    episodes, scenes_dir = make_episodes(work, scenes=2, per_scene=4)
    config = load_config(os.path.join(ROOT, "configs", "tiny.yaml"), [f"sim.max_steps={args.max_steps}"])
    ckpt = write_tiny_checkpoint(os.path.join(work, "tiny_ckpt"), config.model, never_stop=True)
    rows = []
    for name, spec in (("oracle", "oracle"), ("tiny model", ckpt)):
        base = time_imperative(runner.build_policy(spec, config, 1), episodes, scenes_dir, args.imperative_episodes)
        rows.append({"policy": name, "runner": "imperative", "batch": 1, **base, "ratio": 1.0})
        for batch in args.batches:
            res = time_jitted(runner.build_policy(spec, config, batch), config, episodes, scenes_dir, batch,
                              args.max_steps)
            rows.append({"policy": name, "runner": "jitted", "batch": batch, **res,
                         "ratio": res["episodes_per_hour"] / base["episodes_per_hour"]})
            print(f"  {name} batch {batch}: {res['episodes_per_hour']:.0f} episodes/h", file=sys.stderr)
    return {"mode": "cpu", "max_steps": args.max_steps, "rows": rows}


def gpu_7b_mode(args) -> dict:
    from streamvln_jax.agent import StreamingAgent
    from streamvln_jax.model import init_params
    from streamvln_jax.sim.episodes_gen import instruction_corpus
    from streamvln_jax.text.tokenizer import build_tiny_tokenizer

    work = tempfile.mkdtemp(prefix="bench_eval_7b_")
    episodes, scenes_dir = make_episodes(work, scenes=2, per_scene=4)
    config = load_config(args.config, [f"sim.max_steps={args.max_steps}"])
    tokenizer = build_tiny_tokenizer(instruction_corpus(), vocab_size=1024)  # ids < the 7B vocab; shapes are 7B
    began = time.perf_counter()

    def init(key):  # drawn on the device; never_stop_head: every episode runs to max_steps
        return never_stop_head(init_params(config.model, key, scale=0.02), tokenizer)

    params = jax.jit(init)(jax.random.key(0))
    jax.block_until_ready(params)
    init_s = time.perf_counter() - began
    rows = []
    turns = rollout.num_turns(args.max_steps, config.agent.actions_per_turn)
    paper = 3600 / (turns * PAPER_SECONDS_PER_CALL)
    rows.append({"policy": "StreamVLN 7B", "runner": "official (paper 0.27 s/call, 1 episode/GPU)", "batch": 1,
                 "episodes_per_hour": paper, "ratio": 1.0})
    for batch in ([1] if args.with_batch1 else []) + [args.batch]:
        agent = StreamingAgent(config, params, tokenizer, batch_size=batch)
        bundle = runner.PolicyBundle("7b", policies.AgentPolicy(agent), params, config, None)
        res = time_jitted(bundle, config, episodes, scenes_dir, batch, args.max_steps)
        rows.append({"policy": "StreamVLN 7B", "runner": "jitted", "batch": batch, **res,
                     "ratio": res["episodes_per_hour"] / paper})
    return {"mode": "gpu-7b", "max_steps": args.max_steps, "turns": turns, "init_s": init_s, "rows": rows}


def print_table(result: dict) -> None:
    print(f"device: {jax.devices()[0].device_kind}   max_steps {result['max_steps']}")
    print(f"{'policy':<14}{'runner':<46}{'batch':>6}{'episodes/h':>13}{'ratio':>9}{'steps/ep':>10}{'compile s':>11}")
    for r in result["rows"]:
        compile_s = f"{r['compile_s']:.1f}" if "compile_s" in r else "-"
        per_episode = f"{r['steps'] / r['batch_episodes']:.1f}" if "steps" in r else "-"
        print(f"{r['policy']:<14}{r['runner']:<46}{r['batch']:>6}{r['episodes_per_hour']:>13.0f}{r['ratio']:>9.2f}"
              f"{per_episode:>10}{compile_s:>11}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gpu-7b", action="store_true", help="7B shapes, random weights, one device")
    parser.add_argument("--max-steps", type=int, default=None, help="step limit (default 40 CPU, 64 GPU)")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 8, 32], help="CPU mode batch sizes")
    parser.add_argument("--batch", type=int, default=32, help="--gpu-7b batch size")
    parser.add_argument("--config", default=os.path.join(ROOT, "configs", "streamvln_7b.yaml"),
                        help="--gpu-7b: the model config (configs/tiny.yaml for a dry run on CPU)")
    parser.add_argument("--with-batch1", action="store_true", help="--gpu-7b: also time our rollout at batch 1")
    parser.add_argument("--imperative-episodes", type=int, default=2, help="CPU mode: episodes timed in the loop")
    parser.add_argument("--out", default="bench_eval.json")
    args = parser.parse_args()
    if args.max_steps is None:
        args.max_steps = 64 if args.gpu_7b else 40
    result = gpu_7b_mode(args) if args.gpu_7b else cpu_mode(args)
    result["device"] = jax.devices()[0].device_kind
    print_table(result)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()

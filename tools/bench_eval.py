"""Evaluation throughput: episodes per hour of the jitted rollout, the fixed-scan path (fixed batches that each scan to
the step limit, `eval.rollout.Rollout`; for the agent every window start over the whole batch with the whole
prompt: no lanes, no prefix reuse) against continuous batching (a finished row pulls the next episode,
`eval.refill.RefillRollout`; for the agent with window-start lanes, without and with instruction-prefix reuse),
in the same run, with the utilisation of each; and the imperative Python loop over GridEnv (one episode at a
time) as a baseline.

    python tools/bench_eval.py [--max-steps 500] [--batches 8 32] [--out bench_eval.json]      # CPU, tiny model
    python tools/bench_eval.py --config tools/bench_eval_qwen2_0.5b_widths.yaml ...             # other widths
    python tools/bench_eval.py --gpu-7b [--max-steps 64] [--with-batch1]            # 7B shapes, random weights

CPU mode: the oracle and a tiny random checkpoint whose STOP column of lm_head is scaled (--stop-scale) so that
episodes end after a spread of turns (as a trained agent's do: most R2R episodes take 15 to 25 turns of a
500-step limit) instead of never or at once. Compile time is excluded (each program runs once before it is
timed). Utilisation: useful row-turns (turns that advanced a live episode) / row-turns computed (rows x loop
iterations); for refill also before the tail (the turns after the last episode was handed out), the tail's
share of the row-turns and the share of live rows that waited for a lane. Prefill computed / needed: the agent's
own counters (AgentState.prefill_tokens): rows x the static chunk length of every prefill pass that ran, over
the real kept tokens, counting no instruction prefix at later window starts (what a reusing engine must compute;
the same "needed" for old and new). The imperative loop renders every step (as a habitat env does); the jitted
rollouts render once per turn (the agent looks once per turn).

--gpu-7b: Qwen2-7B + SigLIP shapes (configs/streamvln_7b.yaml model section) with random bf16 weights, 384x384
frames, batch 32 episodes on one device, against the official setup's one episode at a time per GPU: the paper's
0.27 s per model call (docs/streamvln_facts.md, "Throughput anchors"), and with --with-batch1 our own jitted rollout at
batch 1. Prints a table and writes JSON."""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import os
import sys
import tempfile
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from streamvln_jax.agent.lanes import default_lanes  # noqa: E402
from streamvln_jax.config import load_config  # noqa: E402
from streamvln_jax.eval import policies, refill, rollout, runner  # noqa: E402
from streamvln_jax.vlnce.episodes import load_episodes  # noqa: E402
from streamvln_jax.sim.episodes_gen import make_dataset  # noqa: E402
from streamvln_jax.sim.gridenv import GridEnv  # noqa: E402
from streamvln_jax.sim.gridworld import GridWorld  # noqa: E402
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
    env = runner.sim_params_for(GridWorld(), bundle.config, bundle.jitted.needs_rgb)
    store = GridWorld().scene_store(env, scenes_dir, [e.scene_id for e in episodes])
    program = rollout.Rollout(GridWorld(), env, bundle.jitted, bundle.params, max_steps)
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


def time_imperative(bundle, episodes, scenes_dir, count: int, params=None) -> dict:
    env = GridEnv(episodes, scenes_dir, runner.sim_params_for(GridWorld(), bundle.config, bundle.jitted.needs_rgb))
    policy = bundle.make_imperative()
    if params is not None:  # the agent with other weights
        policy.agent.params = params
    runner.run_imperative(env, policy, episodes[:1])  # compile
    began = time.perf_counter()
    records = runner.run_imperative(env, policy, cycle(episodes[1:] or episodes, count))
    seconds = time.perf_counter() - began
    return {"episodes_per_hour": 3600 * count / seconds, "seconds": seconds, "steps": sum(r["steps"] for r in records),
            "batch_episodes": count}


def stopping_params(bundle, scale: float) -> dict:
    """The random checkpoint's params with a head that STOPs now and then: LEFT's lm_head column is minus
    FORWARD's (so max(FORWARD, LEFT) >= 0, as testing.never_stop_head) and STOP's is its random column x `scale`,
    so STOP wins only where its logit beats |FORWARD| and RIGHT (0: never; larger: sooner)."""
    stop, forward, left, _ = bundle.jitted.agent.static.layout.action_ids
    head = np.array(bundle.params["llm"]["lm_head"])
    head[:, left] = -head[:, forward]
    head[:, stop] *= scale
    return {**bundle.params, "llm": {**bundle.params["llm"], "lm_head": head}}


def time_fixed(bundle, params, store, episodes, batch: int, max_steps: int) -> dict:
    """The fixed-scan path: fixed batches of `batch` episodes, each scanned for the whole step limit."""
    env = runner.sim_params_for(GridWorld(), bundle.config, bundle.jitted.needs_rgb)
    program = rollout.Rollout(GridWorld(), env, bundle.jitted, params, max_steps)
    program(rollout.make_batch(store, episodes[:batch], batch))  # compile + first run
    began = time.perf_counter()
    records, prefill = [], np.zeros(2, np.int64)
    for start in range(0, len(episodes), batch):
        prepared = rollout.make_batch(store, episodes[start: start + batch], batch)
        out = program.run_arrays(prepared)
        records += rollout.records_from_arrays(prepared, out)
        prefill += [out["prefill_tokens"].computed, out["prefill_tokens"].needed]
    seconds = time.perf_counter() - began
    per_turn = bundle.jitted.actions_per_turn
    useful = sum(math.ceil(r["steps"] / per_turn) for r in records)
    computed = batch * program.turns * math.ceil(len(episodes) / batch)
    return summary_row(records, seconds, program.compiles, {"useful_turns": useful, "row_turns": computed,
                                                              "prefill_computed": int(prefill[0]),
                                                              "prefill_needed": int(prefill[1])})


def time_refill(bundle, params, store, episodes, batch: int, max_steps: int) -> dict:
    """The new path: continuous batching over the whole list."""
    env = runner.sim_params_for(GridWorld(), bundle.config, bundle.jitted.needs_rgb)
    program = refill.RefillRollout(GridWorld(), env, bundle.jitted, params, max_steps, batch_size=batch)
    program(store, episodes[:batch], table_size=len(episodes))  # compile + first run, the same table shapes
    began = time.perf_counter()
    records = program(store, episodes)
    seconds = time.perf_counter() - began
    return summary_row(records, seconds, program.compiles, program.utilisation)


def summary_row(records, seconds, compiles, counts: dict) -> dict:
    """counts: row_turns, useful_turns, prefill_computed, prefill_needed (refill also: waited_turns and the
    tail's tail_row_turns, tail_useful_turns: after the last episode was handed out)."""
    steps = [r["steps"] for r in records]
    row = {"episodes_per_hour": 3600 * len(records) / seconds, "seconds": seconds, "episodes": len(records),
           "steps": sum(steps), "mean_steps": float(np.mean(steps)), "compiles": compiles, **counts,
           "utilisation": counts["useful_turns"] / counts["row_turns"],
           "success": float(np.mean([r["metrics"]["success"] for r in records]))}
    if counts["prefill_needed"]:
        row["prefill_ratio"] = counts["prefill_computed"] / counts["prefill_needed"]
    if "tail_row_turns" in counts:
        body = counts["row_turns"] - counts["tail_row_turns"]
        row["utilisation_before_tail"] = (counts["useful_turns"] - counts["tail_useful_turns"]) / max(body, 1)
        row["tail_share"] = counts["tail_row_turns"] / counts["row_turns"]
        row["waited_share"] = counts["waited_turns"] / counts["row_turns"]
    return row


def scaled_lanes(batch: int) -> tuple[int, ...]:
    """Lane counts 1, 2, 4, ... up to max(1, batch // 4) (a turn at 8-turn windows has about batch / 8 starters)."""
    return tuple(2 ** k for k in range(max(1, batch // 4).bit_length()))


def agent_variant(config, lanes: tuple, reuse: bool):
    return dataclasses.replace(config, agent=dataclasses.replace(config.agent, start_lanes=tuple(lanes),
                                                                 reuse_instruction_prefix=reuse))


def cpu_mode(args) -> dict:
    work = tempfile.mkdtemp(prefix="bench_eval_")
    base, scenes_dir = make_episodes(work, scenes=2, per_scene=8)
    config = load_config(args.config, [f"sim.max_steps={args.max_steps}"])
    ckpt = write_tiny_checkpoint(os.path.join(work, "ckpt"), config.model, never_stop=False)
    rows = []
    for name, spec in [(n, s) for n, s in (("oracle", "oracle"), ("agent", ckpt)) if n in args.policies]:
        for batch in args.batches:
            # the fixed-scan path: fixed batches, every window start over the whole batch, the whole prompt each time
            old_config = agent_variant(config, (), False) if spec == ckpt else config
            bundle = runner.build_policy(spec, old_config, batch)
            params = stopping_params(bundle, args.stop_scale) if spec == ckpt else bundle.params
            episodes = cycle(base, args.episodes_per_row * batch)
            store = GridWorld().scene_store(runner.sim_params_for(GridWorld(), bundle.config, bundle.jitted.needs_rgb),
                                            scenes_dir, [e.scene_id for e in episodes])
            old = time_fixed(bundle, params, store, episodes, batch, args.max_steps)
            rows.append({"policy": name, "runner": "fixed batches (old)", "batch": batch, **old, "ratio": 1.0})
            variants = [("refill", None)]
            if spec == ckpt:
                variants = [(f"refill{' + reuse' * reuse}{f' + lanes {lanes}' if lanes else ''}", (lanes, reuse))
                            for lanes, reuse in agent_variants(args, batch)]
            for label, variant in variants:
                vbundle = bundle if variant is None else runner.build_policy(spec, agent_variant(config, *variant),
                                                                            batch)
                res = time_refill(vbundle, params, store, episodes, batch, args.max_steps)
                rows.append({"policy": name, "runner": label, "batch": batch, **res,
                             "ratio": res["episodes_per_hour"] / old["episodes_per_hour"]})
                with open(args.out + ".partial", "w") as f:  # a long run stopped early keeps its rows
                    json.dump(rows, f, indent=1)
                print(f"  {name} batch {batch} {label}: {res['episodes_per_hour']:.0f} episodes/h "
                      f"(old {old['episodes_per_hour']:.0f}); utilisation {res['utilisation']:.2f} "
                      f"(old {old['utilisation']:.2f}); prefill computed/needed {res.get('prefill_ratio', 0):.2f} "
                      f"(old {old.get('prefill_ratio', 0):.2f})", file=sys.stderr)
        if args.with_imperative:
            bundle = runner.build_policy(spec, config, 1)
            res = time_imperative(bundle, base, scenes_dir, args.imperative_episodes,
                                  stopping_params(bundle, args.stop_scale) if spec == ckpt else None)
            rows.append({"policy": name, "runner": "imperative loop", "batch": 1, **res, "ratio": math.nan})
    return {"mode": "cpu", "config": args.config, "max_steps": args.max_steps, "stop_scale": args.stop_scale,
            "rows": rows}


def agent_variants(args, batch: int) -> list:
    """(start_lanes, reuse_instruction_prefix) of the agent's refill rows: refill alone (--with-plain-refill),
    --lanes without and with prefix reuse, then with reuse the lanes scaled to the batch and the default
    (agent.lanes.default_lanes) where they differ from those."""
    lanes = tuple(args.lanes)
    out = [((), True)] if args.with_plain_refill else []
    if lanes:
        out += [(lanes, False), (lanes, True)]
    for extra in (scaled_lanes(batch), default_lanes(batch)):
        if (extra, True) not in out:
            out.append((extra, True))
    return out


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
        if batch > 1:  # never-STOP weights: every episode runs to the limit, so this measures refill's overhead
            store = GridWorld().scene_store(runner.sim_params_for(GridWorld(), bundle.config, bundle.jitted.needs_rgb),
                                            scenes_dir, [e.scene_id for e in episodes])
            res = time_refill(bundle, params, store, cycle(episodes, 2 * batch), batch, args.max_steps)
            rows.append({"policy": "StreamVLN 7B", "runner": "refill", "batch": batch, **res,
                         "ratio": res["episodes_per_hour"] / paper})
    return {"mode": "gpu-7b", "max_steps": args.max_steps, "turns": turns, "init_s": init_s, "rows": rows}


def lane_step_mode(args) -> None:
    """The lane step alone, without and with prefix reuse: batch args.batch, lanes args.lanes, 40 turns with
    rows joining two per turn (so window starts spread), seconds per turn over the last 24, XLA temp memory."""
    from streamvln_jax.agent import StreamingAgent
    from streamvln_jax.agent.step import agent_step
    from streamvln_jax.model import init_params
    from streamvln_jax.testing import never_stop_head
    from streamvln_jax.text.tokenizer import build_tiny_tokenizer

    config = load_config(args.config)
    b, size = args.batch, config.model.vision.image_size
    instructions = ["walk past the red sofa and stop at the door."] * b
    tokenizer = build_tiny_tokenizer(instructions[:1], vocab_size=config.model.llm.vocab_size)
    params = never_stop_head(init_params(config.model, jax.random.key(0), scale=0.1), tokenizer)
    pixels = jax.numpy.asarray(np.random.default_rng(0).integers(0, 256, (b, size, size, 3), dtype=np.uint8))
    for reuse in (False, True):
        agent = StreamingAgent(config, params, tokenizer, batch_size=b, start_lanes=tuple(args.lanes),
                               reuse_instruction_prefix=reuse)
        state = agent.reset(instructions)
        step = jax.jit(agent_step, static_argnums=0, donate_argnums=2)
        temp = step.lower(agent.static, agent.params, state, pixels, np.ones(b, bool)).compile().memory_analysis()
        times = []
        for k in range(40):
            began = time.perf_counter()
            turn = step(agent.static, agent.params, state, pixels, np.arange(b) // 2 <= k)
            state = turn.state
            turn.actions.block_until_ready()
            times.append(time.perf_counter() - began)
        computed, needed = int(state.prefill_tokens.computed), int(state.prefill_tokens.needed)
        print(f"reuse {reuse}: {np.mean(times[16:]):.3f} s per turn, prefill computed {computed} needed {needed}, "
              f"temp {temp.temp_size_in_bytes / 1e6:.1f} MB")


def print_table(result: dict) -> None:
    print(f"device: {jax.devices()[0].device_kind}   max_steps {result['max_steps']}")
    print(f"{'policy':<8}{'runner':<40}{'batch':>6}{'episodes/h':>12}{'ratio':>7}{'steps/ep':>9}{'util':>6}"
          f"{'pre-tail':>9}{'tail':>6}{'waited':>7}{'prefill c/n':>12}{'compile s':>10}")
    fmt = lambda r, k: f"{r[k]:.2f}" if k in r else "-"  # noqa: E731
    for r in result["rows"]:
        compile_s = f"{r['compile_s']:.1f}" if "compile_s" in r else "-"
        per_episode = f"{r['steps'] / r.get('episodes', r.get('batch_episodes', 1)):.1f}" if "steps" in r else "-"
        print(f"{r['policy']:<8}{r['runner']:<40}{r['batch']:>6}{r['episodes_per_hour']:>12.0f}{r['ratio']:>7.2f}"
              f"{per_episode:>9}{fmt(r, 'utilisation'):>6}{fmt(r, 'utilisation_before_tail'):>9}"
              f"{fmt(r, 'tail_share'):>6}{fmt(r, 'waited_share'):>7}{fmt(r, 'prefill_ratio'):>12}{compile_s:>10}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gpu-7b", action="store_true", help="7B shapes, random weights, one device")
    parser.add_argument("--lane-step", action="store_true",
                        help="time the lane step alone without and with prefix reuse (--batch, --lanes)")
    parser.add_argument("--max-steps", type=int, default=None, help="step limit (default 40 CPU, 64 GPU)")
    parser.add_argument("--batches", type=int, nargs="+", default=[8, 32], help="CPU mode batch sizes")
    parser.add_argument("--episodes-per-row", type=int, default=6, help="CPU mode: episodes timed = this x batch")
    parser.add_argument("--stop-scale", type=float, default=0.5,
                        help="CPU mode: STOP's lm_head column x this (episode lengths spread over the limit)")
    parser.add_argument("--lanes", type=int, nargs="*", default=[1, 2, 4],
                        help="CPU mode: agent.start_lanes of the refill + lanes rows, without and with prefix reuse "
                             "(none: no such rows); a row with lanes scaled to the batch (1, 2, ... batch/4) follows")
    parser.add_argument("--with-plain-refill", action="store_true",
                        help="CPU mode: also the agent's refill row without lanes (slow at batch 32)")
    parser.add_argument("--policies", nargs="+", default=["oracle", "agent"], choices=["oracle", "agent"],
                        help="CPU mode: which policies to time")
    parser.add_argument("--with-imperative", action="store_true", help="CPU mode: also time the imperative loop")
    parser.add_argument("--batch", type=int, default=32, help="--gpu-7b batch size")
    parser.add_argument("--config", default=None,
                        help="the model config (default configs/tiny.yaml; --gpu-7b: configs/streamvln_7b.yaml)")
    parser.add_argument("--with-batch1", action="store_true", help="--gpu-7b: also time our rollout at batch 1")
    parser.add_argument("--imperative-episodes", type=int, default=2, help="CPU mode: episodes timed in the loop")
    parser.add_argument("--out", default="bench_eval.json")
    args = parser.parse_args()
    if args.max_steps is None:
        args.max_steps = 64 if args.gpu_7b else 500
    if args.config is None:
        args.config = os.path.join(ROOT, "configs", "streamvln_7b.yaml" if args.gpu_7b else "tiny.yaml")
    if args.lane_step:
        return lane_step_mode(args)
    result = gpu_7b_mode(args) if args.gpu_7b else cpu_mode(args)
    result["device"] = jax.devices()[0].device_kind
    print_table(result)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()

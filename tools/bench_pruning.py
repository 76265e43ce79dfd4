"""Voxel pruning on GridWorld-CE RGB-D episodes: fraction of memory tokens and of all visual tokens pruned against
voxel size, stride and threshold (paper: 28% memory, 32% all on R2R), the time pruning adds per window, and the
agent's window-start time with the memory prefill compacted into fewer slots against masked in place.

    python tools/bench_pruning.py [--scenes 3] [--episodes 2] [--layers 4] [--out bench_pruning.json]

Episodes come from `sim.make_dataset` (oracle gt actions), replayed at 384x384 with StreamVLN's squashed
intrinsics; one frame per turn (every 4 steps), windows of 8 turns and 8 memory frames as the agent builds them
(docs/streamvln_facts.md, "Streaming inference"). Prints tables and writes JSON."""

import argparse
import functools
import glob
import json
import os
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from streamvln_jax.agent.pruning import token_voxel_ids, voxel_prune_mask
from streamvln_jax.config import AgentConfig

GRID = (14, 14)
MEMORY, WINDOW, ACTIONS = 8, 8, 4
VOXELS = (0.05, 0.1, 0.15, 0.2, 0.4)  # 0.15: between the two closest to the paper
STRIDES = (4, 8, 16)
THRESHOLDS = (0.0, 0.1, 0.3)
PAPER = {"memory": 0.28, "all": 0.32}


def turn_frames(scenes: int, episodes: int):
    """[(depth [T, 384, 384] metres, pose [T, 4, 4], intrinsics [4, 4])] per episode, one frame per turn."""
    from streamvln_jax.vlnce.episodes import load_episodes
    from streamvln_jax.sim import camera_to_world, core, intrinsics_matrix, make_dataset
    from streamvln_jax.sim.scene import load_scene

    params = core.EnvParams()
    out = tempfile.mkdtemp(prefix="bench_pruning_")
    make_dataset(out, num_scenes=scenes, episodes_per_scene=episodes, seed=7, val_fraction=0.0, progress=True)
    files = sorted(glob.glob(os.path.join(out, "episodes", "*", "*.json.gz")))
    eps = [e for f in files if "_gt" not in f and "guide" not in f for e in load_episodes(f)]
    reset, step = jax.jit(core.reset, static_argnums=0), jax.jit(core.step, static_argnums=0)
    k = intrinsics_matrix(params)
    result = []
    for ep in tqdm(eps, desc="render", unit="episode"):
        scene = core.to_device(load_scene(os.path.join(out, "scenes", ep.scene_id)))
        arrays = core.to_device(core.episode_arrays(load_scene(os.path.join(out, "scenes", ep.scene_id)), ep))
        state, obs = reset(params, scene, arrays)
        depths, poses = [], []
        for t, action in enumerate(list(ep.gt_actions or [])):
            if t % ACTIONS == 0:
                depths.append(core.depth_metres(params, np.asarray(obs["depth"])[..., 0]))
                poses.append(np.asarray(camera_to_world(state.position, state.yaw, params.camera_height)))
            if action == 0:
                break
            state, obs, _ = step(params, scene, arrays, state, action)
        result.append((np.stack(depths).astype(np.float32), np.stack(poses), k))
    return result


def windows(num_turns: int):
    """(memory turns, window turns) of every window: memory at steps 0, t0/8, ...
    (docs/streamvln_facts.md, "Streaming inference")."""
    for first in range(0, num_turns, WINDOW):
        t0 = first * ACTIONS
        memory = [s // ACTIONS for s in range(0, t0, max(t0 // MEMORY, 1))] if t0 else []
        yield memory, list(range(first, min(first + WINDOW, num_turns)))


_mask = jax.jit(voxel_prune_mask)


def fractions(ids: np.ndarray, stride: int, threshold: float):
    """Mean pruned fraction of memory tokens (Prune-Mem, at window starts) and of all visual tokens of a window's
    context at its last turn (Prune-All), over the windows that have memory."""
    mem_f, all_f = [], []
    for memory, window in windows(len(ids)):
        if not memory:
            continue
        mem = _mask(jnp.asarray(ids[memory]), jnp.int32(stride), jnp.float32(threshold))
        mem_f.append(1 - float(mem.mean()))
        ctx = np.full((MEMORY + WINDOW,) + GRID, -1, np.int32)
        ctx[:MEMORY], ctx[MEMORY:MEMORY + len(window)] = ids[memory], ids[window]
        keep = np.asarray(_mask(jnp.asarray(ctx), jnp.int32(stride), jnp.float32(threshold)))
        all_f.append(1 - keep[:MEMORY + len(window)].mean())
    return float(np.mean(mem_f)), float(np.mean(all_f)), len(mem_f)


def timed(fn, *args, repeats=20):
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def window_start_times(episode, layers: int, repeats: int = 5):
    """ms of the agent's window-start turn with memory (turn 8) and of its first window start (turn 0, no memory),
    with the prefill at one full-length chunk (prefill_buckets=1, pruned tokens masked in place) against the
    shortest of 4 fixed lengths (kept tokens compacted), for pruning none and memory. tools/bench_agent.py's model
    (Qwen2-0.5B width x `layers`, small SigLIP) at 384 px (196 tokens/frame), float32, batch 1, real GridWorld-CE
    depth and poses; the LM head never picks STOP. Each turn is timed by re-running the jitted step on a copy of
    the state before it, all cases interleaved `repeats` times (min and median reported)."""
    import sys

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from bench_agent import INSTRUCTION, make_frames, mid_config

    from streamvln_jax import model as M
    from streamvln_jax.agent import StreamingAgent
    from streamvln_jax.agent.turn import agent_step, chunk_lengths
    from streamvln_jax.text.tokenizer import action_token_ids, build_tiny_tokenizer

    depth, pose, k = episode
    cfg = mid_config(layers, 384)
    tokenizer = build_tiny_tokenizer([INSTRUCTION], vocab_size=cfg.model.llm.vocab_size)
    params = M.init_params(cfg.model, jax.random.key(0), scale=0.02)
    stop, fwd, left, _ = action_token_ids(tokenizer)
    head = params["llm"]["lm_head"].at[:, stop].set(0.0).at[:, left].set(-params["llm"]["lm_head"][:, fwd])
    params = {**params, "llm": {**params["llm"], "lm_head": head}}
    frames = make_frames(384, WINDOW + 1)
    step = jax.jit(agent_step, static_argnums=0)
    cases = []
    for pruning in ("none", "memory"):
        for buckets in (1, 4):
            agent = StreamingAgent(cfg, params, tokenizer, 1, pruning=pruning, prefill_buckets=buckets)
            state = agent.reset([INSTRUCTION])
            for turn in range(WINDOW + 1):
                inputs = (frames[turn][None], jnp.asarray(depth[turn][None]), jnp.asarray(pose[turn][None]),
                          jnp.asarray(k[None]))
                if turn in (0, WINDOW):
                    before = jax.tree.map(jnp.copy, state)
                    run = functools.partial(lambda st, s, x: step(st, params, jax.tree.map(jnp.copy, s), x[0], None,
                                                                  *x[1:]), agent.static, before, inputs)
                    written = int(run().state.cache.length[0]) - (ACTIONS - 1)  # the window's slots before decoding
                    chunk = min(n for n in chunk_lengths(agent.static, agent.static.start_chunk) if n >= written)
                    cases.append((dict(pruning=pruning, buckets=buckets, turn=turn, tokens=written, chunk=chunk), run))
                state, _ = agent.act(state, *[np.asarray(x) for x in inputs])
    times = [[] for _ in cases]
    for _ in tqdm(range(repeats), desc="window starts", unit="round"):  # interleaved: load spikes hit every case
        for (_, run), ms in zip(cases, times):
            start = time.perf_counter()
            jax.block_until_ready(run())
            ms.append(1e3 * (time.perf_counter() - start))
    return [dict(row, ms_min=min(ms), ms_median=float(np.median(ms))) for (row, _), ms in zip(cases, times)]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=2, help="episodes per scene")
    parser.add_argument("--layers", type=int, default=4, help="decoder layers of the timed agent")
    parser.add_argument("--out", default="bench_pruning.json")
    args = parser.parse_args()
    episodes = turn_frames(args.scenes, args.episodes)
    turns = sum(len(d) for d, _, _ in episodes)
    print(f"device: {jax.devices()[0].device_kind}; {len(episodes)} episodes, {turns} turns (frames), 384x384 depth")
    rows = []
    for voxel in VOXELS:
        ids = [np.asarray(token_voxel_ids(jnp.asarray(d), jnp.asarray(np.repeat(k[None], len(d), 0)),
                                          jnp.asarray(p), voxel, grid=GRID)) for d, p, k in episodes]
        invalid = float(np.mean(np.concatenate([i.reshape(-1) for i in ids]) < 0))
        for stride in STRIDES:
            for threshold in THRESHOLDS:
                per = [fractions(i, stride, threshold) for i in ids if len(i) > WINDOW]
                weights = np.array([n for _, _, n in per], float)
                mem = float(np.average([m for m, _, _ in per], weights=weights))
                allf = float(np.average([a for _, a, _ in per], weights=weights))
                rows.append(dict(voxel=voxel, stride=stride, threshold=threshold, memory_pruned=mem,
                                 all_pruned=allf, invalid_depth=invalid, windows=int(weights.sum())))
    print(f"\n{'voxel m':>8}{'stride':>7}{'thresh':>7}{'memory %':>10}{'all %':>8}{'mem/paper':>10}{'all/paper':>10}")
    for r in rows:
        print(f"{r['voxel']:>8.2f}{r['stride']:>7}{r['threshold']:>7.1f}{100 * r['memory_pruned']:>10.1f}"
              f"{100 * r['all_pruned']:>8.1f}{r['memory_pruned'] / PAPER['memory']:>10.2f}"
              f"{r['all_pruned'] / PAPER['all']:>10.2f}")
    best = min(rows, key=lambda r: abs(r["memory_pruned"] - PAPER["memory"]) + abs(r["all_pruned"] - PAPER["all"]))
    print(f"closest to the paper's 28% / 32%: voxel {best['voxel']} m, stride {best['stride']}, "
          f"threshold {best['threshold']} ({100 * best['memory_pruned']:.1f}% / {100 * best['all_pruned']:.1f}%)")

    d, p, k = episodes[0]
    ids_fn = jax.jit(lambda d, k, p: token_voxel_ids(d, k, p, 0.2, grid=GRID))
    t_ids = timed(ids_fn, jnp.asarray(d[:1]), jnp.asarray(k[None]), jnp.asarray(p[:1]))
    ctx = jnp.asarray(np.random.default_rng(0).integers(-1, 500, (MEMORY + WINDOW,) + GRID), jnp.int32)
    t_mask = timed(_mask, ctx, jnp.int32(8), jnp.float32(0.1))
    per_window = WINDOW * (t_ids + t_mask)
    print(f"\ntime per turn: voxel ids of one 384x384 frame {1e3 * t_ids:.2f} ms, Algorithm 1 over 16 frames "
          f"{1e3 * t_mask:.2f} ms; per window of 8 turns (all mode) {1e3 * per_window:.1f} ms")
    long_episode = max(episodes, key=lambda e: len(e[0]))
    if len(long_episode[0]) <= WINDOW:
        raise SystemExit("no episode reaches a window start with memory; use more --scenes/--episodes")
    starts = window_start_times(long_episode, args.layers)
    a = AgentConfig()
    print(f"\nagent window-start turn, Qwen2-0.5B width x {args.layers} layers + small SigLIP, 384 px, fp32, batch 1 "
          f"(voxel {a.voxel_size} m, stride {a.prune_stride}, threshold {a.prune_threshold}); ratio against "
          "prefill_buckets=1 of the same row")
    print(f"{'pruning':>8}{'turn':>6}{'buckets':>8}{'tokens':>8}{'chunk':>7}{'min ms':>9}{'ratio':>7}"
          f"{'median ms':>11}{'ratio':>7}")
    starts.sort(key=lambda r: (r["pruning"], r["turn"], r["buckets"]))
    for r in starts:
        base = next(b for b in starts if (b["pruning"], b["turn"], b["buckets"]) == (r["pruning"], r["turn"], 1))
        r["ratio_min"], r["ratio_median"] = r["ms_min"] / base["ms_min"], r["ms_median"] / base["ms_median"]
        print(f"{r['pruning']:>8}{r['turn']:>6}{r['buckets']:>8}{r['tokens']:>8}{r['chunk']:>7}{r['ms_min']:>9.0f}"
              f"{r['ratio_min']:>7.2f}{r['ms_median']:>11.0f}{r['ratio_median']:>7.2f}")
    with open(args.out, "w") as f:
        json.dump({"device": jax.devices()[0].device_kind, "episodes": len(episodes), "turns": turns,
                   "paper": PAPER, "rows": rows, "closest": best,
                   "ms_voxel_ids_per_frame": 1e3 * t_ids, "ms_prune_mask_16_frames": 1e3 * t_mask,
                   "ms_added_per_window": 1e3 * per_window,
                   "window_starts": starts}, f, indent=1)


if __name__ == "__main__":
    main()

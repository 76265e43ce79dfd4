"""The evaluation runner: builds a policy, shards the episodes, runs jitted batches, appends one JSON line per
episode to the results file (flushed each time, so a kill loses nothing written), resumes by skipping episodes
already there, writes a summary JSON and episode videos. Also the imperative runner (a Python loop over GridEnv,
one episode at a time): the reference of the tests and the baseline of tools/bench_eval.py.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import Iterable, Sequence

import numpy as np

from streamvln_jax.config import Config
from streamvln_jax.errors import UserError
from streamvln_jax.vlnce.metrics import format_summary, summarize
from streamvln_jax.vlnce.provenance import checkpoint_hash, file_hash
from streamvln_jax.vlnce.results import (RESULTS, SUMMARY, ResultWriter, claim_results, episode_key,  # noqa: F401
                                        read_results, results_path, shard_episodes, summary_of, write_summary)


# ------------------------------------------------------------------------------------------------ policies


@dataclasses.dataclass
class PolicyBundle:
    """A policy in both forms plus what it needs: `jitted` (for eval.rollout), its `params`, an `imperative`
    factory (batch 1), the config (with the model section of a checkpoint), its identity for provenance (the
    checkpoint's params manifest hash) and whether it cuts an instruction (agent.max_instruction_tokens)."""

    name: str
    jitted: object
    params: object
    config: object
    make_imperative: object
    identity: dict = dataclasses.field(default_factory=dict)
    truncates: object = lambda instruction: False  # noqa: E731


def sim_params_for(sim, config, needs_rgb: bool):
    """The simulator settings of a run from the config, rendering at the model's image size for a policy that
    looks (the frames go straight to the model, docs/streamvln_facts.md, "GridWorld-CE design"), no rendering
    for oracle/random."""
    return sim.params_from_config(config, config.model.vision.image_size if needs_rgb else None)


def build_policy(spec: str, config, batch_size: int, oracle_radius: float = 0.25, mesh=None) -> PolicyBundle:
    """`oracle`, `random` or a checkpoint folder (model.yaml + params/ + tokenizer files); a checkpoint's agent
    is sharded over `mesh` when one is given (agent.state.state_shardings)."""
    from streamvln_jax.eval import policies
    from streamvln_jax.sim.gridworld import GridWorld

    actions_per_turn = config.agent.actions_per_turn
    if spec == "oracle":  # GridWorld-CE's geodesic follower
        sim_params = sim_params_for(GridWorld(), config, False)
        return PolicyBundle(spec, policies.OraclePolicy(sim_params, oracle_radius, actions_per_turn), None, config,
                            functools.partial(policies.ImperativeOracle, actions_per_turn))
    if spec == "random":
        return PolicyBundle(spec, policies.RandomPolicy(actions_per_turn), None, config,
                            functools.partial(policies.ImperativeRandom, actions_per_turn))
    return _checkpoint_policy(spec, config, batch_size, mesh)


def _checkpoint_policy(path: str, config, batch_size: int, mesh=None) -> PolicyBundle:
    from streamvln_jax.agent import StreamingAgent
    from streamvln_jax.eval import policies
    from streamvln_jax.model import load_pretrained
    from streamvln_jax.text.tokenizer import load_tokenizer

    if not os.path.isdir(path):
        raise UserError(f"--policy {path}: not 'oracle', 'random' or a checkpoint folder")
    model_cfg, params = load_pretrained(path)
    tokenizer = load_tokenizer(path)
    config = dataclasses.replace(config, model=model_cfg)
    agent = StreamingAgent(config, params, tokenizer, batch_size=batch_size, mesh=mesh)
    make_imperative = lambda: policies.ImperativeAgent(StreamingAgent(config, params, tokenizer, 1))  # noqa: E731
    return PolicyBundle(path, policies.AgentPolicy(agent), agent.params, config, make_imperative,
                        {"params": checkpoint_hash(path)}, lambda text: agent.fit_instruction(text)[1])


# Agent settings that change how fast a result is computed, never the result (each is checked exact by its tests):
# a rerun that changes them (or --batch, which picks the default lanes) resumes the same results.
SPEED_ONLY_AGENT_KEYS = ("start_lanes", "auto_lanes", "prefill_buckets", "slot_buckets", "reuse_instruction_prefix")


def result_config(config: Config, looks: bool) -> dict:
    """The config sections a policy's results depend on: the simulator's, and the agent's and model's for a
    checkpoint, which `looks` (the oracle and random read only agent.actions_per_turn)."""
    from streamvln_jax.config import to_dict

    config = to_dict(config)
    if looks:  # a model that looks: the agent and model sections matter
        agent = {k: v for k, v in config["agent"].items() if k not in SPEED_ONLY_AGENT_KEYS}
        return {"sim": config["sim"], "agent": agent, "model": config["model"]}
    return {"sim": config["sim"], "agent": {"actions_per_turn": config["agent"]["actions_per_turn"]}}


def eval_producer(bundle: PolicyBundle, options: "EvalOptions") -> dict:
    """What the results of this run depend on (vlnce.provenance): the policy, its params, the config, the episode
    file, the seed of the random policy, a simulator other than the default."""
    producer = {"policy": bundle.name if bundle.name in ("oracle", "random") else os.path.abspath(bundle.name),
                **bundle.identity, "config": result_config(bundle.config, bundle.jitted.needs_rgb),
                "episodes": file_hash(options.episodes_file) if options.episodes_file else None}
    if bundle.name == "random":
        producer["seed"] = options.seed
    if options.sim != EvalOptions.sim:  # another simulator's results never join GridWorld-CE's folders
        producer["sim"] = options.sim
    return producer


# ------------------------------------------------------------------------------------------------ episodes


def public_record(record: dict) -> dict:
    return {k: v for k, v in record.items() if k != "positions"}


# ------------------------------------------------------------------------------------------------ the run


@dataclasses.dataclass
class EvalOptions:
    out_dir: str
    batch_size: int = 8
    rank: int = 0
    world_size: int = 1
    videos: int = 0
    seed: int = 0
    progress: bool = True
    fail_after: int | None = None  # raise after writing this many records (tests of resuming)
    refill: bool = True  # continuous batching (eval.refill); False: fixed batches of a whole scan each
    sim: str = "gridworld"  # the simulator, by its name in eval.simulators
    records_per_call: int | None = None  # refill: records per device call (default 4 x batch): what a crash can lose
    episodes_file: str | None = None  # hashed into the folder's provenance
    overwrite: bool = False  # a folder of another producer is moved aside (else refused)


def _batches(items: list, size: int) -> Iterable[list]:
    for i in range(0, len(items), size):
        yield items[i: i + size]


def run_eval(bundle: PolicyBundle, episodes: Sequence, scenes_dir: str, options: EvalOptions) -> dict:
    """Evaluates this rank's share of `episodes`; returns the summary of every record in the results files."""
    from tqdm import tqdm

    from streamvln_jax.eval.simulators import get_simulator

    sim = get_simulator(options.sim)
    mine = shard_episodes(episodes, options.rank, options.world_size)
    claim_results(options.out_dir, eval_producer(bundle, options), options.overwrite,
                  defaults={"config": result_config(Config(), bundle.jitted.needs_rgb)})
    done = {episode_key(r["scene_id"], r["episode_id"]) for r in read_results(options.out_dir)}
    todo = [e for e in mine if episode_key(e.scene_id, e.episode_id) not in done]
    video_keys = {episode_key(e.scene_id, e.episode_id) for e in mine[: options.videos]}
    sim_params = sim_params_for(sim, bundle.config, bundle.jitted.needs_rgb)
    writer = ResultWriter(results_path(options.out_dir, options.rank, options.world_size))
    written = []
    try:
        if todo:
            store = sim.scene_store(sim_params, scenes_dir, [e.scene_id for e in todo])
            by_key = {episode_key(e.scene_id, e.episode_id): e for e in todo}
            bar = tqdm(total=len(todo), desc=f"eval {os.path.basename(bundle.name.rstrip('/'))}", unit="episode",
                       disable=not options.progress)
            for records in _record_batches(bundle, sim, sim_params, store, todo, options):
                for record in records:
                    episode = by_key[episode_key(record["scene_id"], record["episode_id"])]
                    if bundle.truncates(episode.instruction):
                        record["instruction_truncated"] = True
                    writer.write(public_record(record))
                    written.append(record)
                    if episode_key(episode.scene_id, episode.episode_id) in video_keys:
                        write_video(options.out_dir, sim, sim_params, store, episode, record)
                    bar.update(1)
                    running = summarize(written)
                    bar.set_postfix(SR=f"{100 * running['success']:.1f}", SPL=f"{100 * running['spl']:.1f}")
                    if options.fail_after is not None and len(written) >= options.fail_after:
                        raise RuntimeError(f"injected failure after {len(written)} episodes")
            bar.close()
    finally:
        writer.close()
    records = read_results(options.out_dir)
    summary = summary_of(records, options.out_dir, **pruning_summary(records), policy=bundle.name,
                         rank_episodes=len(mine), evaluated_now=len(written))
    if not written:
        summary["note"] = (f"no new episodes ({len(mine)} asked for, {len(mine) - len(todo)} of them already in "
                           f"{options.out_dir}): the means are of the {len(records)} records there")
    write_summary(options.out_dir, summary, SUMMARY if options.world_size == 1 else f"summary.rank{options.rank}.json")
    return summary


def _record_batches(bundle, sim, sim_params, store, todo: list, options: EvalOptions) -> Iterable[list]:
    """Lists of records as the device hands them over: with refill, as episodes finish (at most
    records_per_call + batch per list); without, one fixed batch at a time."""
    from streamvln_jax.eval.refill import RefillRollout
    from streamvln_jax.eval.rollout import Rollout, make_batch

    if options.refill:
        program = RefillRollout(sim, sim_params, bundle.jitted, bundle.params, batch_size=options.batch_size,
                                records_per_call=options.records_per_call)
        yield from program.record_batches(store, todo, options.seed)
        return
    program = Rollout(sim, sim_params, bundle.jitted, bundle.params)
    for batch in _batches(todo, options.batch_size):
        yield program(make_batch(store, batch, options.batch_size, options.seed))


def pruning_summary(records: Sequence[dict]) -> dict:
    """Shares of memory and visual tokens pruned over all records that carry pruning counts ({} if none)."""
    from streamvln_jax.eval.policies import PRUNING_COUNTS
    from streamvln_jax.eval.rollout import pruning_record

    counted = [r["pruning"] for r in records if isinstance(r.get("pruning"), dict)]
    if not counted:
        return {}
    shares = pruning_record({k: sum(c[k] for c in counted) for k in PRUNING_COUNTS})
    return {k: shares[k] for k in ("memory_pruned", "visual_pruned")}


def write_video(out_dir: str, sim, sim_params, store, episode, record: dict) -> str:
    """Replays the episode's actions and writes videos/<scene>_<episode>.gif: the simulator's frames (rendered at
    the run's size) beside the simulator's top-down map if it has one (reference path, agent path, goal), actions
    on the frames."""
    from streamvln_jax.eval.rollout import to_device
    from streamvln_jax.eval.video import write_episode_video

    scene = store[episode.scene_id]
    arrays = to_device(store.episode_arrays(episode))
    dev_scene = to_device(scene)
    reset, step, render = _replay_programs(sim)
    state = reset(sim_params, dev_scene, arrays)
    states = [state]
    for action in record["actions"]:
        states.append(step(sim_params, dev_scene, arrays, states[-1], action))
    frames = [np.asarray(render(sim_params, dev_scene, s)[0]) for s in states]
    name = f"{episode.scene_name}_{episode.episode_id}.gif"
    return write_episode_video(os.path.join(out_dir, "videos", name), np.stack(frames),
                               list(record["actions"]) + [None], sim.top_down(scene, episode, states))


@functools.lru_cache(maxsize=None)
def _replay_programs(sim) -> tuple:
    """The simulator's jitted reset, step and render (compiled once per process; op by op, a video took ~13 s)."""
    import jax

    return tuple(jax.jit(f, static_argnums=0) for f in (sim.reset, sim.step, sim.render))


# ------------------------------------------------------------------------------------------------ imperative


def run_imperative(env, policy, episodes: Sequence, seed: int = 0, max_steps: int | None = None) -> list:
    """The reference loop: one episode at a time over a GridEnv, a policy turn then its actions one by one
    (docs/streamvln_facts.md, "Streaming inference"). Records have the same keys as the jitted runner's."""
    from streamvln_jax.eval.policies import episode_seed
    from streamvln_jax.eval.rollout import pruning_record

    records = []
    env = _RecordingEnv(env)
    for episode in episodes:
        obs = env.reset(episode)
        policy.begin(env, episode, episode_seed(seed, episode.scene_id, episode.episode_id))
        actions, turn = [], 0
        while not env.episode_over:
            obs, taken = policy.play_turn(env, obs, turn)
            actions += taken
            turn += 1
            if not taken and not env.episode_over:
                raise RuntimeError(f"episode {episode.episode_id}: the policy emitted no action at turn {turn}")
        metrics = env.get_metrics()
        records.append({
            "scene_id": episode.scene_id, "episode_id": episode.episode_id, "trajectory_id": episode.trajectory_id,
            "metrics": metrics, "steps": len(actions), "actions": actions,
            "positions": np.stack(env.positions),
        })
        counts = policy.stats()
        if counts:
            records[-1]["pruning"] = pruning_record(counts)
    return records


class _RecordingEnv:
    """Passes everything to the env and records the agent position after reset and every step."""

    def __init__(self, env):
        self._env = env
        self.positions: list = []

    def reset(self, episode):
        obs = self._env.reset(episode)
        self.positions = [self._env.agent_pose()[0]]
        return obs

    def step(self, action):
        obs = self._env.step(action)
        self.positions.append(self._env.agent_pose()[0])
        return obs

    def __getattr__(self, name):
        return getattr(self._env, name)


def print_summary(summary: dict) -> None:
    if "note" in summary:
        print(summary["note"])
    line = format_summary(summary)
    if "memory_pruned" in summary:
        line += f"  pruned: memory {_percent(summary['memory_pruned'])}  visual {_percent(summary['visual_pruned'])}"
    print(line)


def _percent(share) -> str:
    """A pruned share, or "-" when nothing was counted (nan in memory, null once read back from JSON)."""
    return "-" if share is None or share != share else f"{100 * share:.1f}%"

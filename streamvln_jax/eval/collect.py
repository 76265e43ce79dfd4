"""Collect oracle or DAgger trajectories in the StreamVLN trajectory format, with depth and poses.

    streamvln-jax collect --episodes PATH --out DIR [--scenes DIR] [--policy oracle|CHECKPOINT --beta B] [--seed S]
                          [--config YAML] [key=value ...]

Writes DIR/annotations.json + DIR/images/<scene>_<dataset>_<id:06d>/{rgb/NNN.jpg, depth/NNN.png, poses.npy}
(docs/data_format.md), which the training pipeline reads unchanged. Frames are rendered at the config's
sim.height x sim.width (configs/tiny.yaml: 112x112; `sim.height=480 sim.width=640` gives the release's 640x480).
"""

from __future__ import annotations

import argparse
import dataclasses
import os

from streamvln_jax.eval.cli import DEFAULT_CONFIG, default_scenes_dir

MAX_ACTIONS = 498  # docs/streamvln_facts.md, "Trajectory data": the generator skips episodes with more actions


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--episodes", required=True, help="episode file (R2R-CE json.gz)")
    parser.add_argument("--out", required=True, help="trajectory folder to write (annotations.json + images/)")
    parser.add_argument("--scenes", default=None, help="scene folder (default: beside the episodes folder)")
    parser.add_argument("--policy", default="oracle", help="'oracle' (expert only) or a checkpoint folder (DAgger)")
    parser.add_argument("--beta", type=float, default=0.5,
                        help="DAgger: probability that the expert drives a 4-action chunk (the policy drives "
                             "with 1-beta); ignored for --policy oracle")
    parser.add_argument("--seed", type=int, default=0, help="seed of the beta draws")
    parser.add_argument("--dataset", default="gridworld", help="dataset name in the video folder names")
    parser.add_argument("--config", default=None, help=f"YAML config (default {DEFAULT_CONFIG})")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides")
    parser.add_argument("--limit", type=int, default=None, help="only the first N episodes")
    parser.add_argument("--no-progress", action="store_true")


@dataclasses.dataclass
class CollectStats:
    written: int = 0
    skipped_long: int = 0  # over MAX_ACTIONS, or the expert never stopped within the step limit
    policy_chunks: int = 0
    expert_chunks: int = 0


class _Stepper:
    """Jitted reset / step / waypoint oracle (docs/streamvln_facts.md, "Oracle follower": reference_path[k] at
    radius 0.5, 0.25 at the last point) for one episode at a time. The jitted functions are module-level, so a
    second collection in the same process does not compile again."""

    def __init__(self, env):
        self.env = env
        jitted = _jitted()
        self.reset = jitted["reset"]
        self.step = jitted["step"]
        self.expert = lambda s, e, st, o: jitted["expert"](env, s, e, st, o, "waypoint")
        self.pose = lambda st: jitted["pose"](st.position, st.yaw, env.camera_height)


_JITTED: dict = {}


def _jitted() -> dict:
    if not _JITTED:
        import jax

        from streamvln_jax.sim import core, geometry, oracle

        _JITTED.update(reset=jax.jit(core.reset, static_argnums=0), step=jax.jit(core.step, static_argnums=0),
                       expert=jax.jit(oracle.oracle_action, static_argnums=(0, 5)),
                       pose=jax.jit(geometry.camera_to_world, static_argnums=2))
    return _JITTED


def collect_episode(stepper, scene, arrays, episode, agent=None, beta: float = 1.0, rng=None, stats=None):
    """One trajectory: (rgb list, depth metres list, poses [L,4,4], stored actions [-1, l_0 .. l_{L-2}]) or None
    when the expert does not STOP within the step limit or needs more than MAX_ACTIONS actions.

    Every step is labelled with the expert's action; a chunk is driven by the policy with probability 1-beta,
    except that the policy's STOP (or no action) is replaced by the expert's action, and the episode ends when
    the expert says STOP, so the final (unstored) STOP is the expert's (docs/streamvln_facts.md, "Trajectory data")."""
    import numpy as np

    from streamvln_jax.sim import oracle

    env = stepper.env
    state, obs = stepper.reset(env, scene, arrays)
    ostate = oracle.init_oracle_state(arrays)
    agent_state = agent.reset([episode.instruction]) if agent is not None else None
    rgb, depth, poses, labels = [], [], [], []
    chunk = None
    for t in range(env.max_steps):
        rgb.append(np.asarray(obs["rgb"]))
        depth.append(np.asarray(obs["depth"], np.float32)[..., 0] * np.float32(env.max_depth))
        poses.append(np.asarray(stepper.pose(state), np.float32))
        if t % 4 == 0:
            expert_drives = agent is None or rng.random() < beta
            if agent is not None:  # the agent sees every turn's frame, so its streaming context stays whole
                agent_state, chunk = agent.act(agent_state, rgb[-1][None], *agent_geometry(agent, env, depth, poses))
                chunk = chunk[0]
            if stats is not None:
                stats.expert_chunks += int(expert_drives)
                stats.policy_chunks += int(not expert_drives)
        label, ostate = stepper.expert(scene, arrays, state, ostate)
        label = int(label)
        if label == 0:
            if len(labels) + 1 > MAX_ACTIONS:
                return None
            return rgb, depth, np.stack(poses), [-1] + labels
        labels.append(label)
        action = label if expert_drives else int(chunk[t % 4])
        if action <= 0:
            action = label
        state, obs, _ = stepper.step(env, scene, arrays, state, action)
    return None


def agent_geometry(agent, env, depth: list, poses: list) -> tuple:
    """(depth [1, H, W] metres, pose [1, 4, 4], intrinsics [1, 4, 4]) of the latest frame for an agent that prunes
    by voxels (agent.pruning != "none"), else () (docs/streamvln_facts.md, "Camera, pose and intrinsics": float32)."""
    if agent.static.agent.pruning == "none":
        return ()
    from streamvln_jax.sim.geometry import intrinsics_matrix

    return depth[-1][None], poses[-1][None], intrinsics_matrix(env)[None]


def collect(episodes, scenes_dir: str, out_dir: str, config, policy: str = "oracle", beta: float = 0.5,
            seed: int = 0, dataset: str = "gridworld", progress: bool = True) -> CollectStats:
    """Writes the trajectories of `episodes` to out_dir; returns counts."""
    import numpy as np
    from tqdm import tqdm

    from streamvln_jax.data.trajectories import video_name, write_annotations, write_episode
    from streamvln_jax.errors import UserError
    from streamvln_jax.eval.rollout import SceneStore
    from streamvln_jax.sim import core

    if not 0.0 <= beta <= 1.0:
        raise UserError(f"--beta must be in [0, 1], got {beta}")
    agent = None
    if policy != "oracle":
        from streamvln_jax.eval.runner import build_policy

        bundle = build_policy(policy, config, 1)
        agent = bundle.jitted.agent
    env = core.EnvParams.from_config(config.sim, render=True)
    store = SceneStore(scenes_dir, [e.scene_id for e in episodes])
    stepper = _Stepper(env)
    rng = np.random.default_rng(seed)
    stats = CollectStats()
    records = []
    for index, episode in enumerate(tqdm(episodes, desc="collect", unit="episode", disable=not progress)):
        scene = core.to_device(store[episode.scene_id])
        arrays = core.to_device(store.episode_arrays(episode, waypoint_fields=True))
        result = collect_episode(stepper, scene, arrays, episode, agent, beta, rng, stats)
        if result is None:
            stats.skipped_long += 1
            continue
        rgb, depth, poses, actions = result
        record_id = int(episode.episode_id) if episode.episode_id.isdigit() else index
        video = video_name(episode.scene_name, dataset, record_id)
        records.append(write_episode(out_dir, record_id, video, rgb, actions, [episode.instruction], depth, poses))
        stats.written += 1
    if not records:
        raise UserError(f"collect: no trajectory written to {out_dir} ({stats.skipped_long} skipped as too long)")
    write_annotations(out_dir, records)
    return stats


def run(args) -> int:
    from streamvln_jax.config import load_config
    from streamvln_jax.errors import UserError
    from streamvln_jax.vlnce.episodes import load_episodes

    config = load_config(args.config or DEFAULT_CONFIG, args.overrides)
    episodes = load_episodes(args.episodes)[: args.limit]
    scenes_dir = args.scenes or default_scenes_dir(args.episodes)
    if not os.path.isdir(scenes_dir):
        raise UserError(f"--scenes {scenes_dir}: scene folder not found")
    beta = 1.0 if args.policy == "oracle" else args.beta
    stats = collect(episodes, scenes_dir, args.out, config, args.policy, beta, args.seed, args.dataset,
                    progress=not args.no_progress)
    print(f"wrote {stats.written} trajectories to {args.out} (skipped {stats.skipped_long} over {MAX_ACTIONS} "
          f"actions or without STOP; chunks: expert {stats.expert_chunks}, policy {stats.policy_chunks})")
    return 0

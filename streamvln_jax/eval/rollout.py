"""Jitted batched rollouts: a policy and GridWorld-CE for a whole batch of episodes as one compiled program.

`lax.scan` over turns; each turn renders one frame per row (only if the policy looks; with depth, camera pose
and intrinsics when the policy prunes by voxels, `needs_depth`), asks the policy for a chunk of up to 4 actions,
and takes 4 simulator steps (docs/streamvln_facts.md, "Streaming inference": one model call, then its actions one by
one). Rows are episodes (possibly of different scenes: every row carries its own padded scene), finished rows are
masked, and the VLN-CE metrics are computed in the graph (`metrics_jax`, docs/streamvln_facts.md, "Metrics").

Static shapes: turns = ceil(max_steps / 4), the grid is fixed per run (`SceneStore`), a short last batch is
padded with finished rows, so one executable serves every batch.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from streamvln_jax.errors import UserError
from streamvln_jax.eval.metrics_jax import episode_metrics_jax
from streamvln_jax.eval.policies import DEFAULT_CHUNK, NO_ACTION, TurnInputs, episode_seed
from streamvln_jax.sim import core
from streamvln_jax.sim.geodesic import grid_graph
from streamvln_jax.sim.geometry import camera_to_world, intrinsics_matrix
from streamvln_jax.sim.scene import AGENT_RADIUS, Scene, load_scene, pad_scene, with_agent_radius

GRID_MULTIPLE = 64  # grids are padded up to a multiple of this, so nearby scene sizes share an executable


def num_turns(max_steps: int, chunk: int = DEFAULT_CHUNK) -> int:
    """Turns of `chunk` actions that cover max_steps steps."""
    return math.ceil(max_steps / chunk)


class SceneStore:
    """Scenes of a run, loaded once, navigable for `agent_radius` (sim.agent_radius) and padded to one grid shape
    (the largest, rounded up to GRID_MULTIPLE); caches each scene's grid graph for the distance fields."""

    def __init__(self, scenes_dir: str, scene_ids: Sequence[str], agent_radius: float = AGENT_RADIUS):
        self.scenes_dir = os.fspath(scenes_dir)
        raw = {sid: with_agent_radius(load_scene(os.path.join(self.scenes_dir, sid)), agent_radius)
               for sid in sorted(set(scene_ids))}
        if not raw:
            raise UserError(f"{self.scenes_dir}: no scenes requested")
        shapes = [np.asarray(s.height).shape for s in raw.values()]
        self.grid = tuple(-(-max(s[k] for s in shapes) // GRID_MULTIPLE) * GRID_MULTIPLE for k in (0, 1))
        self.scenes = {sid: pad_scene(s, self.grid) for sid, s in raw.items()}
        self._graphs: dict = {}

    def __getitem__(self, scene_id: str) -> Scene:
        return self.scenes[scene_id]

    def graph(self, scene_id: str):
        if scene_id not in self._graphs:
            scene = self.scenes[scene_id]
            self._graphs[scene_id] = grid_graph(np.asarray(scene.navigable), float(scene.res))
        return self._graphs[scene_id]

    def episode_arrays(self, episode, waypoint_fields: bool = False) -> core.EpisodeArrays:
        scene = self.scenes[episode.scene_id]
        return core.episode_arrays(scene, episode, waypoint_fields=waypoint_fields, graph=self.graph(episode.scene_id))


@dataclasses.dataclass
class Batch:
    """Host arrays of one batch: B rows, the first `count` real, the rest copies of row 0 marked invalid."""

    episodes: list  # the real Episode objects (len == count)
    scenes: Scene  # [B, ...]
    arrays: core.EpisodeArrays  # [B, ...]
    valid: np.ndarray  # bool [B]
    seeds: np.ndarray  # uint32 [B]
    instructions: list  # B strings (padding rows repeat row 0)

    @property
    def count(self) -> int:
        return len(self.episodes)


def _stack(trees):
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)


def make_batch(store: SceneStore, episodes: Sequence, batch_size: int, seed: int = 0,
               waypoint_fields: bool = False) -> Batch:
    episodes = list(episodes)
    if not 0 < len(episodes) <= batch_size:
        raise ValueError(f"make_batch: got {len(episodes)} episodes for batch size {batch_size}")
    rows = episodes + [episodes[0]] * (batch_size - len(episodes))
    arrays = [store.episode_arrays(e, waypoint_fields) for e in episodes]
    arrays += [arrays[0]] * (batch_size - len(episodes))
    valid = np.arange(batch_size) < len(episodes)
    seeds = np.array([episode_seed(seed, e.scene_id, e.episode_id) for e in rows], np.uint32)
    return Batch(episodes, _stack([store[e.scene_id] for e in rows]), _stack(arrays), valid, seeds,
                 [e.instruction for e in rows])


# ------------------------------------------------------------------------------------------------ the program


def _where_rows(mask, new, old):
    return jax.tree.map(lambda n, o: jnp.where(mask.reshape(mask.shape + (1,) * (n.ndim - 1)), n, o), new, old)


def _compact(acted, *values):
    """Moves the entries where `acted` [B, T] is True to the front of each row (stable), for prefix masks."""
    order = jnp.argsort(~acted, axis=1, stable=True)
    take = lambda v: jnp.take_along_axis(v, order.reshape(order.shape + (1,) * (v.ndim - 2)), axis=1)  # noqa: E731
    return [take(v) for v in (acted, *values)]


def rollout(env: core.EnvParams, policy, turns: int, policy_params, policy_state, scenes, episodes, valid):
    """Runs `turns` turns for every row. Returns a dict of device arrays:
    actions i32 [B, T] (executed actions, then -1), positions f32 [B, T+1, 3], geodesic f32 [B, T+1],
    steps i32 [B], stopped bool [B], and `metrics` (episode_metrics_jax per row), T = policy.chunk * turns."""
    quiet = dataclasses.replace(env, render=False)
    v_reset = jax.vmap(lambda s, e: core.reset(quiet, s, e)[0])
    v_step = jax.vmap(lambda s, e, st, a: core.step(quiet, s, e, st, a)[0])
    v_geo = jax.vmap(core.distance_to_goal)
    v_render = jax.vmap(lambda s, st: core.render(env, s, st.position, st.yaw))
    needs_depth = getattr(policy, "needs_depth", False)

    def observe(sim, inputs):
        if needs_depth:  # one render gives both
            rgb, depth = v_render(scenes, sim)
            return inputs._replace(rgb=rgb, depth=depth[..., 0].astype(jnp.float32), pose=camera_poses(env, sim),
                                   intrinsics=jnp.broadcast_to(intrinsics_matrix(env), (len(valid), 4, 4)))
        return inputs._replace(rgb=v_render(scenes, sim)[0]) if policy.needs_rgb else inputs

    sim = v_reset(scenes, episodes)
    sim = sim._replace(done=sim.done | ~valid)  # padding rows never move

    def sub_step(sim, action):
        acted = (action >= 0) & ~sim.done
        moved = _where_rows(acted, v_step(scenes, episodes, sim, jnp.maximum(action, 0)), sim)
        return moved, (jnp.where(acted, action, NO_ACTION), moved.position, v_geo(scenes, episodes, moved.position),
                       acted)

    def turn(carry, index):
        sim, state = carry
        state, chunk = policy.turn(policy_params, state, observe(sim, TurnInputs(None, sim, scenes, episodes, index)))
        sim, outputs = jax.lax.scan(sub_step, sim, jnp.asarray(chunk, jnp.int32).T)
        return (sim, state), outputs

    (sim, state), (actions, positions, geodesic, acted) = jax.lax.scan(turn, (sim, policy_state), jnp.arange(turns))
    # [turns, chunk, B, ...] -> [B, T, ...]
    flat = lambda x: jnp.moveaxis(x.reshape((turns * x.shape[1],) + x.shape[2:]), 0, 1)  # noqa: E731
    acted, actions, positions, geodesic = _compact(*map(flat, (acted, actions, positions, geodesic)))
    start = jax.vmap(lambda e: jnp.asarray(e.start_position, jnp.float32))(episodes)
    positions = jnp.concatenate([start[:, None], positions], axis=1)
    geodesic = jnp.concatenate([v_geo(scenes, episodes, start)[:, None], geodesic], axis=1)
    trajectory_valid = jnp.concatenate([valid[:, None], acted & valid[:, None]], axis=1)
    metrics = jax.vmap(lambda p, g, m, s, gl, gm: episode_metrics_jax(p, g, m, s, gl, gm, env.success_distance))(
        positions, geodesic, trajectory_valid, sim.stopped, episodes.gt_locations, episodes.gt_mask)
    stats = policy.stats(state) if hasattr(policy, "stats") else {}
    return {"actions": jnp.where(acted, actions, NO_ACTION), "positions": positions, "geodesic": geodesic,
            "steps": jnp.sum(acted, axis=1).astype(jnp.int32), "stopped": sim.stopped & valid, "metrics": metrics,
            "policy_stats": stats, "prefill_tokens": prefill_tokens(state)}


def prefill_tokens(policy_state) -> jax.Array:
    """int32 [2] (computed, needed) prefill tokens the agent counted in its state (AgentState.prefill_tokens);
    zeros for policies without a model."""
    for part in (policy_state, *(policy_state if isinstance(policy_state, tuple) else ())):
        if hasattr(part, "prefill_tokens"):
            return part.prefill_tokens
    return jnp.zeros((2,), jnp.int32)


def camera_poses(env: core.EnvParams, sim: core.State) -> jax.Array:
    """[B, 4, 4] float32 camera-to-world of each row's camera (OpenCV axes), from the simulator state."""
    return jax.vmap(lambda p, y: camera_to_world(p, y, env.camera_height))(sim.position, sim.yaw)


_PROGRAMS: dict = {}


def _program(env, policy, turns):
    """The jitted rollout of one (env, policy, turns), shared by every Rollout of this process (a resumed or
    repeated run in the same process does not compile again)."""
    key = (env, policy, turns)
    if key not in _PROGRAMS:
        def program(*args):  # a function of its own, so its jit cache counts only this key's executables
            return rollout(*args)

        _PROGRAMS[key] = jax.jit(program, static_argnums=(0, 1, 2))
    return _PROGRAMS[key]


class Rollout:
    """One compiled rollout program for a policy: `Rollout(env, policy, params)(batch) -> list of records`.

    `compiles` counts executables (1 in steady state, whatever the scenes, episodes or a short last batch)."""

    def __init__(self, env: core.EnvParams, policy, policy_params=None, max_steps: int | None = None):
        if policy.waits:
            raise ValueError("the fixed-scan rollout gives each row one turn per scan step, and a policy with "
                             "window-start lanes makes rows wait (its episodes would end short of their step "
                             "limit): use eval.refill.RefillRollout, or agent.start_lanes=[]")
        self.env = env
        self.policy = policy
        self.policy_params = policy_params
        self.turns = num_turns(env.max_steps if max_steps is None else max_steps, policy.chunk)
        self._program = _program(env, policy, self.turns)

    @property
    def compiles(self) -> int:
        return self._program._cache_size()

    def run_arrays(self, batch: Batch) -> dict:
        state = self.policy.initial_state(core.to_device(batch.arrays), batch.seeds, batch.instructions)
        out = self._program(self.env, self.policy, self.turns, self.policy_params, state,
                            core.to_device(batch.scenes), core.to_device(batch.arrays), jnp.asarray(batch.valid))
        return jax.device_get(out)

    def __call__(self, batch: Batch) -> list:
        return records_from_arrays(batch, self.run_arrays(batch))


def records_from_arrays(batch: Batch, out: dict) -> list:
    """One result record per real row: scene, episode id, metrics, steps, actions (and the path, for videos)."""
    records = []
    for b, episode in enumerate(batch.episodes):
        steps = int(out["steps"][b])
        metrics = {k: _py(v[b]) for k, v in out["metrics"].items()}
        records.append({
            "scene_id": episode.scene_id, "episode_id": episode.episode_id,
            "trajectory_id": episode.trajectory_id, "metrics": metrics, "steps": steps,
            "actions": [int(a) for a in out["actions"][b, :steps]],
            "positions": np.asarray(out["positions"][b, : steps + 1]),
        })
        if out.get("policy_stats"):
            records[-1]["pruning"] = pruning_record({k: int(v[b]) for k, v in out["policy_stats"].items()})
    return records


def pruning_record(counts: dict) -> dict:
    """The counts of `policies.pruning_counts` plus the pruned shares (nan when nothing was counted)."""
    share = lambda kept, total: 1.0 - kept / total if total else math.nan  # noqa: E731
    return {**counts, "memory_pruned": share(counts["memory_kept"], counts["memory_tokens"]),
            "visual_pruned": share(counts["visual_kept"], counts["visual_tokens"])}


def _py(value):
    value = np.asarray(value)
    return int(value) if np.issubdtype(value.dtype, np.integer) else float(value)

"""Jitted batched rollouts: a `protocols.Policy` and a `protocols.Simulator` (GridWorld-CE, or another of
`eval.simulators`) for a whole batch of episodes as one compiled program.

`lax.scan` over turns; each turn renders one frame per row (only if the policy looks; with depth, camera pose
and intrinsics when the policy prunes by voxels, `needs_depth`), asks the policy for a turn of up to 4 actions,
and takes 4 simulator steps (docs/streamvln_facts.md, "Streaming inference": one model call, then its actions one by
one). Rows are episodes (possibly of different scenes: every row carries its own padded scene), finished rows are
masked, and the VLN-CE metrics are computed in the graph (`metrics_jax`, docs/streamvln_facts.md, "Metrics").

Static shapes: turns = ceil(max_steps / 4), the scene shape is fixed per run (`Simulator.scene_store`), a short
last batch is padded with finished rows, so one executable serves every batch.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from streamvln_jax.eval.metrics_jax import episode_metrics_jax
from streamvln_jax.eval.policies import DEFAULT_ACTIONS_PER_TURN, NO_ACTION, episode_seed, where_rows
from streamvln_jax.protocols import Policy, SceneSource, Simulator, TurnInputs


def num_turns(max_steps: int, actions_per_turn: int = DEFAULT_ACTIONS_PER_TURN) -> int:
    """Turns of `actions_per_turn` actions that cover max_steps steps."""
    return math.ceil(max_steps / actions_per_turn)


@dataclasses.dataclass
class Batch:
    """Host arrays of one batch: B rows, the first `count` real, the rest copies of row 0 marked invalid."""

    episodes: list  # the real Episode objects (len == count)
    scenes: object  # the rows' scenes [B, ...]
    arrays: object  # the rows' episode arrays [B, ...]
    valid: np.ndarray  # bool [B]
    seeds: np.ndarray  # uint32 [B]
    instructions: list  # B strings (padding rows repeat row 0)

    @property
    def count(self) -> int:
        return len(self.episodes)


def stack_trees(trees):
    """One host pytree of stacked leaves [N, ...] from N pytrees of the same structure."""
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)


def to_device(tree):
    """Host pytree -> jax arrays."""
    return jax.tree.map(jnp.asarray, tree)


def make_batch(store: SceneSource, episodes: Sequence, batch_size: int, seed: int = 0) -> Batch:
    episodes = list(episodes)
    if not 0 < len(episodes) <= batch_size:
        raise ValueError(f"make_batch: got {len(episodes)} episodes for batch size {batch_size}")
    rows = episodes + [episodes[0]] * (batch_size - len(episodes))
    arrays = [store.episode_arrays(e) for e in episodes]
    arrays += [arrays[0]] * (batch_size - len(episodes))
    valid = np.arange(batch_size) < len(episodes)
    seeds = np.array([episode_seed(seed, e.scene_id, e.episode_id) for e in rows], np.uint32)
    return Batch(episodes, stack_trees([store[e.scene_id] for e in rows]), stack_trees(arrays), valid, seeds,
                 [e.instruction for e in rows])


# ------------------------------------------------------------------------------------------------ the program


def _compact(acted, *values):
    """Moves the entries where `acted` [B, T] is True to the front of each row (stable), for prefix masks."""
    order = jnp.argsort(~acted, axis=1, stable=True)
    take = lambda v: jnp.take_along_axis(v, order.reshape(order.shape + (1,) * (v.ndim - 2)), axis=1)  # noqa: E731
    return [take(v) for v in (acted, *values)]


def observer(sim: Simulator, sim_params, policy: Policy, scenes):
    """inputs -> inputs with what the policy looks at from the rows' states (`Policy.needs_rgb`, `needs_depth`):
    one render per row gives the frame and the depth."""
    v_render = jax.vmap(lambda scene, state: sim.render(sim_params, scene, state))

    def observe(states, inputs: TurnInputs) -> TurnInputs:
        if policy.needs_depth:
            rgb, depth = v_render(scenes, states)
            b = depth.shape[0]
            return inputs._replace(rgb=rgb, depth=depth[..., 0].astype(jnp.float32),
                                   pose=jax.vmap(lambda state: sim.camera_pose(sim_params, state))(states),
                                   intrinsics=jnp.broadcast_to(sim.intrinsics(sim_params), (b, 4, 4)))
        return inputs._replace(rgb=v_render(scenes, states)[0]) if policy.needs_rgb else inputs

    return observe


def rollout(sim: Simulator, sim_params, policy: Policy, turns: int, policy_params, policy_state, scenes, episodes,
            valid):
    """Runs `turns` turns for every row. Returns a dict of device arrays:
    actions i32 [B, T] (executed actions, then -1), positions f32 [B, T+1, 3], geodesic f32 [B, T+1],
    steps i32 [B], stopped bool [B], and `metrics` (episode_metrics_jax per row),
    T = policy.actions_per_turn * turns."""
    v_reset = jax.vmap(lambda s, e: sim.reset(sim_params, s, e))
    v_step = jax.vmap(lambda s, e, st, a: sim.step(sim_params, s, e, st, a))
    v_geo = jax.vmap(sim.distance_to_goal)
    observe = observer(sim, sim_params, policy, scenes)

    sim_state = v_reset(scenes, episodes)
    sim_state = sim_state._replace(done=sim_state.done | ~valid)  # padding rows never move

    def sub_step(states, action):
        acted = (action >= 0) & ~states.done
        moved = where_rows(acted, v_step(scenes, episodes, states, jnp.maximum(action, 0)), states)
        return moved, (jnp.where(acted, action, NO_ACTION), moved.position, v_geo(scenes, episodes, moved.position),
                       acted)

    def turn(carry, index):
        states, state = carry
        inputs = observe(states, TurnInputs(None, states, scenes, episodes, index))
        state, turn_actions = policy.turn(policy_params, state, inputs)
        states, outputs = jax.lax.scan(sub_step, states, jnp.asarray(turn_actions, jnp.int32).T)
        return (states, state), outputs

    (sim_state, state), (actions, positions, geodesic, acted) = jax.lax.scan(turn, (sim_state, policy_state),
                                                                           jnp.arange(turns))
    # [turns, actions_per_turn, B, ...] -> [B, T, ...]
    flat = lambda x: jnp.moveaxis(x.reshape((turns * x.shape[1],) + x.shape[2:]), 0, 1)  # noqa: E731
    acted, actions, positions, geodesic = _compact(*map(flat, (acted, actions, positions, geodesic)))
    start = jax.vmap(lambda e: jnp.asarray(e.start_position, jnp.float32))(episodes)
    positions = jnp.concatenate([start[:, None], positions], axis=1)
    geodesic = jnp.concatenate([v_geo(scenes, episodes, start)[:, None], geodesic], axis=1)
    trajectory_valid = jnp.concatenate([valid[:, None], acted & valid[:, None]], axis=1)
    metrics = jax.vmap(lambda p, g, m, s, gl, gm: episode_metrics_jax(p, g, m, s, gl, gm,
                                                                      sim_params.success_distance))(
        positions, geodesic, trajectory_valid, sim_state.stopped, episodes.gt_locations, episodes.gt_mask)
    return {"actions": jnp.where(acted, actions, NO_ACTION), "positions": positions, "geodesic": geodesic,
            "steps": jnp.sum(acted, axis=1).astype(jnp.int32), "stopped": sim_state.stopped & valid,
            "metrics": metrics, "policy_stats": policy.stats(state), "prefill_tokens": policy.prefill_tokens(state)}


@functools.lru_cache(maxsize=None)
def _program(sim: Simulator, sim_params, policy: Policy, turns: int):
    """The jitted rollout of one (simulator, settings, policy, turns), shared by every Rollout of this process
    (a resumed or repeated run in the same process does not compile again)."""
    def program(*args):  # a function of its own, so its jit cache counts only this key's executables
        return rollout(*args)

    return jax.jit(program, static_argnums=(0, 1, 2, 3))


class Rollout:
    """One compiled rollout program for a policy on a simulator:
    `Rollout(sim, sim_params, policy, policy_params)(batch) -> list of records`.

    `compiles` counts executables (1 in steady state, whatever the scenes, episodes or a short last batch)."""

    def __init__(self, sim: Simulator, sim_params, policy: Policy, policy_params=None, max_steps: int | None = None):
        if policy.waits:
            raise ValueError("the fixed-scan rollout gives each row one turn per scan step, and a policy with "
                             "window-start lanes makes rows wait (its episodes would end short of their step "
                             "limit): use eval.refill.RefillRollout, or agent.start_lanes=[]")
        self.sim = sim
        self.sim_params = sim_params
        self.policy = policy
        self.policy_params = policy_params
        self.turns = num_turns(sim_params.max_steps if max_steps is None else max_steps, policy.actions_per_turn)
        self._program = _program(sim, sim_params, policy, self.turns)

    @property
    def compiles(self) -> int:
        return self._program._cache_size()

    def run_arrays(self, batch: Batch) -> dict:
        state = self.policy.initial_state(to_device(batch.arrays), batch.seeds, batch.instructions)
        out = self._program(self.sim, self.sim_params, self.policy, self.turns, self.policy_params, state,
                            to_device(batch.scenes), to_device(batch.arrays), jnp.asarray(batch.valid))
        return jax.device_get(out)

    def __call__(self, batch: Batch) -> list:
        return records_from_arrays(batch, self.run_arrays(batch))


def records_from_arrays(batch: Batch, out: dict) -> list:
    """One result record per real row: scene, episode id, metrics, steps, actions (and the path, for videos)."""
    records = []
    for b, episode in enumerate(batch.episodes):
        steps = int(out["steps"][b])
        metrics = {k: python_number(v[b]) for k, v in out["metrics"].items()}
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


def python_number(value):
    value = np.asarray(value)
    return int(value) if np.issubdtype(value.dtype, np.integer) else float(value)

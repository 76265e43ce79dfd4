"""Continuous batching for the jitted rollout: B rows play the episodes of a whole split, a row that finishes
pulls the next episode at once (gymnax-style auto-reset), and the loop runs until every episode is done.

The split's table lives on the device: its scenes [S, ...] (padded to one grid by `SceneStore`), its episodes
[N, ...] (EpisodeArrays, with each episode's distance field), the scene of each episode and what the policy
needs to start one (the agent's window-start ids and seed, the random policy's seed). One call of the compiled
`advance` is a `lax.while_loop` over turns:

    refill   rows without an episode take the next ones of the table (the simulator's reset, the policy's
             per-row reset: `core.reset_rows` for the agent), under a lax.cond, only when some row needs one
    turn     the policy's turn for all rows, then its actions step the simulator (finished/empty rows are masked)
    record   a row whose episode ended (STOP, the step limit, or the turn limit of the fixed-scan path) writes
             its actions, path, metrics (metrics_jax) and pruning counts to an output buffer and is emptied

and it returns as soon as `records_per_call` episodes are recorded (or the split is done). The host writes
those records to the resumable JSONL and calls again with the loop state, which stayed on the device (donated),
rows mid-episode included: a crash loses at most one call's records, never a written line. Every episode's
result equals running it alone (each row's simulator and policy state start from the episode's own reset).

Static shapes: rows B, the turn limit, the output buffer (records_per_call + B: up to B rows can end in the
turn that crosses the target), the table padded up to a multiple of TABLE_MULTIPLE episodes; the real episode
count is traced, so one executable serves a split, its resumption and other splits of the same padded size.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Iterator, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from streamvln_jax.eval import policies
from streamvln_jax.eval.metrics_jax import episode_metrics_jax
from streamvln_jax.eval.policies import NO_ACTION, TurnInputs, episode_seed
from streamvln_jax.eval.rollout import _stack, _where_rows, camera_poses, num_turns, pruning_record, _py
from streamvln_jax.sim import core
from streamvln_jax.sim.geometry import intrinsics_matrix
from streamvln_jax.sim.oracle import init_oracle_state

TABLE_MULTIPLE = 64  # episode tables are padded to a multiple of this (nearby split sizes share an executable)


# ------------------------------------------------------------------------------------------------ policy resets


def policy_table(policy, episodes: Sequence, seeds: np.ndarray):
    """Host pytree [N, ...] of what the policy needs to start each episode in a row (see `reset_policy_rows`)."""
    if isinstance(policy, policies.RandomPolicy):
        return np.asarray(seeds, np.uint32)
    if isinstance(policy, policies.AgentPolicy):
        return agent_start_table(policy.agent, [e.instruction for e in episodes])
    return np.zeros((len(episodes),), np.int32)  # the oracle starts from the episode arrays alone


def agent_start_table(agent, instructions: Sequence[str]) -> tuple:
    """(start_ids [N, 2, P, start_text], start_len [N, 2, P], seed [N]) for `core.reset_rows`, tokenised as
    `StreamingAgent.reset` does (the same cut of long instructions, the same default seed)."""
    from streamvln_jax.agent.core import NUM_PHRASES
    from streamvln_jax.agent.prompts import pad_ids, start_variants

    lay = agent.static.layout
    n = len(instructions)
    start_ids = np.full((n, 2, NUM_PHRASES, lay.start_text), lay.pad, np.int32)
    start_len = np.zeros((n, 2, NUM_PHRASES), np.int32)
    seed = np.zeros((n,), np.uint32)
    cache: dict = {}
    for i, text in enumerate(instructions):
        if text not in cache:
            if not isinstance(text, str) or not text.strip():
                raise ValueError(f"episode {i}: the instruction must be a non-empty string")
            fitted, _ = agent.fit_instruction(text)
            variants = [v for per_memory in start_variants(agent.tokenizer, fitted, lay.style) for v in per_memory]
            ids, lengths = pad_ids(variants, lay.start_text, lay.pad, f"episode {i}: instruction too long")
            cache[text] = (ids.reshape(2, NUM_PHRASES, -1), lengths.reshape(2, NUM_PHRASES),
                           agent._default_seed(fitted))
        start_ids[i], start_len[i], seed[i] = cache[text]
    return start_ids, start_len, seed


def reset_policy_rows(policy, state, rows: jax.Array, entry, episodes: core.EpisodeArrays):
    """The policy state with a new episode started in the rows where rows [B] is True (others untouched);
    entry: the rows' slice of `policy_table`, episodes: their EpisodeArrays [B]."""
    if isinstance(policy, policies.RandomPolicy):
        return jnp.where(rows, entry, state)
    if isinstance(policy, policies.AgentPolicy):
        from streamvln_jax.agent.core import reset_rows

        st = policy.agent.static
        if not policy.needs_depth:
            return reset_rows(st, state, rows, *entry)
        agent_state, counts = state
        counts = {k: jnp.where(rows, 0, v) for k, v in counts.items()}
        return reset_rows(st, agent_state, rows, *entry), counts
    if isinstance(policy, policies.OraclePolicy):
        return _where_rows(rows, jax.vmap(init_oracle_state)(episodes), state)
    raise TypeError(f"{type(policy).__name__}: no per-row reset for episode refill")


# ------------------------------------------------------------------------------------------------ the table


class Table(NamedTuple):
    """A split on the device (see the module docstring); `count` real episodes, the rest padding."""

    scenes: Any  # Scene [S, ...]
    episodes: core.EpisodeArrays  # [N, ...]
    scene_index: jax.Array  # i32 [N]
    policy: Any  # policy_table [N, ...]
    count: jax.Array  # i32 []


def build_table(store, policy, episodes: Sequence, seed: int = 0) -> Table:
    episodes = list(episodes)
    if not episodes:
        raise ValueError("build_table: no episodes")
    scene_ids = sorted({e.scene_id for e in episodes})
    padded = -(-len(episodes) // TABLE_MULTIPLE) * TABLE_MULTIPLE
    rows = episodes + [episodes[0]] * (padded - len(episodes))
    seeds = np.array([episode_seed(seed, e.scene_id, e.episode_id) for e in rows], np.uint32)
    arrays = [store.episode_arrays(e) for e in episodes]
    arrays += [arrays[0]] * (padded - len(episodes))
    return Table(scenes=core.to_device(_stack([store[s] for s in scene_ids])),
                 episodes=core.to_device(_stack(arrays)),
                 scene_index=jnp.asarray([scene_ids.index(e.scene_id) for e in rows], jnp.int32),
                 policy=jax.tree.map(jnp.asarray, policy_table(policy, rows, seeds)),
                 count=jnp.int32(len(episodes)))


# ------------------------------------------------------------------------------------------------ the loop


class Carry(NamedTuple):
    """The loop state, kept on the device between calls."""

    sim: core.State  # [B]
    policy: Any  # the policy state [B]
    episode: jax.Array  # i32 [B] table index of each row's episode, -1: none
    scenes: Any  # Scene [B] of the rows' episodes
    episodes: core.EpisodeArrays  # [B]
    turn: jax.Array  # i32 [B] turns the row's episode has taken
    steps: jax.Array  # i32 [B] actions it has executed
    actions: jax.Array  # i32 [B, T]
    positions: jax.Array  # f32 [B, T + 1, 3]
    geodesic: jax.Array  # f32 [B, T + 1]
    next_episode: jax.Array  # i32 [] the next table index to hand out
    row_turns: jax.Array  # i32 [] row-turns computed (B per loop iteration)
    useful_turns: jax.Array  # i32 [] row-turns that advanced a live episode


def _take(tree, index):
    return jax.tree.map(lambda t: t[index], tree)


def advance(env: core.EnvParams, policy, turns: int, target: int, params, carry: Carry, table: Table):
    """Runs turns until `target` more episodes are recorded or the split is done. Returns (carry, out): out holds
    target + B records (`filled` of them real, in order of completion) with the table index of each."""
    b, t = carry.actions.shape
    size = target + b
    quiet = dataclasses.replace(env, render=False)
    v_reset = jax.vmap(lambda s, e: core.reset(quiet, s, e)[0])
    v_step = jax.vmap(lambda s, e, st, a: core.step(quiet, s, e, st, a)[0])
    v_geo = jax.vmap(core.distance_to_goal)
    v_render = jax.vmap(lambda s, st: core.render(env, s, st.position, st.yaw))
    needs_depth = getattr(policy, "needs_depth", False)
    rb = jnp.arange(b)

    def refill(c: Carry) -> Carry:
        need = c.episode < 0
        new = c.next_episode + jnp.cumsum(need) - 1
        fill = need & (new < table.count)

        def load(c: Carry) -> Carry:
            index = jnp.where(fill, new, 0)
            episodes = _take(table.episodes, index)
            scenes = _take(table.scenes, table.scene_index[index])
            episodes = _where_rows(fill, episodes, c.episodes)
            scenes = _where_rows(fill, scenes, c.scenes)
            sim = _where_rows(fill, v_reset(scenes, episodes), c.sim)
            start = jnp.asarray(episodes.start_position, jnp.float32)
            return c._replace(
                sim=sim, scenes=scenes, episodes=episodes,
                policy=reset_policy_rows(policy, c.policy, fill, _take(table.policy, index), episodes),
                episode=jnp.where(fill, new, c.episode), turn=jnp.where(fill, 0, c.turn),
                steps=jnp.where(fill, 0, c.steps),
                positions=c.positions.at[:, 0].set(jnp.where(fill[:, None], start, c.positions[:, 0])),
                geodesic=c.geodesic.at[:, 0].set(jnp.where(fill, v_geo(scenes, episodes, start), c.geodesic[:, 0])),
                next_episode=c.next_episode + fill.sum().astype(jnp.int32))

        return jax.lax.cond(fill.any(), load, lambda c: c, c)

    def observe(c: Carry, inputs):
        if needs_depth:  # one render gives both
            rgb, depth = v_render(c.scenes, c.sim)
            return inputs._replace(rgb=rgb, depth=depth[..., 0].astype(jnp.float32), pose=camera_poses(env, c.sim),
                                   intrinsics=jnp.broadcast_to(intrinsics_matrix(env), (b, 4, 4)))
        return inputs._replace(rgb=v_render(c.scenes, c.sim)[0]) if policy.needs_rgb else inputs

    def sub_step(c: Carry, action):
        acted = (action >= 0) & ~c.sim.done
        sim = _where_rows(acted, v_step(c.scenes, c.episodes, c.sim, jnp.maximum(action, 0)), c.sim)
        at = jnp.where(acted, c.steps, t + 1)  # out of range: dropped
        return c._replace(
            sim=sim, steps=c.steps + acted,
            actions=c.actions.at[rb, at].set(action, mode="drop"),
            positions=c.positions.at[rb, at + 1].set(sim.position, mode="drop"),
            geodesic=c.geodesic.at[rb, at + 1].set(v_geo(c.scenes, c.episodes, sim.position), mode="drop")), None

    def record(c: Carry, out: dict, finished):
        slot = jnp.where(finished, out["filled"] + jnp.cumsum(finished) - 1, size)  # size: dropped

        def write(out):
            valid = jnp.arange(t + 1)[None, :] <= c.steps[:, None]
            metrics = jax.vmap(lambda p, g, m, s, gl, gm: episode_metrics_jax(p, g, m, s, gl, gm,
                                                                              env.success_distance))(
                c.positions, c.geodesic, valid, c.sim.stopped, c.episodes.gt_locations, c.episodes.gt_mask)
            actions = jnp.where(jnp.arange(t)[None, :] < c.steps[:, None], c.actions, NO_ACTION)
            rows = {"episode": c.episode, "actions": actions, "positions": c.positions, "geodesic": c.geodesic,
                    "steps": c.steps, "stopped": c.sim.stopped, "metrics": metrics,
                    "policy_stats": policy.stats(c.policy) if hasattr(policy, "stats") else {}}
            new = jax.tree.map(lambda o, r: o.at[slot].set(r, mode="drop"), {k: out[k] for k in rows}, rows)
            return {**new, "filled": out["filled"] + finished.sum().astype(jnp.int32)}

        return jax.lax.cond(finished.any(), write, lambda o: o, out)

    def body(loop):
        c, out = loop
        c = refill(c)
        live = (c.episode >= 0) & ~c.sim.done
        inputs = observe(c, TurnInputs(None, c.sim, c.scenes, c.episodes, c.turn))
        state, chunk = policy.turn(params, c.policy, inputs)
        c, _ = jax.lax.scan(sub_step, c._replace(policy=state), jnp.asarray(chunk, jnp.int32).T)
        took = live & (jnp.asarray(chunk) >= 0).any(axis=1)  # rows that wait (no action yet) take no turn
        c = c._replace(turn=c.turn + took, row_turns=c.row_turns + b,
                       useful_turns=c.useful_turns + took.sum().astype(jnp.int32))
        finished = (c.episode >= 0) & (c.sim.done | (c.turn >= turns))
        out = record(c, out, finished)
        c = c._replace(episode=jnp.where(finished, -1, c.episode), sim=c.sim._replace(done=c.sim.done | finished))
        return c, out

    def more(loop):
        c, out = loop
        return (out["filled"] < target) & ((c.episode >= 0).any() | (c.next_episode < table.count))

    out = empty_output(policy, carry, size)
    return jax.lax.while_loop(more, body, (carry, out))


def empty_output(policy, carry: Carry, size: int) -> dict:
    b, t = carry.actions.shape
    zeros = lambda x: jnp.zeros((size,) + x.shape[1:], x.dtype)  # noqa: E731
    metrics = jax.eval_shape(lambda: episode_metrics_jax(carry.positions[0], carry.geodesic[0],
                                                         jnp.ones((t + 1,), bool), carry.sim.stopped[0],
                                                         carry.episodes.gt_locations[0], carry.episodes.gt_mask[0]))
    stats = policy.stats(carry.policy) if hasattr(policy, "stats") else {}
    return {"episode": jnp.full((size,), -1, jnp.int32), "actions": zeros(carry.actions),
            "positions": zeros(carry.positions), "geodesic": zeros(carry.geodesic), "steps": zeros(carry.steps),
            "stopped": zeros(carry.sim.stopped), "metrics": {k: jnp.zeros((size,), v.dtype) for k, v in metrics.items()},
            "policy_stats": {k: zeros(v) for k, v in stats.items()}, "filled": jnp.int32(0)}


@functools.lru_cache(maxsize=None)
def _program(env, policy, turns: int, target: int):
    """The jitted `advance` of one (env, policy, turns, target), shared by every RefillRollout of the process."""
    def program(params, carry, table):  # its own function, so its jit cache counts only this key
        return advance(env, policy, turns, target, params, carry, table)

    return jax.jit(program, donate_argnums=1)


class RefillRollout:
    """`RefillRollout(env, policy, params, batch_size=B)`: plays a list of episodes on B rows with refill.

    `chunks(store, episodes)` yields lists of records (the keys of `rollout.records_from_arrays`), at most
    `records_per_call + B` per list, as the episodes finish; `__call__` returns all of them in table order.
    After a run, `utilisation` holds the row-turns computed and the useful ones."""

    def __init__(self, env: core.EnvParams, policy, policy_params=None, max_steps: int | None = None,
                 batch_size: int = 8, records_per_call: int | None = None):
        self.env = env
        self.policy = policy
        self.policy_params = policy_params
        self.batch_size = batch_size
        self.turns = num_turns(env.max_steps if max_steps is None else max_steps, policy.chunk)
        self.records_per_call = records_per_call or 4 * batch_size
        self._program = _program(env, policy, self.turns, self.records_per_call)
        self.utilisation: dict = {}

    @property
    def compiles(self) -> int:
        return self._program._cache_size()

    def initial_carry(self, table: Table, first) -> Carry:
        """Every row empty (done, no episode); its arrays are those of the table's first episode."""
        b, t = self.batch_size, self.turns * self.policy.chunk
        episodes = jax.tree.map(lambda x: jnp.broadcast_to(x[0], (b,) + x.shape[1:]), table.episodes)
        scenes = jax.tree.map(lambda x: jnp.broadcast_to(x[table.scene_index[0]], (b,) + x.shape[1:]), table.scenes)
        quiet = dataclasses.replace(self.env, render=False)
        sim = jax.vmap(lambda s, e: core.reset(quiet, s, e)[0])(scenes, episodes)
        seeds = np.zeros((b,), np.uint32)
        state = self.policy.initial_state(episodes, seeds, [first.instruction] * b)
        zeros = jnp.int32(0)
        carry = Carry(sim=sim._replace(done=jnp.ones((b,), bool)), policy=state,
                     episode=jnp.full((b,), -1, jnp.int32), scenes=scenes, episodes=episodes,
                     turn=jnp.zeros((b,), jnp.int32), steps=jnp.zeros((b,), jnp.int32),
                     actions=jnp.full((b, t), NO_ACTION, jnp.int32), positions=jnp.zeros((b, t + 1, 3), jnp.float32),
                     geodesic=jnp.zeros((b, t + 1), jnp.float32), next_episode=zeros, row_turns=zeros,
                     useful_turns=zeros)
        return jax.tree.map(lambda x: jnp.array(x, copy=True), carry)  # distinct buffers: the carry is donated

    def chunks(self, store, episodes: Sequence, seed: int = 0) -> Iterator[list]:
        episodes = list(episodes)
        table = build_table(store, self.policy, episodes, seed)
        carry = self.initial_carry(table, episodes[0])
        done = 0
        while done < len(episodes):
            carry, out = self._program(self.policy_params, carry, table)
            out = jax.device_get(out)
            filled = int(out["filled"])
            if filled == 0:
                raise RuntimeError("refill rollout: a call finished no episode")
            done += filled
            self.utilisation = {"row_turns": int(carry.row_turns), "useful_turns": int(carry.useful_turns)}
            yield records_from_output(episodes, out, filled)

    def __call__(self, store, episodes: Sequence, seed: int = 0) -> list:
        """All records, in the order of `episodes`."""
        order = {(e.scene_id, e.episode_id): i for i, e in enumerate(episodes)}
        records = [r for chunk in self.chunks(store, episodes, seed) for r in chunk]
        return sorted(records, key=lambda r: order[(r["scene_id"], r["episode_id"])])


def records_from_output(episodes: Sequence, out: dict, filled: int) -> list:
    """One record per filled output entry, as `rollout.records_from_arrays` writes them."""
    records = []
    for k in range(filled):
        episode = episodes[int(out["episode"][k])]
        steps = int(out["steps"][k])
        record = {
            "scene_id": episode.scene_id, "episode_id": episode.episode_id, "trajectory_id": episode.trajectory_id,
            "metrics": {name: _py(v[k]) for name, v in out["metrics"].items()}, "steps": steps,
            "actions": [int(a) for a in out["actions"][k, :steps]],
            "positions": np.asarray(out["positions"][k, : steps + 1])
        }
        if out.get("policy_stats"):
            record["pruning"] = pruning_record({name: int(v[k]) for name, v in out["policy_stats"].items()})
        records.append(record)
    return records

"""Continuous batching for the jitted rollout: B rows play the episodes of a whole split, a row that finishes
pulls the next episode at once (gymnax-style auto-reset), and the loop runs until every episode is done.

The split's table lives on the device: its scenes [S, ...] (padded to one grid by `SceneStore`), its episodes
[N, ...] (EpisodeArrays, with each episode's distance field), the scene of each episode and what the policy
needs to start one (the agent's window-start ids and seed, the random policy's seed). One call of the compiled
`advance` is a `lax.while_loop` over turns:

    refill   rows without an episode take the next ones of the table (the simulator's reset, the policy's
             per-row reset: `agent.state.reset_rows` for the agent), under a lax.cond, only when some row needs one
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
from streamvln_jax.eval.rollout import (_py, _stack, _where_rows, camera_poses, num_turns, prefill_tokens,
                                        pruning_record)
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
    """(start_ids [N, 2, P, start_text], start_len [N, 2, P], seed [N]) for `agent.state.reset_rows`, tokenised as
    `StreamingAgent.reset` does (the same cut of long instructions, the same default seed)."""
    from streamvln_jax.agent.prompts import NUM_PHRASES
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
        from streamvln_jax.agent.state import reset_rows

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


def build_table(store, policy, episodes: Sequence, seed: int = 0, size: int | None = None) -> Table:
    """The table of `episodes`, padded to a multiple of TABLE_MULTIPLE that holds max(len(episodes), size)."""
    episodes = list(episodes)
    if not episodes:
        raise ValueError("build_table: no episodes")
    scene_ids = sorted({e.scene_id for e in episodes})
    padded = -(-max(len(episodes), size or 0) // TABLE_MULTIPLE) * TABLE_MULTIPLE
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
    """The per-row loop state, kept on the device between calls (the rows' scene and episode arrays, large, are
    separate inputs: see `advance`)."""

    sim: core.State  # [B]
    policy: Any  # the policy state [B]
    episode: jax.Array  # i32 [B] table index of each row's episode, -1: none
    turn: jax.Array  # i32 [B] turns the row's episode has taken
    steps: jax.Array  # i32 [B] actions it has executed
    actions: jax.Array  # i32 [B, T]
    positions: jax.Array  # f32 [B, T + 1, 3]
    geodesic: jax.Array  # f32 [B, T + 1]
    next_episode: jax.Array  # i32 [] the next table index to hand out
    row_turns: jax.Array  # i32 [] row-turns computed (B per loop iteration)
    useful_turns: jax.Array  # i32 [] row-turns that advanced a live episode
    waited_turns: jax.Array  # i32 [] row-turns of live rows that waited (window-start lanes full)
    drained: jax.Array  # bool [] every episode of the table has been handed out: the run's tail
    tail_row_turns: jax.Array  # i32 [] row_turns / useful_turns of the tail alone
    tail_useful_turns: jax.Array


def _take(tree, index):
    return jax.tree.map(lambda t: t[index], tree)


def load(env: core.EnvParams, policy, carry: Carry, scenes, episodes, table: Table):
    """Rows without an episode take the next ones of the table: their scene and episode arrays (written in place,
    the inputs are donated), the simulator's reset and the policy's per-row reset. Returns (carry, scenes,
    episodes); rows left without an episode (the table is used up) stay done."""
    quiet = dataclasses.replace(env, render=False)
    need = carry.episode < 0
    new = carry.next_episode + jnp.cumsum(need) - 1
    fill = need & (new < table.count)
    index = jnp.where(fill, new, 0)
    order = jnp.argsort(~fill, stable=True)  # the rows to load first

    def load_row(k, arrays):
        # one row's arrays (grids: large) written in place, so a call costs the rows it loads, not B
        row = order[k]
        put = lambda rows, tab, i: jax.tree.map(  # noqa: E731
            lambda r, x: jax.lax.dynamic_update_index_in_dim(r, jax.lax.dynamic_index_in_dim(x, i, 0, False), row, 0),
            rows, tab)
        scenes, episodes = arrays
        return put(scenes, table.scenes, table.scene_index[new[row]]), put(episodes, table.episodes, new[row])

    scenes, episodes = jax.lax.fori_loop(0, fill.sum(), load_row, (scenes, episodes))
    sim = _where_rows(fill, jax.vmap(lambda s, e: core.reset(quiet, s, e)[0])(scenes, episodes), carry.sim)
    start = jnp.asarray(episodes.start_position, jnp.float32)
    geodesic = jax.vmap(core.distance_to_goal)(scenes, episodes, start)
    c = carry
    carry = c._replace(
        sim=sim, policy=reset_policy_rows(policy, c.policy, fill, _take(table.policy, index), episodes),
        episode=jnp.where(fill, new, c.episode), turn=jnp.where(fill, 0, c.turn), steps=jnp.where(fill, 0, c.steps),
        positions=c.positions.at[:, 0].set(jnp.where(fill[:, None], start, c.positions[:, 0])),
        geodesic=c.geodesic.at[:, 0].set(jnp.where(fill, geodesic, c.geodesic[:, 0])),
        next_episode=c.next_episode + fill.sum().astype(jnp.int32))
    return carry._replace(drained=carry.next_episode >= table.count), scenes, episodes


def advance(env: core.EnvParams, policy, turns: int, params, carry: Carry, scenes, episodes):
    """Runs turns (`lax.while_loop`) until some row's episode ends (or no row has one). Returns (carry, out): out
    holds B entries, the first `filled` of them the ended episodes (table index, actions, path, steps, stopped,
    policy stats); their rows are emptied for `load`. The rows' scenes and episodes are fixed inputs of the call,
    not loop state: carried through a while loop, XLA re-touched those large arrays at every turn."""
    b, t = carry.actions.shape
    quiet = dataclasses.replace(env, render=False)
    v_step = jax.vmap(lambda s, e, st, a: core.step(quiet, s, e, st, a)[0])
    v_geo = jax.vmap(core.distance_to_goal)
    v_render = jax.vmap(lambda s, st: core.render(env, s, st.position, st.yaw))
    needs_depth = getattr(policy, "needs_depth", False)
    rb = jnp.arange(b)

    def observe(sim, inputs):
        if needs_depth:  # one render gives both
            rgb, depth = v_render(scenes, sim)
            return inputs._replace(rgb=rgb, depth=depth[..., 0].astype(jnp.float32), pose=camera_poses(env, sim),
                                   intrinsics=jnp.broadcast_to(intrinsics_matrix(env), (b, 4, 4)))
        return inputs._replace(rgb=v_render(scenes, sim)[0]) if policy.needs_rgb else inputs

    def sub_step(small, action):
        sim, steps, actions, positions, geodesic = small
        acted = (action >= 0) & ~sim.done
        sim = _where_rows(acted, v_step(scenes, episodes, sim, jnp.maximum(action, 0)), sim)
        at = jnp.where(acted, steps, t + 1)  # out of range: dropped
        return (sim, steps + acted, actions.at[rb, at].set(action, mode="drop"),
                positions.at[rb, at + 1].set(sim.position, mode="drop"),
                geodesic.at[rb, at + 1].set(v_geo(scenes, episodes, sim.position), mode="drop")), None

    def body(loop):
        c, _ = loop
        live = (c.episode >= 0) & ~c.sim.done
        state, chunk = policy.turn(params, c.policy, observe(c.sim, TurnInputs(None, c.sim, scenes, episodes, c.turn)))
        small = (c.sim, c.steps, c.actions, c.positions, c.geodesic)
        (sim, steps, actions, positions, geodesic), _ = jax.lax.scan(sub_step, small, jnp.asarray(chunk, jnp.int32).T)
        took = live & (jnp.asarray(chunk) >= 0).any(axis=1)  # rows that wait (no action yet) take no turn
        useful = took.sum().astype(jnp.int32)
        c = c._replace(policy=state, sim=sim, steps=steps, actions=actions, positions=positions, geodesic=geodesic,
                       turn=c.turn + took, row_turns=c.row_turns + b, useful_turns=c.useful_turns + useful,
                       waited_turns=c.waited_turns + (live & ~took).sum().astype(jnp.int32),
                       tail_row_turns=c.tail_row_turns + jnp.where(c.drained, b, 0),
                       tail_useful_turns=c.tail_useful_turns + jnp.where(c.drained, useful, 0))
        return c, (c.episode >= 0) & (c.sim.done | (c.turn >= turns))

    def more(loop):
        c, finished = loop
        return ~finished.any() & ((c.episode >= 0) & ~c.sim.done).any()

    carry, finished = jax.lax.while_loop(more, body, (carry, jnp.zeros((b,), bool)))
    order = jnp.argsort(~finished, stable=True)  # the ended rows first
    out = {"episode": jnp.where(finished, carry.episode, -1)[order], "steps": carry.steps[order],
           "actions": jnp.where(jnp.arange(t)[None, :] < carry.steps[:, None], carry.actions, NO_ACTION)[order],
           "positions": carry.positions[order], "geodesic": carry.geodesic[order],
           "stopped": carry.sim.stopped[order], "filled": finished.sum().astype(jnp.int32),
           "policy_stats": jax.tree.map(lambda x: x[order],
                                        policy.stats(carry.policy) if hasattr(policy, "stats") else {})}
    carry = carry._replace(episode=jnp.where(finished, -1, carry.episode),
                           sim=carry.sim._replace(done=carry.sim.done | finished))
    return carry, out


def chunk_metrics(env: core.EnvParams, out: dict, table: Table) -> dict:
    """episode_metrics_jax of a chunk of recorded episodes (positions [K, T+1, 3] ...), once per chunk."""
    t = out["actions"].shape[1]
    index = jnp.maximum(out["episode"], 0)
    valid = jnp.arange(t + 1)[None, :] <= out["steps"][:, None]
    return jax.vmap(lambda p, g, m, s, gl, gm: episode_metrics_jax(p, g, m, s, gl, gm, env.success_distance))(
        out["positions"], out["geodesic"], valid, out["stopped"], table.episodes.gt_locations[index],
        table.episodes.gt_mask[index])


@functools.lru_cache(maxsize=None)
def _programs(env, policy, turns: int):
    """The jitted load / advance / chunk_metrics of one (env, policy, turns), shared by the process."""
    def advance_program(params, carry, scenes, episodes):  # own functions: their jit caches count this key only
        return advance(env, policy, turns, params, carry, scenes, episodes)

    def load_program(carry, scenes, episodes, table):
        return load(env, policy, carry, scenes, episodes, table)

    def metrics_program(out, table):
        return chunk_metrics(env, out, table)

    return (jax.jit(load_program, donate_argnums=(0, 1, 2)), jax.jit(advance_program, donate_argnums=1),
            jax.jit(metrics_program))


UTILISATION_COUNTS = ("row_turns", "useful_turns", "waited_turns", "tail_row_turns", "tail_useful_turns")


class RefillRollout:
    """`RefillRollout(env, policy, params, batch_size=B)`: plays a list of episodes on B rows with refill.

    `chunks(store, episodes)` yields lists of `records_per_call` records (the keys of
    `rollout.records_from_arrays`; the last list shorter) as the episodes finish; `__call__` returns all of them
    in the order of the list. After a run, `utilisation` holds the counts of UTILISATION_COUNTS (row-turns
    computed, useful, waited; those of the tail after the last episode was handed out) and the prefill tokens
    the agent computed and needed (`rollout.prefill_tokens`)."""

    def __init__(self, env: core.EnvParams, policy, policy_params=None, max_steps: int | None = None,
                 batch_size: int = 8, records_per_call: int | None = None):
        self.env = env
        self.policy = policy
        self.policy_params = policy_params
        self.batch_size = batch_size
        self.turns = num_turns(env.max_steps if max_steps is None else max_steps, policy.chunk)
        self.records_per_call = records_per_call or 4 * batch_size
        self._load, self._program, self._metrics = _programs(env, policy, self.turns)
        self.utilisation: dict = {}

    @property
    def compiles(self) -> int:
        """Executables of the turn loop (1 in steady state)."""
        return self._program._cache_size()

    def initial_carry(self, table: Table, first):
        """(carry, scenes, episodes): every row empty (done, no episode), its arrays the table's first episode's."""
        b, t = self.batch_size, self.turns * self.policy.chunk
        episodes = jax.tree.map(lambda x: jnp.broadcast_to(x[0], (b,) + x.shape[1:]), table.episodes)
        scenes = jax.tree.map(lambda x: jnp.broadcast_to(x[table.scene_index[0]], (b,) + x.shape[1:]), table.scenes)
        quiet = dataclasses.replace(self.env, render=False)
        sim = jax.vmap(lambda s, e: core.reset(quiet, s, e)[0])(scenes, episodes)
        state = self.policy.initial_state(episodes, np.zeros((b,), np.uint32), [first.instruction] * b)
        zeros = jnp.int32(0)
        carry = Carry(sim=sim._replace(done=jnp.ones((b,), bool)), policy=state,
                      episode=jnp.full((b,), -1, jnp.int32), turn=jnp.zeros((b,), jnp.int32),
                      steps=jnp.zeros((b,), jnp.int32), actions=jnp.full((b, t), NO_ACTION, jnp.int32),
                      positions=jnp.zeros((b, t + 1, 3), jnp.float32), geodesic=jnp.zeros((b, t + 1), jnp.float32),
                      next_episode=zeros, row_turns=zeros, useful_turns=zeros, waited_turns=zeros,
                      drained=jnp.zeros((), bool), tail_row_turns=zeros, tail_useful_turns=zeros)
        # distinct buffers: they are donated
        return jax.tree.map(lambda x: jnp.array(x, copy=True), (carry, scenes, episodes))

    def chunks(self, store, episodes: Sequence, seed: int = 0, table_size: int | None = None) -> Iterator[list]:
        """table_size: pad the table as for that many episodes (a warm-up run that compiles a longer run's
        programs)."""
        episodes = list(episodes)
        table = build_table(store, self.policy, episodes, seed, table_size)
        carry, scenes, episodes_b = self.initial_carry(table, episodes[0])
        pending: list = []  # ended episodes not yet handed over (host arrays, one dict per episode)
        done = 0
        while done < len(episodes):
            carry, scenes, episodes_b = self._load(carry, scenes, episodes_b, table)
            carry, out = self._program(self.policy_params, carry, scenes, episodes_b)
            out = jax.device_get(out)
            filled = int(out["filled"])
            if filled == 0:
                raise RuntimeError("refill rollout: a call ended no episode")
            done += filled
            pending += [jax.tree.map(lambda x: x[k], {k2: v for k2, v in out.items() if k2 != "filled"})
                        for k in range(filled)]
            if len(pending) >= self.records_per_call or done == len(episodes):
                computed, needed = (int(x) for x in prefill_tokens(carry.policy))
                self.utilisation = {"prefill_computed": computed, "prefill_needed": needed,
                                    **{k: int(getattr(carry, k)) for k in UTILISATION_COUNTS}}
                while pending:
                    part, pending = pending[: self.records_per_call], pending[self.records_per_call:]
                    yield self._records(episodes, part, table)

    def _records(self, episodes: Sequence, part: list, table: Table) -> list:
        """Records of `part` (ended episodes), metrics computed on the device over a fixed-size chunk."""
        size = self.records_per_call
        stacked = jax.tree.map(lambda *xs: np.stack(xs + (xs[0],) * (size - len(xs))), *part)
        out = dict(stacked, metrics=jax.device_get(self._metrics(stacked, table)))
        return records_from_output(episodes, out, len(part))

    def __call__(self, store, episodes: Sequence, seed: int = 0, table_size: int | None = None) -> list:
        """All records, in the order of `episodes`."""
        order = {(e.scene_id, e.episode_id): i for i, e in enumerate(episodes)}
        records = [r for chunk in self.chunks(store, episodes, seed, table_size) for r in chunk]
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

"""Continuous batching for the jitted rollout: B rows play the episodes of a whole split, a row that finishes
pulls the next episode at once (gymnax-style auto-reset), and the loop runs until every episode is done.

The split's table lives on the device: its scenes [S, ...] (of one shape, `Simulator.scene_store`), its episodes
[N, ...] (the simulator's episode arrays), the scene of each episode and what the policy needs to start one
(`Policy.episode_starts`: the agent's window-start ids and seed, the random policy's seed). One call of the
compiled `advance` is a `lax.while_loop` over turns:

    refill   rows without an episode take the next ones of the table (the simulator's reset, the policy's
             per-row reset `Policy.reset_rows`), under a lax.cond, only when some row needs one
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

import functools
from typing import Any, Iterator, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from streamvln_jax.eval.metrics_jax import episode_metrics_jax
from streamvln_jax.eval.policies import NO_ACTION, episode_seed, where_rows
from streamvln_jax.eval.rollout import (num_turns, observer, pruning_record, python_number, stack_trees,
                                        to_device)
from streamvln_jax.protocols import Policy, SceneSource, Simulator, TurnInputs

TABLE_MULTIPLE = 64  # episode tables are padded to a multiple of this (nearby split sizes share an executable)


# ------------------------------------------------------------------------------------------------ the table


class Table(NamedTuple):
    """A split on the device (see the module docstring); `count` real episodes, the rest padding."""

    scenes: Any  # the scenes [S, ...]
    episodes: Any  # the episode arrays [N, ...]
    scene_index: jax.Array  # i32 [N]
    policy: Any  # Policy.episode_starts [N, ...]
    count: jax.Array  # i32 []


def build_table(store: SceneSource, policy: Policy, episodes: Sequence, seed: int = 0,
                size: int | None = None) -> Table:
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
    return Table(scenes=to_device(stack_trees([store[s] for s in scene_ids])),
                 episodes=to_device(stack_trees(arrays)),
                 scene_index=jnp.asarray([scene_ids.index(e.scene_id) for e in rows], jnp.int32),
                 policy=to_device(policy.episode_starts(rows, seeds)),
                 count=jnp.int32(len(episodes)))


# ------------------------------------------------------------------------------------------------ the loop


class Carry(NamedTuple):
    """The per-row loop state, kept on the device between calls (the rows' scene and episode arrays, large, are
    separate inputs: see `advance`)."""

    sim: Any  # the simulator's states [B]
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


def load(sim: Simulator, sim_params, policy: Policy, carry: Carry, scenes, episodes, table: Table):
    """Rows without an episode take the next ones of the table: their scene and episode arrays (written in place,
    the inputs are donated), the simulator's reset and the policy's per-row reset. Returns (carry, scenes,
    episodes); rows left without an episode (the table is used up) stay done."""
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
    states = where_rows(fill, jax.vmap(lambda s, e: sim.reset(sim_params, s, e))(scenes, episodes), carry.sim)
    start = jnp.asarray(episodes.start_position, jnp.float32)
    geodesic = jax.vmap(sim.distance_to_goal)(scenes, episodes, start)
    c = carry
    starts = jax.tree.map(lambda t: t[index], table.policy)
    carry = c._replace(
        sim=states, policy=policy.reset_rows(c.policy, fill, starts, episodes),
        episode=jnp.where(fill, new, c.episode), turn=jnp.where(fill, 0, c.turn), steps=jnp.where(fill, 0, c.steps),
        positions=c.positions.at[:, 0].set(jnp.where(fill[:, None], start, c.positions[:, 0])),
        geodesic=c.geodesic.at[:, 0].set(jnp.where(fill, geodesic, c.geodesic[:, 0])),
        next_episode=c.next_episode + fill.sum().astype(jnp.int32))
    return carry._replace(drained=carry.next_episode >= table.count), scenes, episodes


def advance(sim: Simulator, sim_params, policy: Policy, turns: int, policy_params, carry: Carry, scenes, episodes):
    """Runs turns (`lax.while_loop`) until some row's episode ends (or no row has one). Returns (carry, out): out
    holds B entries, the first `filled` of them the ended episodes (table index, actions, path, steps, stopped,
    policy stats); their rows are emptied for `load`. The rows' scenes and episodes are fixed inputs of the call,
    not loop state: carried through a while loop, XLA re-touched those large arrays at every turn."""
    b, t = carry.actions.shape
    v_step = jax.vmap(lambda s, e, st, a: sim.step(sim_params, s, e, st, a))
    v_geo = jax.vmap(sim.distance_to_goal)
    observe = observer(sim, sim_params, policy, scenes)
    rb = jnp.arange(b)

    def sub_step(small, action):
        states, steps, actions, positions, geodesic = small
        acted = (action >= 0) & ~states.done
        states = where_rows(acted, v_step(scenes, episodes, states, jnp.maximum(action, 0)), states)
        at = jnp.where(acted, steps, t + 1)  # out of range: dropped
        return (states, steps + acted, actions.at[rb, at].set(action, mode="drop"),
                positions.at[rb, at + 1].set(states.position, mode="drop"),
                geodesic.at[rb, at + 1].set(v_geo(scenes, episodes, states.position), mode="drop")), None

    def body(loop):
        c, _ = loop
        live = (c.episode >= 0) & ~c.sim.done
        inputs = observe(c.sim, TurnInputs(None, c.sim, scenes, episodes, c.turn))
        state, turn_actions = policy.turn(policy_params, c.policy, inputs)
        small = (c.sim, c.steps, c.actions, c.positions, c.geodesic)
        (states, steps, actions, positions, geodesic), _ = jax.lax.scan(sub_step, small,
                                                                        jnp.asarray(turn_actions, jnp.int32).T)
        took = live & (jnp.asarray(turn_actions) >= 0).any(axis=1)  # rows that wait (no action yet) take no turn
        useful = took.sum().astype(jnp.int32)
        c = c._replace(policy=state, sim=states, steps=steps, actions=actions, positions=positions, geodesic=geodesic,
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
           "policy_stats": jax.tree.map(lambda x: x[order], policy.stats(carry.policy))}
    carry = carry._replace(episode=jnp.where(finished, -1, carry.episode),
                           sim=carry.sim._replace(done=carry.sim.done | finished))
    return carry, out


def batch_metrics(sim_params, out: dict, table: Table) -> dict:
    """episode_metrics_jax of a batch of recorded episodes (positions [K, T+1, 3] ...), once per batch."""
    t = out["actions"].shape[1]
    index = jnp.maximum(out["episode"], 0)
    valid = jnp.arange(t + 1)[None, :] <= out["steps"][:, None]
    return jax.vmap(lambda p, g, m, s, gl, gm: episode_metrics_jax(p, g, m, s, gl, gm,
                                                                                 sim_params.success_distance))(
        out["positions"], out["geodesic"], valid, out["stopped"], table.episodes.gt_locations[index],
        table.episodes.gt_mask[index])


@functools.lru_cache(maxsize=None)
def _programs(sim: Simulator, sim_params, policy: Policy, turns: int):
    """The jitted load / advance / batch_metrics of one (simulator, settings, policy, turns), shared by the
    process."""
    def advance_program(policy_params, carry, scenes, episodes):  # own functions: their jit caches count this key
        return advance(sim, sim_params, policy, turns, policy_params, carry, scenes, episodes)

    def load_program(carry, scenes, episodes, table):
        return load(sim, sim_params, policy, carry, scenes, episodes, table)

    def metrics_program(out, table):
        return batch_metrics(sim_params, out, table)

    return (jax.jit(load_program, donate_argnums=(0, 1, 2)), jax.jit(advance_program, donate_argnums=1),
            jax.jit(metrics_program))


UTILISATION_COUNTS = ("row_turns", "useful_turns", "waited_turns", "tail_row_turns", "tail_useful_turns")


class RefillRollout:
    """`RefillRollout(sim, sim_params, policy, policy_params, batch_size=B)`: plays a list of episodes on B rows
    with refill.

    `record_batches(store, episodes)` yields lists of `records_per_call` records (the keys of
    `rollout.records_from_arrays`; the last list shorter) as the episodes finish; `__call__` returns all of them
    in the order of the list. After a run, `utilisation` holds the counts of UTILISATION_COUNTS (row-turns
    computed, useful, waited; those of the tail after the last episode was handed out) and the prefill tokens
    the policy's model computed and needed (`Policy.prefill_tokens`)."""

    def __init__(self, sim: Simulator, sim_params, policy: Policy, policy_params=None, max_steps: int | None = None,
                 batch_size: int = 8, records_per_call: int | None = None):
        self.sim = sim
        self.sim_params = sim_params
        self.policy = policy
        self.policy_params = policy_params
        self.batch_size = batch_size
        self.turns = num_turns(sim_params.max_steps if max_steps is None else max_steps, policy.actions_per_turn)
        self.records_per_call = records_per_call or 4 * batch_size
        self._load, self._program, self._metrics = _programs(sim, sim_params, policy, self.turns)
        self.utilisation: dict = {}

    @property
    def compiles(self) -> int:
        """Executables of the turn loop (1 in steady state)."""
        return self._program._cache_size()

    def initial_carry(self, table: Table, first):
        """(carry, scenes, episodes): every row empty (done, no episode), its arrays the table's first episode's."""
        b, t = self.batch_size, self.turns * self.policy.actions_per_turn
        episodes = jax.tree.map(lambda x: jnp.broadcast_to(x[0], (b,) + x.shape[1:]), table.episodes)
        scenes = jax.tree.map(lambda x: jnp.broadcast_to(x[table.scene_index[0]], (b,) + x.shape[1:]), table.scenes)
        states = jax.vmap(lambda s, e: self.sim.reset(self.sim_params, s, e))(scenes, episodes)
        state = self.policy.initial_state(episodes, np.zeros((b,), np.uint32), [first.instruction] * b)
        zeros = jnp.int32(0)
        carry = Carry(sim=states._replace(done=jnp.ones((b,), bool)), policy=state,
                      episode=jnp.full((b,), -1, jnp.int32), turn=jnp.zeros((b,), jnp.int32),
                      steps=jnp.zeros((b,), jnp.int32), actions=jnp.full((b, t), NO_ACTION, jnp.int32),
                      positions=jnp.zeros((b, t + 1, 3), jnp.float32), geodesic=jnp.zeros((b, t + 1), jnp.float32),
                      next_episode=zeros, row_turns=zeros, useful_turns=zeros, waited_turns=zeros,
                      drained=jnp.zeros((), bool), tail_row_turns=zeros, tail_useful_turns=zeros)
        # distinct buffers: they are donated
        return jax.tree.map(lambda x: jnp.array(x, copy=True), (carry, scenes, episodes))

    def record_batches(self, store, episodes: Sequence, seed: int = 0, table_size: int | None = None) -> Iterator[list]:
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
                tokens = self.policy.prefill_tokens(carry.policy)
                self.utilisation = {"prefill_computed": int(tokens.computed), "prefill_needed": int(tokens.needed),
                                    **{k: int(getattr(carry, k)) for k in UTILISATION_COUNTS}}
                while pending:
                    part, pending = pending[: self.records_per_call], pending[self.records_per_call:]
                    yield self._records(episodes, part, table)

    def _records(self, episodes: Sequence, part: list, table: Table) -> list:
        """Records of `part` (ended episodes), metrics computed on the device over a fixed-size batch."""
        size = self.records_per_call
        stacked = jax.tree.map(lambda *xs: np.stack(xs + (xs[0],) * (size - len(xs))), *part)
        out = dict(stacked, metrics=jax.device_get(self._metrics(stacked, table)))
        return records_from_output(episodes, out, len(part))

    def __call__(self, store, episodes: Sequence, seed: int = 0, table_size: int | None = None) -> list:
        """All records, in the order of `episodes`."""
        order = {(e.scene_id, e.episode_id): i for i, e in enumerate(episodes)}
        records = [r for batch in self.record_batches(store, episodes, seed, table_size) for r in batch]
        return sorted(records, key=lambda r: order[(r["scene_id"], r["episode_id"])])


def records_from_output(episodes: Sequence, out: dict, filled: int) -> list:
    """One record per filled output entry, as `rollout.records_from_arrays` writes them."""
    records = []
    for k in range(filled):
        episode = episodes[int(out["episode"][k])]
        steps = int(out["steps"][k])
        record = {
            "scene_id": episode.scene_id, "episode_id": episode.episode_id, "trajectory_id": episode.trajectory_id,
            "metrics": {name: python_number(v[k]) for name, v in out["metrics"].items()}, "steps": steps,
            "actions": [int(a) for a in out["actions"][k, :steps]],
            "positions": np.asarray(out["positions"][k, : steps + 1])
        }
        if out.get("policy_stats"):
            record["pruning"] = pruning_record({name: int(v[k]) for name, v in out["policy_stats"].items()})
        records.append(record)
    return records

"""Window-start lanes: a turn prefills at most P window starts, in a small cache, instead of the whole batch.

Without lanes a turn runs `window_start` over all B rows whenever any row starts a window (about 9x the tokens of
a later turn per row). Once episodes drift out of phase nearly every turn has a starter, so nearly every turn pays
B window starts. With lanes (the engine pattern of serving systems: prefill into a small batch, insert into the
decode state's slots, generate for all) instead:

    picks the turn's starters, lowest row first, at most P = max(agent.start_lanes); the others wait: they are
    not stepped this turn (no frame stored, no actions: -1, their state untouched), so they start next turn with
    the same observation, and every episode takes exactly the turns it would alone
    runs window_start for those rows only, at the smallest lane count of agent.start_lanes that holds them
    (`lax.switch` over the static counts), on a cache of start_chunk slots (a window start resets the row; with
    prefix reuse it holds the rows' first slots, so a later window start keeps its instruction prefix), and
    inserts that cache into the rows (slots beyond start_chunk left invalid, as a reset leaves them)

`agent.step.agent_step` runs them when agent.start_lanes is set; later turns and decoding are over the whole
batch as without lanes. In the jitted rollout a waiting row's simulator simply does not advance (eval.refill
counts no turn for it); in the server its reply comes a turn later. Rows that wait are reported in
`AgentTurn.waiting`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from streamvln_jax.agent.state import SHARED_FIELDS, AgentState, AgentStatic, Window
from streamvln_jax.agent.turn import Prefilled, window_start
from streamvln_jax.config import Config
from streamvln_jax.model import kv_cache as kvc



def default_lanes(batch_size: int) -> tuple[int, ...]:
    """Lane counts 1, 2, 4, ... up to max(4, B // 4), at most B; () at batch 1 (one row: a lane is the batch).
    At 8-turn windows about B / 8 rows start a window per turn once episodes are out of phase; the headroom
    takes the bursts (docs/evaluation.md, "Continuous batching")."""
    if batch_size < 2:
        return ()
    top = min(batch_size, max(4, batch_size // 4))
    return tuple(2 ** k for k in range(top.bit_length()) if 2 ** k <= top)


def with_default_lanes(config: Config, batch_size: int) -> Config:
    """`config` with agent.start_lanes = default_lanes(batch_size) when agent.auto_lanes is set and start_lanes
    is empty: what eval's refill rollout and the policy server run (not the fixed-batch scan, where a waiting
    row would lose a turn of its scan)."""
    a = config.agent
    if a.start_lanes or not a.auto_lanes:
        return config
    return dataclasses.replace(config, agent=dataclasses.replace(a, start_lanes=default_lanes(batch_size)))


def lane_counts(st: AgentStatic) -> tuple[int, ...]:
    """The static lane counts, sorted, each at most B; () when lanes are off (agent.start_lanes empty)."""
    lanes = st.agent.start_lanes
    if not lanes:
        return ()
    if any(int(p) < 1 for p in lanes):
        raise ValueError(f"agent.start_lanes must be positive lane counts, got {lanes}")
    return tuple(sorted({min(int(p), st.batch_size) for p in lanes}))


def _rows_of(state: AgentState, index: jax.Array, cache: kvc.KVCache) -> AgentState:
    """The state of rows `index` [P] (cache replaced by `cache`, the shared fields as they are)."""
    picked = {f.name: getattr(state, f.name)[index] for f in dataclasses.fields(state)
              if f.name not in SHARED_FIELDS + ("cache",)}
    return dataclasses.replace(state, cache=cache, **picked)


def insert_cache(cache: kvc.KVCache, small: kvc.KVCache, index: jax.Array) -> kvc.KVCache:
    """`cache` with rows index [P] (out of range: skipped) replaced by `small` [P] of fewer slots; the slots
    beyond small's are left invalid, as a row reset leaves them."""
    n = small.capacity
    pad = lambda x, value: jnp.pad(x, ((0, 0), (0, cache.capacity - n)), constant_values=value)  # noqa: E731
    return dataclasses.replace(
        cache,
        k=cache.k.at[:, index, :n].set(small.k.astype(cache.k.dtype), mode="drop"),
        v=cache.v.at[:, index, :n].set(small.v.astype(cache.v.dtype), mode="drop"),
        pos=cache.pos.at[index].set(pad(small.pos, 0), mode="drop"),
        valid=cache.valid.at[index].set(pad(small.valid, False), mode="drop"),
        length=cache.length.at[index].set(small.length, mode="drop"),
        overflow=cache.overflow.at[index].set(small.overflow, mode="drop"))


def lane_cache(st: AgentStatic, cache: kvc.KVCache, index: jax.Array, lane: jax.Array) -> kvc.KVCache:
    """The P-row cache of start_chunk slots a lane prefill writes into. With agent.reuse_instruction_prefix: the
    first start_chunk slots of rows `index` (window_start truncates a lane row to its instruction prefix; the
    padding lanes, not lane, are emptied), a gather of P x start_chunk slots; else a fresh cache."""
    n = st.start_chunk
    if not st.agent.reuse_instruction_prefix:
        return kvc.init_cache(st.model, len(index), n, cache.k.dtype)
    small = kvc.KVCache(k=cache.k[:, index, :n], v=cache.v[:, index, :n], pos=cache.pos[index, :n],
                        valid=cache.valid[index, :n], length=jnp.minimum(cache.length[index], n),
                        overflow=cache.overflow[index])
    return kvc.reset_rows(small, ~lane)


def lane_window_start(st: AgentStatic, params: dict, state: AgentState, rows: jax.Array, phrase: jax.Array,
                      frame: jax.Array, frame_vox: jax.Array) -> Prefilled:
    """`window_start` for the rows where rows [B] is True (at most max(lane_counts)), as P-row prefills."""
    counts = lane_counts(st)
    b = st.batch_size

    def run(p: int):
        small_st = dataclasses.replace(st, batch_size=p,
                                       agent=dataclasses.replace(st.agent, cache_capacity=st.start_chunk))

        def go(_):
            index = jnp.argsort(~rows, stable=True)[:p]  # the starters first, in row order
            lane = rows[index]
            small = lane_cache(st, state.cache, index, lane)
            sub = _rows_of(state, index, small)
            pre = window_start(small_st, params, sub, lane, phrase[index], frame[index], frame_vox[index])
            at = jnp.where(lane, index, b)  # padding lanes write nowhere
            win = pre.window
            window = Window(cache=insert_cache(state.cache, win.cache, at),
                            next_pos=state.next_pos.at[at].set(win.next_pos, mode="drop"),
                            context_voxels=state.context_voxels.at[at].set(win.context_voxels, mode="drop"),
                            context_slots=state.context_slots.at[at].set(win.context_slots, mode="drop"))
            last = jnp.zeros((b,) + pre.last.shape[1:], pre.last.dtype).at[at].set(pre.last, mode="drop")
            return Prefilled(window, last, pre.tokens)

        return go

    branch = jnp.minimum(jnp.searchsorted(jnp.asarray(counts), rows.sum()), len(counts) - 1)
    return jax.lax.switch(branch, [run(p) for p in counts], None)


def waiting_rows(st: AgentStatic, state: AgentState, step_rows: jax.Array | None) -> jax.Array:
    """bool [B]: the starters beyond the lanes this turn (lowest rows go first)."""
    rows = state.active if step_rows is None else state.active & step_rows
    starts = rows & (state.turn % st.agent.window_turns == 0)
    return starts & (jnp.cumsum(starts) > max(lane_counts(st)))

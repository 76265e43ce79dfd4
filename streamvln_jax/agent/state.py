"""What the agent carries between turns: its static description, its state pytree and how that lies on a mesh.

`AgentStatic` is hashable (the first, static argument of every jitted agent function); `AgentState` holds every
array, with a leading batch axis B on the per-row fields, so rows start episodes and windows independently.
`Window` names the part of the state one turn's prefill and decode rewrite (the cache, the RoPE position, the
pruning context map); the turn's pieces in `agent.turn` take and return it instead of loose tuples.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jax.sharding import Mesh

from streamvln_jax import sharding as shd
from streamvln_jax.agent.prompts import NUM_PHRASES, PromptLayout
from streamvln_jax.config import AgentConfig, ModelConfig
from streamvln_jax.model import kv_cache as kvc
from streamvln_jax.protocols import PrefillTokens

F32 = jnp.float32
SHARED_FIELDS = ("turn_ids", "turn_len", "prefill_tokens")  # AgentState fields without a batch axis
# Logical axes of the cache arrays; every other state field is (batch, ...) or one of SHARED_FIELDS.
CACHE_AXES = {"k": ("layers", "batch", "seq", "kv_heads", "head_dim"),
              "v": ("layers", "batch", "seq", "kv_heads", "head_dim")}


@dataclasses.dataclass(frozen=True)
class AgentStatic:
    """Everything static about an agent: the hashable first argument of its jitted functions."""

    model: ModelConfig
    agent: AgentConfig
    layout: PromptLayout
    batch_size: int

    @property
    def tpf(self) -> int:
        return self.model.tokens_per_frame

    @property
    def memory_tokens(self) -> int:
        return self.agent.memory_frames * self.tpf

    @property
    def start_chunk(self) -> int:
        # Text budget with each placeholder counted once, plus the slots the two placeholders add.
        return self.layout.start_text + self.memory_tokens - 1 + self.tpf - 1

    @property
    def suffix_chunk(self) -> int:
        """A window start's chunk after the instruction prefix (agent.reuse_instruction_prefix)."""
        return self.layout.start_suffix + self.memory_tokens - 1 + self.tpf - 1

    @property
    def turn_chunk(self) -> int:
        return self.layout.turn_text + self.tpf - 1

    @property
    def grid(self) -> tuple[int, int]:
        g = self.model.pooled_grid
        return (g, g)

    @property
    def context_frames(self) -> int:
        """Frames a window's context can hold: the memory frames, then one streaming frame per turn."""
        return self.agent.memory_frames + self.agent.window_turns

    @property
    def window_tokens(self) -> int:
        """Most slots one window can use: start, later turns, and the decoded action tokens."""
        a = self.agent
        return self.start_chunk + (a.window_turns - 1) * self.turn_chunk + a.window_turns * a.actions_per_turn


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class AgentState:
    cache: kvc.KVCache
    next_pos: jax.Array  # [B] RoPE position of the next token of the window
    active: jax.Array  # [B] bool: an episode is running (reset and not stopped)
    turn: jax.Array  # [B] int32 turns taken in the episode
    steps: jax.Array  # [B] int32 actions emitted in the episode
    tail: jax.Array  # [B, tail] ids closing the previous reply, fed at the next turn
    seed: jax.Array  # [B] uint32 seeds of the observation-phrase draws
    start_ids: jax.Array  # [B, 2, P, start_text] window-start ids by (has_memory, phrase)
    start_len: jax.Array  # [B, 2, P]
    turn_ids: jax.Array  # [P, turn_text - tail] later-turn ids by phrase (shared by all rows)
    turn_len: jax.Array  # [P]
    store_tokens: jax.Array  # [B, C, tpf, D] visual tokens of stored turn frames, at physical slots
    store_map: jax.Array  # [B, C] int32 physical slot of logical slot i (the frame of turn i * stride)
    store_count: jax.Array  # [B] frames stored
    store_stride: jax.Array  # [B] a frame is stored every `stride` turns (doubles when the store fills)
    # Voxel pruning (docs/pruning.md); unused (-1) without pruning.
    store_voxels: jax.Array  # [B, C, tpf] int32 voxel id of each token of the stored frames (thinned alike)
    context_voxels: jax.Array  # [B, context_frames, tpf] int32 voxel ids of the window's memory + streaming frames
    context_slots: jax.Array  # [B, context_frames, tpf] int32 cache slot of each of those tokens (-1: none)
    origin: jax.Array  # [B, 3] float32 camera position at the episode's first turn (voxels are relative to it)
    # prefill tokens since init_state, all rows (needed: at a later window start without the instruction prefix,
    # which a reusing engine need not compute)
    prefill_tokens: PrefillTokens


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class Window:
    """The part of `AgentState` that a turn's prefill and decode rewrite: the fast context."""

    cache: kvc.KVCache
    next_pos: jax.Array  # [B]
    context_voxels: jax.Array  # [B, context_frames, tpf]
    context_slots: jax.Array  # [B, context_frames, tpf]

    @classmethod
    def of(cls, state: AgentState) -> Window:
        return cls(cache=state.cache, next_pos=state.next_pos, context_voxels=state.context_voxels,
                   context_slots=state.context_slots)

    def into(self, state: AgentState) -> AgentState:
        return dataclasses.replace(state, cache=self.cache, next_pos=self.next_pos,
                                   context_voxels=self.context_voxels, context_slots=self.context_slots)


def state_shardings(state: AgentState, mesh: Mesh) -> AgentState:
    """NamedShardings for an AgentState (or its abstract shapes) on `mesh`, by the trainer's rules table: the
    per-row fields put their batch axis over (data, fsdp), the KV cache also its kv heads over `tensor` (as the
    k/v projections that write it); a dimension that does not divide by its mesh axes is replicated."""
    def field(path, leaf):
        names = [getattr(k, "name", None) for k in path]
        if names[-1] in SHARED_FIELDS or not leaf.shape:
            return shd.replicated(mesh)
        if names[0] == "cache" and names[-1] in CACHE_AXES:
            return shd.fitted_sharding(mesh, leaf.shape, CACHE_AXES[names[-1]])
        return shd.rows_sharding(mesh, leaf.shape)

    return jax.tree_util.tree_map_with_path(field, state)


def init_state(st: AgentStatic, turn_ids: np.ndarray, turn_len: np.ndarray) -> AgentState:
    b, c, lay = st.batch_size, st.agent.frame_store_capacity, st.layout
    dtype = jnp.dtype(st.model.dtype)
    return AgentState(
        cache=kvc.init_cache(st.model, b, st.agent.cache_capacity),
        next_pos=jnp.zeros((b,), jnp.int32),
        active=jnp.zeros((b,), bool),
        turn=jnp.zeros((b,), jnp.int32),
        steps=jnp.zeros((b,), jnp.int32),
        tail=jnp.full((b, lay.tail), lay.pad, jnp.int32),
        seed=jnp.zeros((b,), jnp.uint32),
        start_ids=jnp.full((b, 2, NUM_PHRASES, lay.start_text), lay.pad, jnp.int32),
        start_len=jnp.zeros((b, 2, NUM_PHRASES), jnp.int32),
        turn_ids=jnp.asarray(turn_ids, jnp.int32),
        turn_len=jnp.asarray(turn_len, jnp.int32),
        store_tokens=jnp.zeros((b, c, st.tpf, st.model.llm.hidden_size), dtype),
        store_map=jnp.broadcast_to(jnp.arange(c, dtype=jnp.int32), (b, c)),
        store_count=jnp.zeros((b,), jnp.int32),
        store_stride=jnp.ones((b,), jnp.int32),
        store_voxels=jnp.full((b, c, st.tpf), -1, jnp.int32),
        context_voxels=jnp.full((b, st.context_frames, st.tpf), -1, jnp.int32),
        context_slots=jnp.full((b, st.context_frames, st.tpf), -1, jnp.int32),
        origin=jnp.zeros((b, 3), F32),
        prefill_tokens=PrefillTokens.zeros(),
    )


def reset_rows(st: AgentStatic, state: AgentState, rows: jax.Array, start_ids: jax.Array, start_len: jax.Array,
               seed: jax.Array) -> AgentState:
    """Start a new episode in the rows where rows [B] is True (others untouched)."""
    def pick(new, old):
        return jnp.where(rows.reshape(rows.shape + (1,) * (new.ndim - 1)), new, old)

    return dataclasses.replace(
        state,
        cache=kvc.reset_rows(state.cache, rows),
        next_pos=pick(jnp.zeros_like(state.next_pos), state.next_pos),
        active=state.active | rows,
        turn=pick(jnp.zeros_like(state.turn), state.turn),
        steps=pick(jnp.zeros_like(state.steps), state.steps),
        seed=pick(seed.astype(jnp.uint32), state.seed),
        start_ids=pick(start_ids, state.start_ids),
        start_len=pick(start_len, state.start_len),
        store_map=pick(jnp.broadcast_to(jnp.arange(state.store_map.shape[1], dtype=jnp.int32), state.store_map.shape),
                       state.store_map),
        store_count=pick(jnp.zeros_like(state.store_count), state.store_count),
        store_stride=pick(jnp.ones_like(state.store_stride), state.store_stride),
    )


def draw_phrase(seed: jax.Array, turn: jax.Array) -> jax.Array:
    """Seeded observation-phrase index per row and turn (the official eval draws unseeded;
    docs/streamvln_facts.md, "Streaming inference")."""
    def one(s, t):
        return jax.random.randint(jax.random.fold_in(jax.random.key(s), t), (), 0, NUM_PHRASES)

    return jax.vmap(one)(seed, turn)

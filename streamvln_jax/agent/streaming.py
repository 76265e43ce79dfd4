"""`StreamingAgent`: the host-side wrapper around the pure agent functions (`agent.state`, `agent.turn`).

    agent = StreamingAgent(config, params, tokenizer, batch_size=B)
    state = agent.reset(instructions)                  # B strings
    state, actions = agent.act(state, rgb)             # rgb uint8 [B, H, W, 3]; actions int32 [B, 4]
    state, actions = agent.act(state, rgb, depth, pose, intrinsics)   # with agent.pruning = memory | all
    state = agent.reset_row(state, row, instruction)   # a new episode in one row

The host tokenises (instructions at reset) and resizes frames (PIL bicubic,
docs/streamvln_facts.md, "Image preprocessing"); the device runs two
executables: `reset_rows` and `agent_step`, both with the state donated.
"""

from __future__ import annotations

import dataclasses
import zlib
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from streamvln_jax import sharding as shd
from streamvln_jax.agent.state import AgentState, AgentStatic, init_state, reset_rows, state_shardings
from streamvln_jax.agent.step import AgentTurn, agent_step
from streamvln_jax.agent.pruning import REDUCTIONS
from streamvln_jax.agent.prompts import NUM_PHRASES, make_layout, pad_ids, start_variants, turn_variants
from streamvln_jax.config import PROMPT_STYLES, PRUNING_MODES, AgentConfig, Config
from streamvln_jax.data.image import preprocess_rgb
from streamvln_jax.model.layers import unstack_layers



class StreamingAgent:
    def __init__(self, config: Config, params: dict, tokenizer, batch_size: int = 1, mesh=None, **options):
        agent_cfg = _agent_config(config.agent, options)
        self.config = dataclasses.replace(config, agent=agent_cfg)
        self.mesh = mesh
        self.params = self._place_params(params)
        self.tokenizer = tokenizer
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        layout = make_layout(tokenizer, agent_cfg.prompt_style, agent_cfg.max_instruction_tokens)
        self.static = AgentStatic(model=config.model, agent=agent_cfg, layout=layout, batch_size=batch_size)
        if self.static.window_tokens > agent_cfg.cache_capacity:
            raise ValueError(
                f"agent.cache_capacity={agent_cfg.cache_capacity} is too small: one window can use "
                f"{self.static.window_tokens} slots (raise agent.cache_capacity or lower agent.max_instruction_tokens)")
        if agent_cfg.frame_store_capacity < 2 * agent_cfg.memory_frames or agent_cfg.frame_store_capacity % 2:
            raise ValueError("agent.frame_store_capacity must be even and at least 2 * agent.memory_frames")
        turn = turn_variants(tokenizer, agent_cfg.prompt_style)
        self._turn_ids, self._turn_len = pad_ids(turn, layout.turn_text - layout.tail, layout.pad, "turn prompt")
        self._state_sh = None
        if mesh is not None:
            self._state_sh = state_shardings(jax.eval_shape(self._initial_state), mesh)
        # with agent.start_lanes, window starts run in lanes (agent.lanes; AgentTurn.waiting: rows to step again)
        self._step = jax.jit(agent_step, static_argnums=0, donate_argnums=2, **self.step_shardings())
        self._reset = jax.jit(reset_rows, static_argnums=0, donate_argnums=1,
                              **({} if mesh is None else {"out_shardings": self._state_sh}))

    @property
    def batch_size(self) -> int:
        return self.static.batch_size

    # ------------------------------------------------------------------------------------------ episodes

    def initial_state(self) -> AgentState:
        state = self._initial_state()
        return state if self.mesh is None else jax.device_put(state, self._state_sh)

    def _initial_state(self) -> AgentState:
        return init_state(self.static, self._turn_ids, self._turn_len)

    # ------------------------------------------------------------------------------------------ sharding

    def _place_params(self, params: dict) -> dict:
        """Host or device params -> device arrays: laid out over the mesh, or on the default device (uncommitted,
        as jnp.asarray places them) with every layer its own array on CPU. Abstract params stay abstract."""
        abstract = any(isinstance(x, jax.ShapeDtypeStruct) for x in jax.tree.leaves(params))
        if self.mesh is not None:
            return params if abstract else jax.device_put(params, shd.param_shardings(self.config.model,
                                                                                          self.mesh))
        if jax.default_backend() == "cpu":  # measured on CPU only (tools/profile_agent.py); sliced on the host
            params = unstack_layers(params)
        return params if abstract else jax.device_put(params)

    def step_shardings(self) -> dict:
        """jax.jit keyword arguments of the turn: the state's layout kept, the rest of the AgentTurn replicated."""
        if self.mesh is None:
            return {}
        rep = NamedSharding(self.mesh, PartitionSpec())
        others = {f.name: rep for f in dataclasses.fields(AgentTurn) if f.name != "state"}
        return {"out_shardings": AgentTurn(state=self._state_sh, **others)}

    def abstract_params(self):
        """The params as ShapeDtypeStructs with their shardings (ahead-of-time compilation)."""
        shardings = (None if self.mesh is None else shd.param_shardings(self.config.model, self.mesh))
        if shardings is None:
            return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), self.params)
        return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), self.params, shardings)

    def abstract_state(self, state=None):
        state = jax.eval_shape(self._initial_state) if state is None else state
        if self.mesh is None:
            return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state)
        return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), state, self._state_sh)

    def _rows(self, x):
        """Per-row host inputs laid out over the mesh's batch axes (as-is without a mesh)."""
        if self.mesh is None:
            return x
        x = np.asarray(x)
        return jax.device_put(x, shd.rows_sharding(self.mesh, x.shape))

    def reset(self, instructions: Sequence[str], seeds: Sequence[int] | None = None) -> AgentState:
        """A fresh state with a new episode in every row."""
        if isinstance(instructions, str) or len(instructions) != self.batch_size:
            raise ValueError(f"reset needs a list of {self.batch_size} instructions (one per row)")
        return self._reset_rows(self.initial_state(), list(range(self.batch_size)), list(instructions), seeds)

    def reset_row(self, state: AgentState, row: int, instruction: str, seed: int | None = None) -> AgentState:
        """A new episode in `row`; the other rows are untouched."""
        if not isinstance(row, (int, np.integer)) or not 0 <= row < self.batch_size:
            raise IndexError(f"row {row!r} is out of range for batch size {self.batch_size}")
        return self._reset_rows(state, [int(row)], [instruction], None if seed is None else [seed])

    def _reset_rows(self, state, rows: list[int], instructions: list[str], seeds) -> AgentState:
        lay = self.static.layout
        b = self.batch_size
        start_ids = np.full((b, 2, NUM_PHRASES, lay.start_text), lay.pad, np.int32)
        start_len = np.zeros((b, 2, NUM_PHRASES), np.int32)
        seed_arr = np.zeros((b,), np.uint32)
        ids, lengths, default_seeds = self.episode_starts(instructions, [f"row {row}" for row in rows])
        start_ids[rows], start_len[rows] = ids, lengths
        for i, row in enumerate(rows):
            seed_arr[row] = seeds[i] if seeds is not None else default_seeds[i]
        mask = np.zeros((b,), bool)
        mask[rows] = True
        return self._reset(self.static, state, mask, start_ids, start_len, seed_arr)

    def episode_starts(self, instructions: Sequence[str], names: Sequence[str] | None = None) -> tuple:
        """(start_ids int32 [N, 2, P, start_text], start_len [N, 2, P], seed uint32 [N]) of N instructions, as
        `reset_rows` takes them: each cut as `fit_instruction` cuts it, its default seed from the cut text and
        agent.seed. names: how an error names each instruction (default "episode i")."""
        lay = self.static.layout
        n = len(instructions)
        start_ids = np.full((n, 2, NUM_PHRASES, lay.start_text), lay.pad, np.int32)
        start_len = np.zeros((n, 2, NUM_PHRASES), np.int32)
        seed = np.zeros((n,), np.uint32)
        done: dict = {}  # a split repeats instructions (one per trajectory, several episodes each)
        for i, text in enumerate(instructions):
            name = names[i] if names is not None else f"episode {i}"
            if not isinstance(text, str) or not text.strip():
                raise ValueError(f"{name}: the instruction must be a non-empty string")
            if text not in done:
                fitted, _ = self.fit_instruction(text)
                variants = [v for per_memory in start_variants(self.tokenizer, fitted, lay.style) for v in per_memory]
                ids, lengths = pad_ids(variants, lay.start_text, lay.pad,
                                       f"{name}: instruction too long for agent.max_instruction_tokens")
                done[text] = (ids.reshape(2, NUM_PHRASES, -1), lengths.reshape(2, NUM_PHRASES),
                              (zlib.crc32(fitted.encode()) ^ self.config.agent.seed) & 0xFFFFFFFF)
            start_ids[i], start_len[i], seed[i] = done[text]
        return start_ids, start_len, seed

    def fit_instruction(self, instruction: str) -> tuple[str, bool]:
        """(instruction, False) if every window start with it fits agent.max_instruction_tokens, else its longest
        token prefix that fits and True: a long instruction (RxR runs to hundreds of tokens) is cut, never an
        error. Callers that report per episode (the server) record the flag; reset_row applies the same cut."""
        lay = self.static.layout

        def fits(text: str) -> bool:
            return max(len(v) for row in start_variants(self.tokenizer, text, lay.style) for v in row) <= lay.start_text

        if fits(instruction):
            return instruction, False
        ids = self.tokenizer.encode(instruction, add_special_tokens=False)
        keep = min(len(ids), self.static.agent.max_instruction_tokens)
        while keep > 0:  # decoding a prefix can re-encode a token or two longer: shrink until it fits
            cut = self.tokenizer.decode(ids[:keep]).strip()
            if cut and fits(cut):
                return cut, True
            keep -= 1
        raise ValueError("agent.max_instruction_tokens leaves no room for any instruction text")

    # ------------------------------------------------------------------------------------------ turns

    def preprocess(self, rgb) -> np.ndarray:
        """uint8 [B, H, W, 3] of any size -> uint8 [B, S, S, 3] (PIL bicubic squash)."""
        rgb = np.asarray(rgb)
        if rgb.ndim != 4 or rgb.shape[-1] != 3:
            raise ValueError(f"rgb must be uint8 [B, H, W, 3], got shape {rgb.shape}")
        if rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be uint8, got dtype {rgb.dtype}")
        if rgb.shape[0] != self.batch_size:
            raise ValueError(f"rgb has {rgb.shape[0]} rows but the agent's batch size is {self.batch_size}")
        size = self.config.model.vision.image_size
        if rgb.shape[1:3] == (size, size):
            return rgb
        return np.stack([preprocess_rgb(frame, size) for frame in rgb])

    def act(self, state: AgentState, rgb, depth=None, pose=None, intrinsics=None, rows=None):
        """One turn: returns (state, actions int32 [B, 4]); ids 0 STOP, 1 forward, 2 left, 3 right, -1 none.

        `rows` (bool [B]) steps only those rows; the others keep their state and get -1. depth [B, H, W] float
        metres (planar z-depth), pose [B, 4, 4] camera-to-world (OpenCV camera axes: x right, y down, z forward)
        and intrinsics [B, 4, 4] of the depth image as given are used by pruning (agent.pruning != "none") and
        ignored otherwise; they stay float32 (docs/streamvln_facts.md, "Camera, pose and intrinsics")."""
        turn = self.turn(state, rgb, depth, pose, intrinsics, rows)
        return turn.state, turn.actions

    def turn(self, state, rgb, depth=None, pose=None, intrinsics=None, rows=None) -> AgentTurn:
        """`act`'s whole turn (`agent.step.AgentTurn`), its actions on the host."""
        pixels = self.preprocess(rgb)
        step_rows = np.ones(self.batch_size, bool) if rows is None else np.asarray(rows, bool)
        if step_rows.shape != (self.batch_size,):
            raise ValueError(f"rows must be bool [{self.batch_size}], got shape {step_rows.shape}")
        _check_optional(depth, "depth", self.batch_size, 3)
        _check_optional(pose, "pose", self.batch_size, 3, (4, 4))
        _check_optional(intrinsics, "intrinsics", self.batch_size, 3, (4, 4))
        geometry = ()
        if self.static.agent.pruning != "none":
            missing = [n for n, v in (("depth", depth), ("pose", pose), ("intrinsics", intrinsics)) if v is None]
            if missing:
                raise ValueError(f"agent.pruning={self.static.agent.pruning!r} needs {', '.join(missing)} every turn")
            geometry = tuple(np.asarray(v, np.float32) for v in (depth, pose, intrinsics))
        geometry = tuple(self._rows(g) for g in geometry)
        pixels = jnp.asarray(pixels) if self.mesh is None else self._rows(pixels)
        turn = self._step(self.static, self.params, state, pixels, self._rows(step_rows), *geometry)
        return dataclasses.replace(turn, actions=np.asarray(turn.actions))


def _agent_config(base: AgentConfig, options: dict) -> AgentConfig:
    names = {f.name for f in dataclasses.fields(AgentConfig)}
    unknown = sorted(set(options) - names)
    if unknown:
        raise TypeError(f"unknown agent option(s) {unknown}; options are AgentConfig fields: {sorted(names)}")
    cfg = dataclasses.replace(base, **options)
    if cfg.prompt_style not in PROMPT_STYLES:
        raise ValueError(f"agent.prompt_style must be one of {PROMPT_STYLES}, got {cfg.prompt_style!r}")
    if cfg.pruning not in PRUNING_MODES:
        raise ValueError(f"agent.pruning must be one of {PRUNING_MODES}, got {cfg.pruning!r}")
    if cfg.depth_reduce not in REDUCTIONS:
        raise ValueError(f"agent.depth_reduce must be one of {REDUCTIONS}, got {cfg.depth_reduce!r}")
    if cfg.pruning != "none" and not (cfg.voxel_size > 0 and cfg.prune_stride >= 1 and 0 <= cfg.prune_threshold <= 1):
        raise ValueError("agent.voxel_size must be > 0, agent.prune_stride >= 1 and agent.prune_threshold in [0, 1]")
    for key in ("prefill_buckets", "slot_buckets"):
        if not 1 <= getattr(cfg, key) <= 16:
            raise ValueError(f"agent.{key} must be in [1, 16], got {getattr(cfg, key)}")
    return cfg


def _check_optional(value, name: str, batch: int, ndim: int, tail: tuple = ()) -> None:
    if value is None:
        return
    arr = np.asarray(value)
    if arr.ndim != ndim or arr.shape[0] != batch or (tail and arr.shape[1:] != tail):
        want = f"[{batch}, {', '.join(map(str, tail))}]" if tail else f"{ndim} dims with {batch} rows"
        raise ValueError(f"{name} must be {want}, got shape {arr.shape}")

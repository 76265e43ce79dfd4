"""The two seams of the jitted evaluation and of data collection: a `Simulator` and a `Policy`.

Both are structural (`typing.Protocol`): an implementation declares nothing but the methods and attributes
below, and the rollouts (`eval.rollout`, `eval.refill`), the runner and collection call nothing else. Both are
hashable values (frozen dataclasses), the static arguments of the compiled programs; everything that changes
between calls (states, scenes, episodes, weights) is an explicit argument.

The simulator follows gymnax's `Environment`: pure `reset` / `step` of one row with explicit settings
(`sim_params`, hashable and static; never model weights), an observation spec, and the rollouts `vmap` it over
rows. A policy plays turns of up to `actions_per_turn` actions for all B rows at once.

Implementations: GridWorld-CE (`sim.gridworld.GridWorld`); the oracle, random and agent policies
(`eval.policies`). `eval.simulators` is the registry `eval --sim` selects from.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Hashable, NamedTuple, Protocol, Sequence

import jax
import jax.numpy as jnp
import numpy as np


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class PrefillTokens:
    """Prefill tokens counted by a model policy, int32 [] each (benchmark counters; they wrap past 2^31):
    `computed`, rows x the static length of every prefill pass that ran, and `needed`, the real, kept tokens."""

    computed: jax.Array
    needed: jax.Array

    @classmethod
    def zeros(cls) -> "PrefillTokens":
        return cls(jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))

    def __add__(self, other: "PrefillTokens") -> "PrefillTokens":
        return PrefillTokens(self.computed + other.computed, self.needed + other.needed)


class TurnInputs(NamedTuple):
    """What a policy sees at the start of a turn (batched over B rows)."""

    rgb: Any  # uint8 [B, H, W, 3], or None when the policy does not look (needs_rgb False)
    sim: Any  # the simulator's states [B]
    scenes: Any  # the rows' scenes [B, ...]
    episodes: Any  # the rows' episode arrays [B, ...]
    turn: jax.Array  # i32 [] turn index (the fixed scan) or [B] (the refill rollout: rows at different turns)
    # Geometry for voxel pruning, None unless the policy needs it (needs_depth True); float32
    # (docs/streamvln_facts.md, "Camera, pose and intrinsics")
    depth: Any = None  # [B, H, W] metres, planar z-depth of the rendered frame
    pose: Any = None  # [B, 4, 4] camera-to-world, OpenCV camera axes
    intrinsics: Any = None  # [B, 4, 4] of the rendered frame


class SimState(Protocol):
    """What the rollouts read of a simulator state (one row): a NamedTuple with at least these fields."""

    position: jax.Array  # f32 [3] world (x, y, z), the path the metrics measure
    stopped: jax.Array  # bool [] STOP was called
    done: jax.Array  # bool [] the episode is over (STOP or the step limit); stepping it is a no-op


class EpisodeArrays(Protocol):
    """What the rollouts read of an episode's arrays (one row; any pytree of fixed shapes with these fields)."""

    start_position: jax.Array  # f32 [3]
    gt_locations: jax.Array  # f32 [G, 3] the reference locations nDTW / SDTW compare with
    gt_mask: jax.Array  # bool [G]


class SceneSource(Protocol):
    """A run's scenes, loaded once, all of one array shape (one executable serves every scene)."""

    def __getitem__(self, scene_id: str) -> Any:
        """The scene's arrays (a pytree of fixed shapes)."""

    def episode_arrays(self, episode) -> EpisodeArrays:
        """A `vlnce.episodes.Episode` as arrays of fixed shapes in its scene."""


class Simulator(Protocol):
    """A JAX simulator of fixed shapes: one row's pure functions, the settings `sim_params` explicit and static.

    `success_distance` and `max_steps` are read from `sim_params` (the metrics' success radius in metres, the
    step limit of an episode)."""

    def params_from_config(self, config, render_size: int | None = None) -> Hashable:
        """The `sim_params` of a run from a `config.Config` (its `sim` section), rendering frames of
        render_size x render_size pixels (a model's image size), or none when render_size is None."""

    def scene_store(self, sim_params, scenes_dir: str, scene_ids: Sequence[str]) -> SceneSource:
        """The scenes of a run from a folder, as the settings see them (e.g. navigable for the agent's radius)."""

    def reset(self, sim_params, scene, episode) -> SimState:
        """The state at the episode's start."""

    def step(self, sim_params, scene, episode, state: SimState, action: jax.Array) -> SimState:
        """The state after `action` (i32 []: 0 STOP, 1 FORWARD, 2 LEFT, 3 RIGHT); a done state is returned as it is."""

    def render(self, sim_params, scene, state: SimState) -> tuple[jax.Array, jax.Array]:
        """(rgb uint8 [H, W, 3], depth f32 [H, W, 1] metres) seen from the state."""

    def observation_spec(self, sim_params) -> dict:
        """{"rgb": ShapeDtypeStruct, "depth": ShapeDtypeStruct} of `render` (before the leading row axis)."""

    def distance_to_goal(self, scene, episode, position: jax.Array) -> jax.Array:
        """f32 []: the geodesic distance (metres) from `position` to the episode's goal."""

    def camera_pose(self, sim_params, state: SimState) -> jax.Array:
        """f32 [4, 4] camera-to-world of the rendering camera (OpenCV axes)."""

    def intrinsics(self, sim_params) -> jax.Array:
        """f32 [4, 4] pinhole intrinsics of the rendered frame."""

    def top_down(self, scene, episode, states: Sequence[SimState]) -> dict | None:
        """The top-down map of an episode video (`eval.video.top_down_map`'s keyword arguments) for the states of
        its replay, `episode` a `vlnce.episodes.Episode`; None: the video shows the frames alone."""


class Policy(Protocol):
    """A batched policy for the jitted rollouts: B rows, one turn of up to `actions_per_turn` actions each (-1: no
    action, only after a STOP, or for a row that waits a turn).

    Its state is one pytree type, built on the host by `initial_state` and restarted row by row inside the
    refill loop by `reset_rows` from the entries `episode_starts` prepared for every episode of a split."""

    actions_per_turn: int  # config.agent.actions_per_turn
    needs_rgb: bool  # the rollout renders a frame for it every turn (TurnInputs.rgb)
    needs_depth: bool  # it also gets depth, camera pose and intrinsics (TurnInputs.depth / pose / intrinsics)
    waits: bool  # a row may take a turn without acting (its episode does not advance that turn)

    def episode_starts(self, episodes: Sequence, seeds: np.ndarray) -> Any:
        """Host pytree [N, ...]: what the policy needs to start each episode in a row (seeds: uint32 [N], one per
        episode, `eval.policies.episode_seed`)."""

    def initial_state(self, episodes, seeds: np.ndarray, instructions: Sequence[str]) -> Any:
        """The state [B] with every row's episode started (episodes: arrays [B], seeds uint32 [B])."""

    def reset_rows(self, state, rows: jax.Array, starts, episodes) -> Any:
        """The state with a new episode started in the rows where rows bool [B] is True, the others untouched;
        starts: the rows' entries of `episode_starts` [B, ...], episodes: their arrays [B]."""

    def turn(self, policy_params, state, inputs: TurnInputs) -> tuple[Any, jax.Array]:
        """(state, actions int32 [B, actions_per_turn]) for every row; finished rows (inputs.sim.done) are ignored."""

    def stats(self, state) -> dict:
        """Per-row int32 [B] counts the rollout records with each episode ({}: none)."""

    def prefill_tokens(self, state) -> PrefillTokens:
        """The prefill tokens its model computed and needed so far, all rows (zeros for a policy without one)."""

"""Policies for evaluation, each in two forms that must agree step for step:

* a pure, batched form for the jitted rollouts (`eval.rollout`, `eval.refill`): a `protocols.Policy`, a hashable
  dataclass (the static argument) whose `turn(policy_params, state, inputs)` gives up to `actions_per_turn` actions
  per row and turn, -1 = no action (only after a STOP).
* an imperative form for the Python loop over `GridEnv` (`eval.runner.run_imperative`), one episode at a time.

Policies: the streaming agent (one agent turn = up to agent.actions_per_turn actions), the oracle (habitat's greedy geodesic follower,
docs/streamvln_facts.md, "Oracle follower"), and random (seeded; uniform over the 4 actions, STOP included, so
most random episodes end early with a STOP: a floor for SR, not a wanderer).
"""

from __future__ import annotations

import dataclasses
import zlib
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from streamvln_jax.agent.state import AgentState
from streamvln_jax.config import AgentConfig
from streamvln_jax.protocols import PrefillTokens, TurnInputs
from streamvln_jax.sim import core, oracle

# A policy's `actions_per_turn`: config.agent.actions_per_turn, whose default is the paper's 4.
DEFAULT_ACTIONS_PER_TURN = AgentConfig.actions_per_turn
NO_ACTION = -1


def episode_seed(seed: int, scene_id: str, episode_id: str) -> int:
    """A per-episode uint32 seed that does not depend on batching or sharding."""
    return (zlib.crc32(f"{scene_id}/{episode_id}".encode()) ^ (seed & 0xFFFFFFFF)) & 0xFFFFFFFF


def mask_after_stop(actions: jax.Array) -> jax.Array:
    """-1 for every entry after the first STOP (0) of each row: actions int32 [..., actions_per_turn]."""
    stopped_before = jnp.cumsum(actions == core.STOP, axis=-1) - (actions == core.STOP)
    return jnp.where(stopped_before > 0, NO_ACTION, actions)


def where_rows(rows: jax.Array, new, old):
    """The pytree `new` in the rows where rows [B] is True, `old` elsewhere."""
    return jax.tree.map(lambda n, o: jnp.where(rows.reshape(rows.shape + (1,) * (n.ndim - 1)), n, o), new, old)


class NoCounts:
    """`stats` and `prefill_tokens` of a policy without a model: none."""

    def stats(self, state) -> dict:
        return {}

    def prefill_tokens(self, state) -> PrefillTokens:
        return PrefillTokens.zeros()


# ------------------------------------------------------------------------------------------------ oracle


@dataclasses.dataclass(frozen=True)
class OraclePolicy(NoCounts):
    """Greedy geodesic follower toward the goal (STOP within `goal_radius`). Its turn's actions are planned by
    stepping a copy of the simulator state without rendering, so it equals querying the follower before every
    step."""

    sim_params: core.EnvParams  # GridWorld-CE's
    goal_radius: float = 0.25
    actions_per_turn: int = DEFAULT_ACTIONS_PER_TURN
    needs_rgb = False
    needs_depth = False
    waits = False  # every row acts every turn

    def episode_starts(self, episodes: Sequence, seeds: np.ndarray) -> np.ndarray:
        return np.zeros((len(episodes),), np.int32)  # it starts from the episode arrays alone

    def initial_state(self, episodes: core.EpisodeArrays, seeds: np.ndarray, instructions: Sequence[str]):
        return jax.vmap(oracle.init_oracle_state)(episodes)

    def reset_rows(self, state, rows: jax.Array, starts, episodes: core.EpisodeArrays):
        return where_rows(rows, jax.vmap(oracle.init_oracle_state)(episodes), state)

    def turn(self, params, state, inputs: TurnInputs):
        quiet = dataclasses.replace(self.sim_params, render=False)

        def plan(scene, episode, sim, ostate):
            def body(carry, _):
                sim, ostate = carry
                action, new_ostate = oracle.oracle_action(quiet, scene, episode, sim, ostate, "greedy",
                                                          self.goal_radius)
                ostate = jax.tree.map(lambda n, o: jnp.where(sim.done, o, n), new_ostate, ostate)
                action = jnp.where(sim.done, NO_ACTION, action)
                sim, _, _ = core.step(quiet, scene, episode, sim, jnp.maximum(action, 0))
                return (sim, ostate), action

            (_, ostate), actions = jax.lax.scan(body, (sim, ostate), None, length=self.actions_per_turn)
            return ostate, actions

        return jax.vmap(plan)(inputs.scenes, inputs.episodes, inputs.sim, state)


# ------------------------------------------------------------------------------------------------ random


def random_actions(seed: jax.Array, turn: jax.Array, length: int = DEFAULT_ACTIONS_PER_TURN) -> jax.Array:
    """The random policy's actions of one turn for one row: `length` uniform draws over {0,1,2,3}, -1 after a STOP."""
    key = jax.random.fold_in(jax.random.key(seed.astype(jnp.uint32)), turn)
    return mask_after_stop(jax.random.randint(key, (length,), 0, 4, dtype=jnp.int32))


@dataclasses.dataclass(frozen=True)
class RandomPolicy(NoCounts):
    """Uniform random actions, STOP allowed, seeded per episode (`episode_seed`) and turn."""

    actions_per_turn: int = DEFAULT_ACTIONS_PER_TURN
    needs_rgb = False
    needs_depth = False
    waits = False

    def episode_starts(self, episodes: Sequence, seeds: np.ndarray) -> np.ndarray:
        return np.asarray(seeds, np.uint32)

    def initial_state(self, episodes, seeds: np.ndarray, instructions: Sequence[str]):
        return jnp.asarray(seeds, jnp.uint32)

    def reset_rows(self, state, rows: jax.Array, starts, episodes):
        return jnp.where(rows, starts, state)

    def turn(self, params, state, inputs: TurnInputs):
        per_row = 0 if jnp.ndim(inputs.turn) else None  # the refill rollout's rows are at different turns
        draw = jax.vmap(random_actions, in_axes=(0, per_row, None))
        return state, draw(state, inputs.turn, self.actions_per_turn)


# ------------------------------------------------------------------------------------------------ agent


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class AgentPolicyState:
    """The agent policy's state: the agent's, and what pruning kept so far per row (`pruning_counts`; zeros
    without pruning)."""

    agent: AgentState
    pruning: dict  # PRUNING_COUNTS -> int32 [B]


@dataclasses.dataclass(frozen=True, eq=False)
class AgentPolicy:
    """The streaming agent: one `agent_step` per turn over all rows (with window-start lanes when
    agent.start_lanes is set); finished rows are not stepped.

    With agent.pruning != "none" it needs depth, pose and intrinsics every turn (`needs_depth`), and it counts
    the visual tokens pruning keeps (`stats`)."""

    agent: Any  # StreamingAgent (not part of the hash: `static` carries everything static)
    needs_rgb = True

    def __hash__(self):
        return hash(self.agent.static)

    def __eq__(self, other):
        return isinstance(other, AgentPolicy) and other.agent.static == self.agent.static

    @property
    def needs_depth(self) -> bool:
        return self.agent.static.agent.pruning != "none"

    @property
    def waits(self) -> bool:
        """With window-start lanes (agent.start_lanes) a row can wait a turn without acting (agent.lanes)."""
        return bool(self.agent.static.agent.start_lanes)

    @property
    def actions_per_turn(self) -> int:
        return self.agent.static.agent.actions_per_turn

    def episode_starts(self, episodes: Sequence, seeds: np.ndarray) -> tuple:
        """(start_ids, start_len, seed) of each episode's instruction (`StreamingAgent.episode_starts`)."""
        return self.agent.episode_starts([e.instruction for e in episodes])

    def initial_state(self, episodes, seeds, instructions: Sequence[str]) -> AgentPolicyState:
        zeros = jnp.zeros((self.agent.batch_size,), jnp.int32)
        return AgentPolicyState(self.agent.reset(list(instructions)), {key: zeros for key in PRUNING_COUNTS})

    def reset_rows(self, state: AgentPolicyState, rows: jax.Array, starts, episodes) -> AgentPolicyState:
        from streamvln_jax.agent.state import reset_rows

        return AgentPolicyState(reset_rows(self.agent.static, state.agent, rows, *starts),
                                {k: jnp.where(rows, 0, v) for k, v in state.pruning.items()})

    def turn(self, policy_params, state: AgentPolicyState, inputs: TurnInputs):
        # a row waiting for a window-start lane gets no action: the rollout does not advance it this turn
        from streamvln_jax.agent.step import agent_step

        rows = ~inputs.sim.done
        geometry = (inputs.depth, inputs.pose, inputs.intrinsics) if self.needs_depth else ()
        turn = agent_step(self.agent.static, policy_params, state.agent, inputs.rgb, rows, *geometry)
        counts = state.pruning
        if self.needs_depth:
            stepped = state.agent.active & rows & ~turn.waiting
            counts = {k: counts[k] + v for k, v in pruning_counts(self.agent.static, turn.state, stepped).items()}
        return AgentPolicyState(turn.state, counts), turn.actions

    def stats(self, state: AgentPolicyState) -> dict:
        """Per-row pruning counts (int32 [B], see `pruning_counts`), or {} without pruning."""
        return dict(state.pruning) if self.needs_depth else {}

    def prefill_tokens(self, state: AgentPolicyState) -> PrefillTokens:
        return state.agent.prefill_tokens


PRUNING_COUNTS = ("memory_tokens", "memory_kept", "visual_tokens", "visual_kept")


def pruning_counts(st, agent_state, stepped: jax.Array) -> dict:
    """What pruning kept of the window's context after this turn, for the rows that took it (int32 [B] each):
    memory_tokens / memory_kept over the memory frames at window starts with memory (the paper's Prune-Mem
    share, docs/streamvln_facts.md, "Voxel pruning"), visual_tokens / visual_kept over the memory and streaming frames
    the context holds at every turn (Prune-All's share of visual tokens). Recomputes the agent's own keep mask
    (`context_keep`) from the context's voxel map."""
    from streamvln_jax.agent.context import context_keep

    m, w, tpf = st.agent.memory_frames, st.agent.window_turns, st.tpf
    turn = agent_state.turn - 1  # the turn just taken
    in_window = turn % w
    has_memory = turn - in_window > 0
    frame = jnp.arange(m + w)[None, :]
    present = jnp.where(frame < m, has_memory[:, None], frame - m <= in_window[:, None]) & stepped[:, None]
    kept = context_keep(st, agent_state.context_voxels).sum(axis=2) * present  # [B, frames]
    window_start = stepped & has_memory & (in_window == 0)
    count = lambda x: x.astype(jnp.int32)  # noqa: E731
    return {"memory_tokens": count(window_start * m * tpf),
            "memory_kept": count(jnp.where(window_start, kept[:, :m].sum(axis=1), 0)),
            "visual_tokens": count(present.sum(axis=1) * tpf),
            "visual_kept": count(kept.sum(axis=1))}


# ------------------------------------------------------------------------------------------------ imperative


class ImperativeOracle:
    """Queries `GridEnv.oracle_action` (the greedy follower, radius from the env) before every step."""

    def __init__(self, actions_per_turn: int = DEFAULT_ACTIONS_PER_TURN):
        self.actions_per_turn = actions_per_turn

    def begin(self, env, episode, seed: int) -> None:
        pass

    def play_turn(self, env, obs, turn: int) -> tuple[dict, list]:
        done = []
        for _ in range(self.actions_per_turn):
            if env.episode_over:
                break
            action = env.oracle_action("greedy")
            obs = env.step(action)
            done.append(action)
        return obs, done

    def stats(self) -> dict:
        return {}


def play_actions(env, obs, actions) -> tuple[dict, list]:
    """Executes a turn's actions until -1 or the end of the episode."""
    done = []
    for action in actions:
        if action < 0 or env.episode_over:
            break
        obs = env.step(int(action))
        done.append(int(action))
    return obs, done


class ImperativeRandom:
    def __init__(self, actions_per_turn: int = DEFAULT_ACTIONS_PER_TURN):
        self._actions = jax.jit(random_actions, static_argnums=2)
        self._length = actions_per_turn
        self._seed = 0

    def begin(self, env, episode, seed: int) -> None:
        self._seed = seed

    def play_turn(self, env, obs, turn: int):
        actions = np.asarray(self._actions(jnp.uint32(self._seed), jnp.int32(turn), self._length))
        return play_actions(env, obs, actions)

    def stats(self) -> dict:
        return {}


class ImperativeAgent:
    """A batch-1 StreamingAgent driven one turn at a time from the env's observation: the RGB frame, and with
    pruning the depth (in metres, `observation_geometry`), the camera pose from `agent_pose` and the intrinsics of the
    rendered frame, as the jitted rollout computes them."""

    def __init__(self, agent):
        if agent.batch_size != 1:
            raise ValueError("ImperativeAgent needs a StreamingAgent with batch_size=1")
        self.agent = agent
        self._state = None
        self._counts: dict = {}
        self._count = jax.jit(pruning_counts, static_argnums=0)

    @property
    def needs_depth(self) -> bool:
        return self.agent.static.agent.pruning != "none"

    def begin(self, env, episode, seed: int) -> None:
        self._state = self.agent.reset([episode.instruction])
        self._counts = {key: 0 for key in PRUNING_COUNTS} if self.needs_depth else {}

    def play_turn(self, env, obs, turn: int):
        if not self.needs_depth:
            self._state, actions = self.agent.act(self._state, obs["rgb"][None])
            return play_actions(env, obs, actions[0])
        stepped = np.asarray(self._state.active)
        geometry = observation_geometry(env, obs)
        self._state, actions = self.agent.act(self._state, obs["rgb"][None], *(g[None] for g in geometry))
        for key, value in self._count(self.agent.static, self._state, stepped).items():
            self._counts[key] += int(value[0])
        return play_actions(env, obs, actions[0])

    def stats(self) -> dict:
        """The episode's pruning counts so far (as `AgentPolicy.stats`), {} without pruning."""
        return dict(self._counts)


def observation_geometry(env, obs) -> tuple:
    """(depth [H, W] metres, pose [4, 4], intrinsics [4, 4]), float32, from a GridEnv and its observation
    (obs depth normalised over [min_depth, max_depth], as habitat's normalize_depth,
    docs/streamvln_facts.md, "Camera, pose and intrinsics", "Depth sensor")."""
    from streamvln_jax.sim.core import depth_metres
    from streamvln_jax.sim.geometry import camera_to_world, intrinsics_matrix, quaternion_to_yaw

    params = env.params
    position, rotation = env.agent_pose()
    depth = depth_metres(params, np.asarray(obs["depth"], np.float32)[..., 0])
    pose = np.asarray(camera_to_world(position, np.float32(quaternion_to_yaw(rotation)), params.camera_height))
    return depth, pose.astype(np.float32), intrinsics_matrix(params)

"""One collected trajectory (docs/streamvln_facts.md, "Trajectory data"): every step labelled with the expert's
action (the waypoint oracle, docs/streamvln_facts.md, "Oracle follower": reference_path[k] at radius 0.5, 0.25 at
the last point); with DAgger a turn is driven by the policy; with noise an unrecorded perturbation comes first."""

from __future__ import annotations

import dataclasses
import functools
from typing import Optional

import numpy as np

MAX_ACTIONS = 498  # docs/streamvln_facts.md, "Trajectory data": the generator skips episodes with more actions
NOISE_ACTIONS = (1, 2, 3)  # FORWARD, LEFT, RIGHT: a perturbation repeats one 4 times (1 m ahead or a 60 degree turn)


@dataclasses.dataclass
class CollectStats:
    written: int = 0
    skipped_long: int = 0  # over MAX_ACTIONS, or the expert never stopped within the step limit
    already_done: int = 0  # in the folder's collection log or annotations.json before this run (not redone)
    kept: int = 0  # of those, records of annotations.json that no collection log holds (kept as they are)
    policy_turns: int = 0  # turns (4 actions) driven by the policy (DAgger)
    expert_turns: int = 0  # turns driven by the expert
    perturbations: int = 0  # unrecorded random perturbations (--noise)


@dataclasses.dataclass
class Trajectory:
    """A collected episode: one frame per stored step, L of them."""

    rgb: list  # uint8 [H, W, 3] each
    depth: list  # float32 [H, W] metres each
    poses: np.ndarray  # float32 [L, 4, 4] camera-to-world
    actions: list  # [-1, l_0 .. l_{L-2}]: the expert's label of each frame before it (the final STOP not stored)


class Stepper:
    """GridWorld-CE's jitted reset / step / waypoint oracle / camera pose for one episode at a time. The jitted
    functions are module-level, so a second collection in the same process does not compile again."""

    def __init__(self, sim_params):
        self.sim_params = sim_params
        jitted = _jitted()
        self.reset = lambda scene, arrays: jitted["reset"](sim_params, scene, arrays)
        self.step = lambda scene, arrays, state, action: jitted["step"](sim_params, scene, arrays, state, action)
        self.expert = lambda s, e, st, o: jitted["expert"](sim_params, s, e, st, o, "waypoint")
        self.pose = lambda st: jitted["pose"](st.position, st.yaw, sim_params.camera_height)


@functools.lru_cache(maxsize=None)
def _jitted() -> dict:
    import jax

    from streamvln_jax.sim import core, geometry, oracle

    return dict(reset=jax.jit(core.reset, static_argnums=0), step=jax.jit(core.step, static_argnums=0),
                expert=jax.jit(oracle.oracle_action, static_argnums=(0, 5)),
                pose=jax.jit(geometry.camera_to_world, static_argnums=2))


def collect_episode(stepper: Stepper, scene, arrays, episode, policy=None, beta: float = 1.0, rng=None,
                    stats: CollectStats | None = None, noise: float = 0.0) -> Optional[Trajectory]:
    """One trajectory, or None when the expert does not STOP within the step limit or needs more than
    MAX_ACTIONS actions.

    Every step is labelled with the expert's action; a turn is driven by `policy` (an `eval.policies.AgentPolicy`,
    its agent at batch 1) with probability 1-beta, except that the policy's STOP (or no action) is replaced by the
    expert's action, and the episode ends when the expert says STOP, so the final (unstored) STOP is the
    expert's (docs/streamvln_facts.md, "Trajectory data"). With probability `noise`, before each turn but the
    first, one random action of NOISE_ACTIONS is executed four times and not recorded: every stored label is
    still the expert's action at its frame, and the turn after a perturbation is the expert's recovery
    (recording the perturbation would label the unseen states within it)."""
    from streamvln_jax.sim import core, oracle

    sim_params = stepper.sim_params
    state, obs = stepper.reset(scene, arrays)
    ostate = oracle.init_oracle_state(arrays)
    agent = policy.agent if policy is not None else None
    agent_state = agent.reset([episode.instruction]) if agent is not None else None
    rgb, depth, poses, labels = [], [], [], []
    turn_actions = None
    for t in range(sim_params.max_steps):
        if t and t % 4 == 0 and noise > 0 and rng.random() < noise:
            action = NOISE_ACTIONS[rng.integers(len(NOISE_ACTIONS))]
            for _ in range(4):
                state, obs, _ = stepper.step(scene, arrays, state, action)
            if stats is not None:
                stats.perturbations += 1
        rgb.append(np.asarray(obs["rgb"]))
        depth.append(core.depth_metres(sim_params, np.asarray(obs["depth"], np.float32)[..., 0]))
        poses.append(np.asarray(stepper.pose(state), np.float32))
        if t % 4 == 0:
            expert_drives = agent is None or rng.random() < beta
            if agent is not None:  # the agent sees every turn's frame, so its streaming context stays whole
                geometry = frame_geometry(sim_params, depth, poses) if policy.needs_depth else ()
                agent_state, turn_actions = agent.act(agent_state, rgb[-1][None], *geometry)
                turn_actions = turn_actions[0]
            if stats is not None:
                stats.expert_turns += int(expert_drives)
                stats.policy_turns += int(not expert_drives)
        label, ostate = stepper.expert(scene, arrays, state, ostate)
        label = int(label)
        if label == 0:
            if len(labels) + 1 > MAX_ACTIONS:
                return None
            return Trajectory(rgb, depth, np.stack(poses), [-1] + labels)
        labels.append(label)
        action = label if expert_drives else int(turn_actions[t % 4])
        if action <= 0:
            action = label
        state, obs, _ = stepper.step(scene, arrays, state, action)
    return None


def frame_geometry(sim_params, depth: list, poses: list) -> tuple:
    """(depth [1, H, W] metres, pose [1, 4, 4], intrinsics [1, 4, 4]) of the latest frame, for a policy that
    prunes by voxels (docs/streamvln_facts.md, "Camera, pose and intrinsics": float32)."""
    from streamvln_jax.sim.geometry import intrinsics_matrix

    return depth[-1][None], poses[-1][None], intrinsics_matrix(sim_params)[None]

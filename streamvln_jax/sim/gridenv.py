"""An imperative, Habitat-Env-like wrapper of the functional core (docs/streamvln_facts.md, "GridWorld-CE design"):
reset / step / episode_over / get_metrics, with the trajectory recorded for the metrics."""

from __future__ import annotations

import os
from typing import Sequence

import jax
import numpy as np

from streamvln_jax.errors import UserError
from streamvln_jax.sim import core, geometry, oracle
from streamvln_jax.sim.geodesic import UNREACHABLE, distance_field, geodesic_lookup_np, grid_graph
from streamvln_jax.sim.scene import Scene, load_scene, pad_scene, with_agent_radius
from streamvln_jax.vlnce.metrics import episode_metrics


class GridEnv:
    """`GridEnv(episodes, scenes_dir_or_scenes, params)`. `scenes` is a directory holding `<scene_id>` files or a
    dict {scene_id: Scene}. Scenes are padded to a common grid so the jitted step compiles once per size, and
    their navigable grid is computed for `params.agent_radius` when first used."""

    def __init__(self, episodes: Sequence, scenes, params=None, oracle_radius: float = 0.25):
        self.episodes = list(episodes)
        self.params = core.EnvParams.from_config(params)
        self.oracle_radius = oracle_radius
        self._scenes_dir = None if isinstance(scenes, dict) else os.fspath(scenes)
        self._given = dict(scenes) if isinstance(scenes, dict) else {}
        self._scenes: dict = {}
        self._graphs: dict = {}
        self._grid = None
        self._index = -1
        self.current_episode = None
        self._reset = jax.jit(core.reset, static_argnums=0)
        self._step = jax.jit(core.step, static_argnums=0)
        self._oracle = jax.jit(oracle.oracle_action, static_argnums=(0, 5, 6))

    # -- scenes ---------------------------------------------------------------------------------------------
    def _scene(self, scene_id: str) -> Scene:
        if scene_id not in self._scenes:
            if scene_id in self._given:
                scene = self._given[scene_id]
            elif self._scenes_dir is None:
                raise UserError(f"scene {scene_id!r} is not among the scenes given to GridEnv")
            else:
                scene = load_scene(os.path.join(self._scenes_dir, scene_id))
            self._scenes[scene_id] = with_agent_radius(scene, self.params.agent_radius)
        scene = self._scenes[scene_id]
        shape = np.asarray(scene.height).shape
        if self._grid is None or shape[0] > self._grid[0] or shape[1] > self._grid[1]:
            self._grid = tuple(-(-max(a, b) // 64) * 64 for a, b in zip(shape, self._grid or shape))
        if shape != self._grid:
            scene = pad_scene(scene, self._grid)
            self._scenes[scene_id] = scene
        return scene

    # -- protocol -------------------------------------------------------------------------------------------
    def reset(self, episode=None) -> dict:
        if episode is None:
            self._index = (self._index + 1) % len(self.episodes)
            episode = self.episodes[self._index]
        self.current_episode = episode
        scene = self._scene(episode.scene_id)
        if episode.scene_id not in self._graphs:
            self._graphs[episode.scene_id] = grid_graph(np.asarray(scene.navigable), float(scene.res))
        self._scene_np = scene
        self._scene_dev = core.to_device(scene)
        arrays = core.episode_arrays(scene, episode, graph=self._graphs[episode.scene_id])
        self._episode_np = arrays
        self._episode_dev = core.to_device(arrays)
        self._state, obs = self._reset(self.params, self._scene_dev, self._episode_dev)
        self._oracle_state = oracle.init_oracle_state(self._episode_dev)
        self._positions = [np.asarray(self._state.position)]
        self._geodesic = [self._distance(self._state.position)]
        self._stopped = False
        return self._numpy_obs(obs, episode)

    def step(self, action: int) -> dict:
        if self.current_episode is None:
            raise RuntimeError("GridEnv.step before reset")
        if self.episode_over:
            raise RuntimeError("GridEnv.step after the episode is over (habitat asserts here too); call reset")
        action = int(action)
        if action not in (0, 1, 2, 3):
            raise ValueError(f"action must be 0 STOP, 1 FORWARD, 2 LEFT or 3 RIGHT, got {action}")
        self._state, obs, info = self._step(self.params, self._scene_dev, self._episode_dev, self._state, action)
        self._positions.append(np.asarray(info["position"]))
        self._geodesic.append(float(info["distance_to_goal"]))
        self._stopped = bool(info["stopped"])
        return self._numpy_obs(obs, self.current_episode)

    @property
    def episode_over(self) -> bool:
        return self.current_episode is not None and bool(self._state.done)

    @property
    def previous_step_collided(self) -> bool:
        return bool(self._state.collided)

    def get_metrics(self) -> dict:

        episode = self.current_episode
        return episode_metrics(
            np.stack(self._positions), np.asarray(self._geodesic), self._stopped,
            episode.gt_locations, self.params.success_distance,
        )

    def agent_pose(self):
        position = np.asarray(self._state.position, np.float32)
        return position, np.asarray(geometry.yaw_to_quaternion(self._state.yaw), np.float32)

    def geodesic_distance(self, a, b) -> float:
        """Geodesic (m) between two world points in the current scene; UNREACHABLE across islands."""
        scene = self._scene_np
        graph = self._graphs[self.current_episode.scene_id]
        field = distance_field(scene.navigable, scene.origin, scene.res, (b[0], b[2]), graph=graph)
        return float(geodesic_lookup_np(field, scene.origin, scene.res, (a[0], a[2])))

    def oracle_action(self, mode: str = "greedy") -> int:
        """The greedy geodesic follower's next action toward the goal (mode "waypoint" is available through the
        functional `oracle_action` with waypoint fields)."""
        action, self._oracle_state = self._oracle(
            self.params, self._scene_dev, self._episode_dev, self._state, self._oracle_state, mode, self.oracle_radius
        )
        return int(action)

    def close(self) -> None:
        self._scenes.clear()
        self._graphs.clear()

    def _numpy_obs(self, obs: dict, episode) -> dict:
        out = {k: np.asarray(v) for k, v in obs.items()}
        out["instruction"] = {"text": episode.instruction, "tokens": list(episode.instruction_tokens),
                              "trajectory_id": episode.trajectory_id}
        return out

    def _distance(self, position) -> float:
        return float(core.distance_to_goal(self._scene_dev, self._episode_dev, position))


__all__ = ["GridEnv", "UNREACHABLE"]

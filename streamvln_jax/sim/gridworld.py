"""GridWorld-CE as a `protocols.Simulator`: `GridWorld()` over the pure functions of `sim.core`, and the
`SceneStore` of a run (its scenes padded to one grid)."""

from __future__ import annotations

import dataclasses
import os
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from streamvln_jax.errors import UserError
from streamvln_jax.sim import core
from streamvln_jax.sim.geodesic import grid_graph
from streamvln_jax.sim.geometry import camera_to_world, intrinsics_matrix
from streamvln_jax.sim.scene import AGENT_RADIUS, Scene, load_scene, pad_scene, with_agent_radius

GRID_MULTIPLE = 64  # grids are padded up to a multiple of this, so nearby scene sizes share an executable


class SceneStore:
    """Scenes of a run, loaded once, navigable for `agent_radius` (sim.agent_radius) and padded to one grid shape
    (the largest, rounded up to GRID_MULTIPLE); caches each scene's grid graph for the distance fields."""

    def __init__(self, scenes_dir: str, scene_ids: Sequence[str], agent_radius: float = AGENT_RADIUS):
        self.scenes_dir = os.fspath(scenes_dir)
        raw = {sid: with_agent_radius(load_scene(os.path.join(self.scenes_dir, sid)), agent_radius)
               for sid in sorted(set(scene_ids))}
        if not raw:
            raise UserError(f"{self.scenes_dir}: no scenes requested")
        shapes = [np.asarray(s.height).shape for s in raw.values()]
        self.grid = tuple(-(-max(s[k] for s in shapes) // GRID_MULTIPLE) * GRID_MULTIPLE for k in (0, 1))
        self.scenes = {sid: pad_scene(s, self.grid) for sid, s in raw.items()}
        self._graphs: dict = {}

    def __getitem__(self, scene_id: str) -> Scene:
        return self.scenes[scene_id]

    def graph(self, scene_id: str):
        if scene_id not in self._graphs:
            scene = self.scenes[scene_id]
            self._graphs[scene_id] = grid_graph(np.asarray(scene.navigable), float(scene.res))
        return self._graphs[scene_id]

    def episode_arrays(self, episode, waypoint_fields: bool = False) -> core.EpisodeArrays:
        scene = self.scenes[episode.scene_id]
        return core.episode_arrays(scene, episode, waypoint_fields=waypoint_fields, graph=self.graph(episode.scene_id))


@dataclasses.dataclass(frozen=True)
class GridWorld:
    """GridWorld-CE (docs/streamvln_facts.md, "GridWorld-CE design"); `sim_params` is a `core.EnvParams`. Its
    reset and step never render (the rollouts render once per turn, with `render`)."""

    def params_from_config(self, config, render_size: int | None = None) -> core.EnvParams:
        if render_size is None:
            return core.EnvParams.from_config(config.sim, render=False)
        return core.EnvParams.from_config(config.sim, height=render_size, width=render_size, render=True)

    def scene_store(self, sim_params: core.EnvParams, scenes_dir: str, scene_ids: Sequence[str]) -> SceneStore:
        return SceneStore(scenes_dir, scene_ids, sim_params.agent_radius)

    def reset(self, sim_params: core.EnvParams, scene, episode) -> core.State:
        return core.reset(dataclasses.replace(sim_params, render=False), scene, episode)[0]

    def step(self, sim_params: core.EnvParams, scene, episode, state: core.State, action) -> core.State:
        return core.step(dataclasses.replace(sim_params, render=False), scene, episode, state, action)[0]

    def render(self, sim_params: core.EnvParams, scene, state: core.State):
        return core.render(sim_params, scene, state.position, state.yaw)

    def observation_spec(self, sim_params: core.EnvParams) -> dict:
        h, w = sim_params.height, sim_params.width
        return {"rgb": jax.ShapeDtypeStruct((h, w, 3), jnp.uint8),
                "depth": jax.ShapeDtypeStruct((h, w, 1), jnp.float32)}

    def distance_to_goal(self, scene, episode: core.EpisodeArrays, position):
        return core.distance_to_goal(scene, episode, position)

    def camera_pose(self, sim_params: core.EnvParams, state: core.State):
        return camera_to_world(state.position, state.yaw, sim_params.camera_height)

    def intrinsics(self, sim_params: core.EnvParams):
        return intrinsics_matrix(sim_params)

    def top_down(self, scene, episode, states):
        return {"grid": np.asarray(scene.navigable), "origin_xz": np.asarray(scene.origin), "res": float(scene.res),
                "reference_path": np.asarray(episode.reference_path), "goal": np.asarray(episode.goal_position),
                "agent_path": np.stack([np.asarray(s.position) for s in states]),
                "headings": np.asarray([float(s.yaw) for s in states])}

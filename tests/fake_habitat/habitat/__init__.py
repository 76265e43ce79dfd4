"""Fake habitat-lab 0.2.4 for the tests that run under Python 3.11, where the real habitat-lab cannot run.

habitat-lab 0.2.4 does not import on Python 3.11 (a dataclass with a mutable default in its structured
configs), and the policy server's JAX stack needs Python >= 3.11, so tests/test_worker.py, which runs the worker
against the real server in one process, goes through this package. Everything else about the worker is tested
against the real habitat-lab under Python 3.9 (tests/test_worker_habitat.py with tests/habitat_stub); what this
fake implements was checked there: a flat, wall-free world.

Implemented: Env(config=...), .episodes, .current_episode (get/set), .reset(), .step(int | {"action": int}),
.episode_over, .get_metrics(), .sim.get_agent_state() -> (.position float32[3], .rotation quaternion with
.w .x .y .z), ._config, .close(); the R2RVLN-v1 dataset loader; the DistanceToGoal (POINT), Success and SPL
measures. Action ids: 0 STOP, 1 MOVE_FORWARD, 2 TURN_LEFT, 3 TURN_RIGHT.
"""

import gzip
import json
import math
import os

import numpy as np

from habitat.config import read_write  # noqa: F401  (habitat re-exports it)

__version__ = "0.2.4"

STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT = 0, 1, 2, 3
DEFAULT_SCENE_PATH_PREFIX = "data/scene_datasets/"
# attrs fields of habitat's Episode, NavigationEpisode and VLNEpisode; VLNEpisode(**raw) rejects other keys.
_EPISODE_FIELDS = ("episode_id", "scene_id", "scene_dataset_config", "additional_obj_config_paths",
                   "start_position", "start_rotation", "info", "goals", "start_room", "shortest_paths",
                   "reference_path", "instruction", "trajectory_id")
_NOT_NONE = ("episode_id", "scene_id", "start_position", "start_rotation", "goals", "reference_path",
             "instruction", "trajectory_id")  # validator order: Episode's, then goals, then VLNEpisode's


class quaternion:  # noqa: N801  (numpy-quaternion's class name)
    def __init__(self, w, x, y, z):
        self.w, self.x, self.y, self.z = float(w), float(x), float(y), float(z)

    def __repr__(self):
        return f"quaternion({self.w}, {self.x}, {self.y}, {self.z})"


class AgentState:
    def __init__(self, position, rotation):
        self.position = np.asarray(position, np.float32)
        self.rotation = rotation


class Episode:
    """VLNEpisode: attributes named as the file's keys; goals are NavigationGoal-like objects."""

    def __init__(self, **raw):
        unknown = sorted(set(raw) - set(_EPISODE_FIELDS))
        if unknown:
            raise TypeError(f"__init__() got an unexpected keyword argument '{unknown[0]}'")
        for name in _NOT_NONE:
            if raw.get(name) is None:
                raise ValueError(f"Argument '{name}' must be set")
        for name in _EPISODE_FIELDS:
            setattr(self, name, raw.get(name))


class Goal:
    def __init__(self, position, radius=None):
        self.position, self.radius = position, radius


class InstructionData:
    def __init__(self, instruction_text, instruction_tokens=None):
        self.instruction_text, self.instruction_tokens = instruction_text, instruction_tokens


def _load_r2r(dataset) -> list:
    """habitat.datasets.vln.r2r_vln_dataset.VLNDatasetV1 ("R2RVLN-v1")."""
    with gzip.open(dataset.data_path.format(split=dataset.split), "rt") as handle:
        data = json.loads(handle.read())
    data["instruction_vocab"]["word_list"]  # noqa: B018  (VocabDict(word_list=...): KeyError without it)
    episodes = []
    for raw in data["episodes"]:
        episode = Episode(**raw)
        if dataset.scenes_dir is not None:
            scene = episode.scene_id
            if scene.startswith(DEFAULT_SCENE_PATH_PREFIX):
                scene = scene[len(DEFAULT_SCENE_PATH_PREFIX):]
            episode.scene_id = os.path.join(dataset.scenes_dir, scene)
        episode.instruction = InstructionData(**episode.instruction)
        episode.goals = [Goal(**g) for g in episode.goals]
        episodes.append(episode)
    return episodes


DATASETS = {"R2RVLN-v1": _load_r2r}


def _yaw_quaternion(q: quaternion, degrees: float) -> quaternion:
    """q * rotation of `degrees` about +y (a turn in the agent's frame; positive turns left)."""
    half = math.radians(degrees) / 2.0
    c, s = math.cos(half), math.sin(half)
    return quaternion(q.w * c - q.y * s, q.x * c - q.z * s, q.y * c + q.w * s, q.z * c + q.x * s)


def _rotate(q: quaternion, v) -> np.ndarray:
    u = np.array([q.x, q.y, q.z])
    v = np.asarray(v, np.float64)
    return v + 2.0 * np.cross(u, np.cross(u, v) + q.w * v)


class Simulator:
    def __init__(self):
        self.state = AgentState([0.0, 0.0, 0.0], quaternion(1, 0, 0, 0))

    def get_agent_state(self, agent_id: int = 0) -> AgentState:
        return AgentState(self.state.position.copy(), quaternion(self.state.rotation.w, self.state.rotation.x,
                                                                  self.state.rotation.y, self.state.rotation.z))

    def geodesic_distance(self, position_a, position_b, episode=None) -> float:
        """No obstacles: the shortest path is the straight line (to the nearest of several targets)."""
        targets = np.asarray(position_b, np.float64).reshape(-1, 3)
        if len(targets) == 0:
            raise ValueError("geodesic_distance needs at least one target position")
        return float(np.linalg.norm(targets - np.asarray(position_a, np.float64), axis=1).min())


class Observations(dict):
    """habitat's Observations is a dict; this one renders each sensor on first access."""

    def __init__(self, render):
        super().__init__()
        self._render = render

    def __getitem__(self, key):
        if not dict.__contains__(self, key):
            dict.update(self, self._render())
        return dict.__getitem__(self, key)


class Env:
    def __init__(self, config, dataset=None):
        hab = self._config = config.habitat  # habitat.Env keeps the `habitat` node
        loader = DATASETS.get(hab.dataset.type)
        assert loader is not None, f"Could not find dataset {hab.dataset.type}"
        scenes = set(hab.dataset.content_scenes)
        self._episodes = [e for e in loader(hab.dataset)
                          if "*" in scenes or os.path.splitext(os.path.basename(e.scene_id))[0] in scenes]
        self._current_episode = None
        self._episode_over = True
        self._closed = False
        self.sim = Simulator()
        self.reset_count = 0

    @property
    def episodes(self):
        return self._episodes

    @property
    def current_episode(self):
        assert self._current_episode is not None
        return self._current_episode

    @current_episode.setter
    def current_episode(self, episode):
        self._current_episode = episode

    @property
    def episode_over(self) -> bool:
        return self._episode_over

    def reset(self) -> Observations:
        assert not self._closed, "the environment is closed"
        if self._current_episode is None:
            self._current_episode = self._episodes[0]
        episode = self._current_episode
        x, y, z, w = episode.start_rotation
        self.sim.state = AgentState(episode.start_position, quaternion(w, x, y, z))
        self._elapsed_steps = 0
        self._stop_called = False
        self._episode_over = False
        self._start = np.asarray(episode.start_position, np.float64)
        self._path_length = 0.0
        self._last = self._start.copy()
        self._start_distance = None
        self._metrics = {}
        self._update_metrics()
        self.reset_count += 1
        return self._observations()

    def step(self, action) -> Observations:
        assert not self._episode_over, "Episode over, call reset before calling step"
        if isinstance(action, dict):
            action = action["action"]
        action = int(action)
        sim = self._config.simulator
        state = self.sim.state
        if action == STOP:
            self._stop_called = True
        elif action == MOVE_FORWARD:
            moved = _rotate(state.rotation, [0.0, 0.0, -sim.forward_step_size])
            state.position = (np.asarray(state.position, np.float64) + moved).astype(np.float32)
        elif action in (TURN_LEFT, TURN_RIGHT):
            state.rotation = _yaw_quaternion(state.rotation, sim.turn_angle if action == TURN_LEFT else -sim.turn_angle)
        else:
            raise KeyError(f"unknown action {action}")
        self._elapsed_steps += 1
        self._episode_over = self._stop_called or (
            self._config.environment.max_episode_steps <= self._elapsed_steps)
        self._update_metrics()
        return self._observations()

    def get_metrics(self) -> dict:
        return dict(self._metrics)

    def close(self) -> None:
        self._closed = True

    # ------------------------------------------------------------------ measures and sensors

    def _update_metrics(self) -> None:
        measurements = self._config.task.measurements
        position = np.asarray(self.sim.state.position, np.float64)
        self._path_length += float(np.linalg.norm(position - self._last))
        self._last = position
        if "distance_to_goal" in measurements:
            distance = self.sim.geodesic_distance(position, [g.position for g in self._current_episode.goals])
            self._metrics["distance_to_goal"] = distance
            if self._start_distance is None:
                self._start_distance = distance
        if "success" in measurements:
            self._metrics["success"] = float(self._stop_called and
                                             self._metrics["distance_to_goal"] < measurements.success.success_distance)
        if "spl" in measurements:
            start = self._start_distance
            self._metrics["spl"] = self._metrics["success"] * start / max(start, self._path_length)

    def _observations(self) -> Observations:
        state = self.sim.get_agent_state()
        return Observations(lambda: self._render(state))

    def _render(self, state: AgentState) -> dict:
        """A pinhole view of a checkerboard floor 1.25 m below the camera: rgb uint8 [H, W, 3] and depth
        float32 [H, W, 1] (planar z-depth normalised over [min_depth, max_depth], the far sky at 1)."""
        sensors = self._config.simulator.agents.main_agent.sim_sensors
        rgb_cfg, depth_cfg = sensors.rgb_sensor, sensors.depth_sensor
        height, width = rgb_cfg.height, rgb_cfg.width
        focal = (width / 2.0) / math.tan(math.radians(rgb_cfg.hfov) / 2.0)
        v, u = np.mgrid[0:height, 0:width].astype(np.float64)
        down = (v - (height - 1) / 2.0) / focal
        camera_height = rgb_cfg.position[1]
        z = np.where(down > 1e-6, camera_height / np.maximum(down, 1e-6), np.inf)  # planar depth to the floor
        rays = np.stack([(u - (width - 1) / 2.0) / focal * z, -down * z, -z], -1)  # agent frame, y up, -z ahead
        floor = np.isfinite(z)
        world = np.zeros_like(rays)
        world[floor] = _rotate_many(state.rotation, rays[floor]) + np.asarray(state.position, np.float64)
        checker = (np.floor(world[..., 0]) + np.floor(world[..., 2])) % 2
        rgb = np.where(floor[..., None], np.where(checker[..., None] > 0, 200, 60), [120, 170, 230])
        low, high = depth_cfg.min_depth, depth_cfg.max_depth
        depth = (np.clip(np.where(floor, z, high), low, high) - low) / (high - low)
        return {"rgb": rgb.astype(np.uint8), "depth": depth[..., None].astype(np.float32),
                "instruction": {"text": self._current_episode.instruction.instruction_text,
                                "tokens": self._current_episode.instruction.instruction_tokens,
                                "trajectory_id": self._current_episode.trajectory_id}}


def _rotate_many(q: quaternion, points: np.ndarray) -> np.ndarray:
    u = np.array([q.x, q.y, q.z])
    return points + 2.0 * np.cross(u, np.cross(u, points) + q.w * points)

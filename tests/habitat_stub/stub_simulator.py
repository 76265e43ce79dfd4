"""A flat-floor simulator registered in real habitat-lab 0.2.4 under the config's default simulator name.

Importing this module (after `import habitat`, with ./habitat_sim and ./magnum on the path) registers
`FlatFloorSim` as `Sim-v0`, replacing habitat-lab's HabitatSim, which needs the real habitat-sim. It implements
the members that habitat.Env, the VLN-v0 task, its actions and the DistanceToGoal / Success / SPL measures call
(docs/streamvln_facts.md, "habitat-lab 0.2.4 without habitat-sim"), with habitat-sim's conventions: y up, the
identity rotation facing -z, a numpy-quaternion rotation, float32 positions, RGBA colour and depth in metres
from the sim, which habitat-lab's own HabitatSimRGBSensor / HabitatSimDepthSensor turn into observations.

The world: an endless floor at the start height, no walls (a forward step always moves the full step, so
sliding is never exercised), a checkerboard texture, a sky beyond max_depth. Geodesic distance is the
straight-line distance to the nearest goal, or infinity between two `island_of` values (a navmesh whose start
and goal lie on disconnected islands). `LOADED_SCENES` lists the scenes the simulator was asked to load, in
order, as habitat-sim would load them: at construction and whenever reconfigure names another scene.
"""

import functools
from typing import Callable, List

import numpy as np
import quaternion
from gym import spaces

from habitat.core.registry import registry
from habitat.core.simulator import AgentState, SensorSuite, Simulator
from habitat.utils.geometry_utils import quaternion_from_coeff, quaternion_rotate_vector

LOADED_SCENES: List[str] = []
# Which navmesh island a point is on; points on different islands are not connected (infinite geodesic).
island_of: Callable[[np.ndarray], int] = lambda point: 0  # noqa: E731
SKY_RGBA = (120, 170, 230, 255)


BLOCK = 4  # the colour image is drawn in BLOCK x BLOCK pixel squares: the tests never look closer, and it is cheap


@functools.lru_cache(maxsize=4)
def _floor_view(height: int, width: int, hfov: float, camera_height: float):
    """What a level pinhole camera `camera_height` above an endless floor sees, the same at every pose: the
    planar depth image (inf above the horizon) and, at every BLOCK-th pixel, the distance of the floor point
    ahead of and to the right of the camera (0 above the horizon) and whether it is floor (computed once)."""
    focal = (width / 2.0) / np.tan(np.radians(hfov) / 2.0)
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    down = (v - (height - 1) / 2.0) / focal
    floor = down > 1e-6
    ahead = np.where(floor, camera_height / np.where(floor, down, 1.0), 0.0)
    right = (u - (width - 1) / 2.0) / focal * ahead
    depth = np.where(floor, ahead, np.inf).astype(np.float32)
    half = BLOCK // 2
    return depth, ahead[half::BLOCK, half::BLOCK], right[half::BLOCK, half::BLOCK], floor[half::BLOCK, half::BLOCK]


def _yaw_quaternion(degrees: float) -> quaternion.quaternion:
    half = np.radians(degrees) / 2.0
    return quaternion.quaternion(np.cos(half), 0.0, np.sin(half), 0.0)


@registry.register_simulator(name="Sim-v0")
class FlatFloorSim(Simulator):
    def __init__(self, config) -> None:
        self.habitat_config = config
        sensors = [registry.get_sensor(c.type)(c) for c in config.agents.main_agent.sim_sensors.values()]
        self._sensor_suite = SensorSuite(sensors)
        self._action_space = spaces.Discrete(4)
        self._scene = config.scene
        LOADED_SCENES.append(config.scene)
        self._position = np.zeros(3, np.float32)
        self._rotation = quaternion.quaternion(1, 0, 0, 0)

    @property
    def sensor_suite(self) -> SensorSuite:
        return self._sensor_suite

    @property
    def action_space(self):
        return self._action_space

    @property
    def forward_vector(self) -> np.ndarray:
        return np.array([0.0, 0.0, -1.0])

    @property
    def up_vector(self) -> np.ndarray:
        return np.array([0.0, 1.0, 0.0])

    def reconfigure(self, config, episode=None) -> None:
        self.habitat_config = config
        if config.scene != self._scene:
            self._scene = config.scene
            LOADED_SCENES.append(config.scene)
        agent = config.agents.main_agent
        if agent.is_set_start_state:
            self._position = np.asarray(agent.start_position, np.float32)
            self._rotation = quaternion_from_coeff(agent.start_rotation)

    def reset(self):
        return self.get_observations_at()

    def step(self, action):
        if action == 1:  # HabitatSimActions.move_forward
            forward = quaternion_rotate_vector(self._rotation, self.forward_vector)
            self._position = (self._position + self.habitat_config.forward_step_size * forward).astype(np.float32)
        elif action in (2, 3):  # turn_left, turn_right: about +y by turn_angle
            angle = self.habitat_config.turn_angle * (1.0 if action == 2 else -1.0)
            self._rotation = self._rotation * _yaw_quaternion(angle)
        else:
            raise ValueError(f"the stub simulator has no action {action!r}")
        return self.get_observations_at()

    def get_agent_state(self, agent_id: int = 0) -> AgentState:
        return AgentState(self._position.copy(), quaternion.quaternion(self._rotation))

    def get_observations_at(self, position=None, rotation=None, keep_agent_at_new_pose=False):
        if position is not None or rotation is not None:
            raise NotImplementedError("the stub simulator renders the agent's own pose only")
        sensors = self.habitat_config.agents.main_agent.sim_sensors
        return self._sensor_suite.get_observations({"rgb": self._render_rgb(sensors.rgb_sensor),
                                                    "depth": self._render_depth(sensors.depth_sensor)})

    def geodesic_distance(self, position_a, position_b, episode=None) -> float:
        targets = np.asarray(position_b, np.float64).reshape(-1, 3)
        start = np.asarray(position_a, np.float64)
        reachable = [t for t in targets if island_of(t) == island_of(start)]
        if not reachable:
            return float("inf")
        return float(np.linalg.norm(np.asarray(reachable) - start, axis=1).min())

    @property
    def previous_step_collided(self) -> bool:
        return False

    def seed(self, seed: int) -> None:
        pass

    def close(self, destroy: bool = True) -> None:
        pass

    # ------------------------------------------------------------------ rendering

    def _render_depth(self, sensor) -> np.ndarray:
        depth = _floor_view(sensor.height, sensor.width, sensor.hfov, sensor.position[1])[0]
        return np.minimum(depth, np.float32(sensor.max_depth + 1.0))  # the sky: beyond any max_depth

    def _render_rgb(self, sensor) -> np.ndarray:
        _, ahead, right, floor = _floor_view(sensor.height, sensor.width, sensor.hfov, sensor.position[1])
        yaw = 2.0 * np.arctan2(self._rotation.y, self._rotation.w)  # rotations are about +y only here
        x = self._position[0] - ahead * np.sin(yaw) + right * np.cos(yaw)  # world x, z of each floor point
        z = self._position[2] - ahead * np.cos(yaw) - right * np.sin(yaw)
        grey = np.where((np.floor(x) + np.floor(z)) % 2 > 0, 200, 60).astype(np.uint8)
        blocks = np.where(floor[..., None], np.stack([grey, grey, grey, np.full_like(grey, 255)], -1),
                          np.array(SKY_RGBA, np.uint8))
        image = blocks.repeat(BLOCK, axis=0).repeat(BLOCK, axis=1)
        return image[:sensor.height, :sensor.width]

"""The functional core of GridWorld-CE: `reset` / `step` as pure JAX functions of fixed shapes
(docs/streamvln_facts.md, "GridWorld-CE design"), so a batch of
episodes steps under `vmap` and a rollout runs under `lax.scan`.

Action ids (docs/streamvln_facts.md, "Actions"): 0 STOP, 1 MOVE_FORWARD, 2 TURN_LEFT, 3 TURN_RIGHT.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from streamvln_jax.config import SimConfig
from streamvln_jax.sim import geometry
from streamvln_jax.sim.geodesic import UNREACHABLE, distance_field, grid_graph
from streamvln_jax.sim.render import render as render_frame
from streamvln_jax.sim.scene import Scene
from streamvln_jax.vlnce.actions import FORWARD, LEFT, RIGHT, STOP  # noqa: F401  (core.STOP etc. are used by callers)

MAX_REF_POINTS = 16  # padded reference-path length (R2R paths have 4-7 viewpoints; ours <= 11)
MAX_GT = 512  # padded gt locations (<= 501: one per step plus the start)
COLLISION_EPS = 1e-5  # docs/streamvln_facts.md, "Habitat settings": collided = |d_actual|^2 + 1e-5 < |d_req|^2


@dataclasses.dataclass(frozen=True)
class EnvParams(SimConfig):
    """Static simulator parameters (hashable: a static argument of jit): a SimConfig plus the collision
    resolution, which is an implementation detail rather than an experiment setting."""

    substeps: int = 10  # forward sub-moves of 2.5 cm for collision and sliding

    @classmethod
    def from_config(cls, config: SimConfig | "EnvParams" | None = None, **overrides) -> "EnvParams":
        if isinstance(config, EnvParams):
            return dataclasses.replace(config, **overrides)
        config = config or SimConfig()
        values = {f.name: getattr(config, f.name) for f in dataclasses.fields(SimConfig)}
        values["squash_from"] = tuple(values["squash_from"])
        values.update(overrides)
        return cls(**values)

    @property
    def turn_radians(self) -> float:
        return math.radians(self.turn_angle)


def as_params(params) -> EnvParams:
    return params if isinstance(params, EnvParams) else EnvParams.from_config(params)


class EpisodeArrays(NamedTuple):
    """One episode, padded to fixed shapes."""

    start_position: jax.Array  # f32 [3]
    start_yaw: jax.Array  # f32 []
    goal: jax.Array  # f32 [3]
    reference_path: jax.Array  # f32 [MAX_REF_POINTS, 3]
    reference_mask: jax.Array  # bool [MAX_REF_POINTS]
    gt_locations: jax.Array  # f32 [MAX_GT, 3]
    gt_mask: jax.Array  # bool [MAX_GT]
    distance_field: jax.Array  # f32 [nx, nz] geodesic to the goal (m), UNREACHABLE off its component
    waypoint_fields: jax.Array  # f32 [MAX_REF_POINTS or 0, nx, nz] geodesic to each reference point


class State(NamedTuple):
    position: jax.Array  # f32 [3] world (x, y, z)
    yaw: jax.Array  # f32 [] in [-pi, pi), derived exactly from the start yaw and `turns`
    turns: jax.Array  # i32 [] net left turns since the start (so turns are exact, with no drift)
    steps: jax.Array  # i32 [] env.step calls so far
    stopped: jax.Array  # bool [] STOP was called
    done: jax.Array  # bool [] STOP or the step limit
    collided: jax.Array  # bool [] the last forward step was blocked (habitat's rule)


# ------------------------------------------------------------------------------------------------------------
# Episode arrays (NumPy, once per episode)


def _pad_points(points, length: int, name: str):
    points = np.asarray(points if points is not None and len(points) else np.zeros((0, 3)), np.float32).reshape(-1, 3)
    if len(points) > length:
        raise ValueError(f"episode_arrays: {name} has {len(points)} points, more than the padded {length}")
    out = np.zeros((length, 3), np.float32)
    out[: len(points)] = points
    mask = np.zeros(length, bool)
    mask[: len(points)] = True
    return out, mask


def episode_arrays(scene: Scene, episode, waypoint_fields: bool = False, graph=None) -> EpisodeArrays:
    """EpisodeArrays of a `vlnce.episodes.Episode` in its scene: the goal distance field (16-neighbour Dijkstra),
    the padded reference path and gt locations, and with `waypoint_fields` one field per reference point (for the
    waypoint oracle)."""
    navigable = np.asarray(scene.navigable)
    graph = grid_graph(navigable, float(scene.res)) if graph is None else graph
    field = lambda p: distance_field(navigable, scene.origin, scene.res, (p[0], p[2]), graph=graph)  # noqa: E731
    reference, reference_mask = _pad_points(episode.reference_path, MAX_REF_POINTS, "reference_path")
    gt, gt_mask = _pad_points(episode.gt_locations, MAX_GT, "gt_locations")
    if waypoint_fields:
        fields = np.full((MAX_REF_POINTS,) + navigable.shape, UNREACHABLE, np.float32)
        for k, point in enumerate(episode.reference_path):
            fields[k] = field(point)
    else:
        fields = np.zeros((0,) + navigable.shape, np.float32)
    return EpisodeArrays(
        start_position=np.asarray(episode.start_position, np.float32),
        start_yaw=np.float32(geometry.quaternion_to_yaw(episode.start_rotation)),
        goal=np.asarray(episode.goal_position, np.float32),
        reference_path=reference,
        reference_mask=reference_mask,
        gt_locations=gt,
        gt_mask=gt_mask,
        distance_field=field(episode.goal_position),
        waypoint_fields=fields,
    )


# ------------------------------------------------------------------------------------------------------------
# Lookups on the grid


def _cell(scene, xz):
    return jnp.floor((xz - scene.origin) / scene.res).astype(jnp.int32)


def is_navigable(scene, xz):
    """Whether the world point (x, z) lies in a navigable cell (outside the grid is not)."""
    ij = _cell(scene, xz)
    nx, nz = scene.navigable.shape
    inside = (ij[0] >= 0) & (ij[0] < nx) & (ij[1] >= 0) & (ij[1] < nz)
    return inside & scene.navigable[jnp.clip(ij[0], 0, nx - 1), jnp.clip(ij[1], 0, nz - 1)]


def geodesic_lookup(field, scene, xz):
    """Bilinear interpolation of a distance field over the valid (reachable) cell centres around (x, z); the
    nearest cell's value (possibly UNREACHABLE) where none is valid."""
    nx, nz = field.shape
    g = (xz - scene.origin) / scene.res - 0.5
    base = jnp.floor(g)
    f = g - base
    i0, j0 = base.astype(jnp.int32)
    corners = jnp.array([[0, 0], [1, 0], [0, 1], [1, 1]])
    ii, jj = i0 + corners[:, 0], j0 + corners[:, 1]
    w = jnp.where(corners[:, 0] == 1, f[0], 1 - f[0]) * jnp.where(corners[:, 1] == 1, f[1], 1 - f[1])
    inside = (ii >= 0) & (ii < nx) & (jj >= 0) & (jj < nz)
    values = field[jnp.clip(ii, 0, nx - 1), jnp.clip(jj, 0, nz - 1)]
    valid = inside & (values < UNREACHABLE / 2)
    wsum = jnp.sum(jnp.where(valid, w, 0.0))
    interp = jnp.sum(jnp.where(valid, w * values, 0.0)) / jnp.maximum(wsum, 1e-12)
    ij = _cell(scene, xz)
    nearest = jnp.where(
        (ij[0] >= 0) & (ij[0] < nx) & (ij[1] >= 0) & (ij[1] < nz),
        field[jnp.clip(ij[0], 0, nx - 1), jnp.clip(ij[1], 0, nz - 1)],
        UNREACHABLE,
    )
    return jnp.where(wsum > 0, interp, nearest)


def obstacle_distance(scene, xz):
    ij = jnp.clip(_cell(scene, xz), 0, jnp.array(scene.navigable.shape) - 1)
    return scene.obstacle_distance[ij[0], ij[1]]


# ------------------------------------------------------------------------------------------------------------
# Motion


def try_step(params: EnvParams, scene, start_xz, end_xz):
    """Habitat's step filter on the grid (docs/streamvln_facts.md, "Habitat settings", "GridWorld-CE design"): the move
    is cut into `substeps`; a blocked sub-move slides along its x-only or z-only component (the longer one that is free;
    exact for axis-aligned walls, like Detour's moveAlongSurface), or with allow_sliding=False the agent stops at the
    first blocked sub-move (try_step_no_sliding)."""
    delta = (end_xz - start_xz) / params.substeps

    def sub_move(carry, _):
        p, blocked = carry
        full = p + delta
        only_x = p + jnp.stack([delta[0], 0.0])
        only_z = p + jnp.stack([0.0, delta[1]])
        ok_full, ok_x, ok_z = is_navigable(scene, full), is_navigable(scene, only_x), is_navigable(scene, only_z)
        if params.allow_sliding:
            prefer_x = jnp.abs(delta[0]) >= jnp.abs(delta[1])
            slide = jnp.where(ok_x & (prefer_x | ~ok_z), only_x, jnp.where(ok_z, only_z, p))
            return (jnp.where(ok_full, full, slide), blocked), None
        blocked = blocked | ~ok_full
        return (jnp.where(blocked, p, full), blocked), None

    (end, _), _ = jax.lax.scan(sub_move, (start_xz, jnp.array(False)), None, length=params.substeps)
    return end


def _move(params: EnvParams, scene, state: State, action, start_yaw):
    """Position, turns and collided flag after one action (ignoring `done`)."""
    xz = jnp.stack([state.position[0], state.position[2]])
    requested = xz + params.forward_step * geometry.forward_xz(state.yaw)
    moved = try_step(params, scene, xz, requested)
    is_forward = action == FORWARD
    new_xz = jnp.where(is_forward, moved, xz)
    actual = jnp.sum((new_xz - xz) ** 2)
    collided = is_forward & (actual + COLLISION_EPS < params.forward_step**2)
    turns = state.turns + jnp.where(action == LEFT, 1, 0) - jnp.where(action == RIGHT, 1, 0)
    position = jnp.stack([new_xz[0], state.position[1], new_xz[1]])
    return position, turns, collided


def yaw_from_turns(params: EnvParams, start_yaw, turns):
    return geometry.wrap_angle(start_yaw + turns.astype(jnp.float32) * jnp.float32(params.turn_radians))


# ------------------------------------------------------------------------------------------------------------
# Observations and the API


def normalise_depth(params: EnvParams, metres):
    """Depth in metres clipped to [min_depth, max_depth] -> [0, 1], as habitat's depth sensor with normalize_depth
    (docs/streamvln_facts.md, "Depth sensor")."""
    return (metres - params.min_depth) / (params.max_depth - params.min_depth)


def depth_metres(params: EnvParams, normalised):
    """The inverse of `normalise_depth`: an observation's depth [0, 1] -> metres in [min_depth, max_depth]
    (of the input's float type)."""
    return normalised * np.float32(params.max_depth - params.min_depth) + np.float32(params.min_depth)


def observe(params: EnvParams, scene, episode: EpisodeArrays, state: State) -> dict:
    """Habitat-shaped observations: rgb uint8 [H, W, 3], depth [H, W, 1] in [0, 1] (`normalise_depth`), gps (2,),
    compass (1,). Without rendering, only gps and compass."""
    obs = {
        "gps": geometry.gps(state.position, episode.start_position, episode.start_yaw),
        "compass": geometry.compass(state.yaw, episode.start_yaw),
    }
    if params.render:
        rgb, depth = render_frame(params, scene, state.position, state.yaw)
        obs["rgb"] = rgb
        obs["depth"] = normalise_depth(params, depth)
    return obs


def distance_to_goal(scene, episode: EpisodeArrays, position):
    """Geodesic (m) to the goal; inf where the goal is on another island, as habitat's (the metrics then count the
    episode as unreachable instead of averaging the field's sentinel into NE)."""
    d = geodesic_lookup(episode.distance_field, scene, jnp.stack([position[0], position[2]]))
    return jnp.where(d < UNREACHABLE / 2, d, jnp.inf)


def _info(scene, episode, state: State) -> dict:
    return {
        "position": state.position,
        "yaw": state.yaw,
        "distance_to_goal": distance_to_goal(scene, episode, state.position),
        "collided": state.collided,
        "stopped": state.stopped,
        "done": state.done,
        "steps": state.steps,
    }


def reset(params, scene, episode: EpisodeArrays):
    """(state, obs) at the episode start."""
    params = as_params(params)
    start_yaw = jnp.asarray(episode.start_yaw, jnp.float32)
    state = State(
        position=jnp.asarray(episode.start_position, jnp.float32),
        yaw=geometry.wrap_angle(start_yaw),
        turns=jnp.int32(0),
        steps=jnp.int32(0),
        stopped=jnp.array(False),
        done=jnp.array(False),
        collided=jnp.array(False),
    )
    return state, observe(params, scene, episode, state)


def step(params, scene, episode: EpisodeArrays, state: State, action):
    """(state, obs, info) after `action`. Stepping a done state is a no-op (the state is returned unchanged)."""
    params = as_params(params)
    action = jnp.asarray(action, jnp.int32)
    position, turns, collided = _move(params, scene, state, action, episode.start_yaw)
    steps = state.steps + 1
    stopped = action == STOP
    moved = State(
        position=position,
        yaw=yaw_from_turns(params, jnp.asarray(episode.start_yaw, jnp.float32), turns),
        turns=turns,
        steps=steps,
        stopped=stopped,
        done=stopped | (steps >= params.max_steps),
        collided=collided,
    )
    new_state = jax.tree.map(lambda new, old: jnp.where(state.done, old, new), moved, state)
    return new_state, observe(params, scene, episode, new_state), _info(scene, episode, new_state)


def render(params, scene, position, yaw):
    """(rgb uint8 [H, W, 3], depth in metres f32 [H, W, 1]) from a pose."""
    return render_frame(as_params(params), scene, jnp.asarray(position, jnp.float32), jnp.asarray(yaw, jnp.float32))


def to_device(tree):
    """NumPy pytree (Scene, EpisodeArrays) -> jax arrays."""
    return jax.tree.map(jnp.asarray, tree)

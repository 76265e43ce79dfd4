"""Expert policies over distance fields, jit- and vmap-compatible
(docs/streamvln_facts.md, "Oracle follower", "GridWorld-CE design").

`greedy`: a port of habitat-sim's GreedyGeodesicFollower. Primitives [LEFT]*n + [FORWARD] and [RIGHT]*n + [FORWARD]
(turns below 180 degrees) are scored by simulating the forward move:
    reward = (geo_before - geo_after) / step - 0.0125 n - 0.25 collided - 0.05 [obstacle distance after < 0.2 m],
the first primitive scoring above 0.99 wins (the early exit), else the best; STOP once geo < goal_radius (or when
the goal is unreachable: habitat's error -> STOP). After 16 alternating LEFT/RIGHT actions it commits to the whole
best primitive (the thrashing fix).

`waypoint`: the same follower aimed at reference_path[k] with radius 0.5, advancing k when inside it, and radius
0.25 at the last point (StreamVLN's DAgger, docs/streamvln_facts.md, "Oracle follower").
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from streamvln_jax.sim import core, geometry
from streamvln_jax.sim.geodesic import UNREACHABLE

THRASH_LIMIT = 16
WAYPOINT_RADIUS = 0.5
FINAL_RADIUS = 0.25


class OracleState(NamedTuple):
    last_action: jax.Array  # i32, -1 before the first action
    alternations: jax.Array  # i32 consecutive LEFT/RIGHT alternations
    plan_turn: jax.Array  # i32 LEFT / RIGHT of a committed primitive, 0 none
    plan_turns_left: jax.Array  # i32 turns still to do in the committed primitive
    plan_forward: jax.Array  # bool the committed primitive still has its FORWARD
    waypoint: jax.Array  # i32 index into reference_path (waypoint mode)


def init_oracle_state(episode: core.EpisodeArrays | None = None) -> OracleState:
    """Fresh follower state; in waypoint mode the first target is reference_path[1] (index 0 is the start)."""
    first = 0
    if episode is not None:
        first = jnp.minimum(1, jnp.sum(jnp.asarray(episode.reference_mask)) - 1).astype(jnp.int32)
    return OracleState(
        last_action=jnp.int32(-1),
        alternations=jnp.int32(0),
        plan_turn=jnp.int32(0),
        plan_turns_left=jnp.int32(0),
        plan_forward=jnp.array(False),
        waypoint=jnp.asarray(first, jnp.int32),
    )


def _primitives(params):
    """(direction, n) in evaluation order: F, L1, R1, L2, R2, ... for n * turn < 180 degrees."""
    max_n = int(round(180.0 / params.turn_angle))
    dirs, ns = [0], [0]
    for n in range(1, max_n):
        dirs += [1, -1]
        ns += [n, n]
    return jnp.array(dirs, jnp.int32), jnp.array(ns, jnp.int32)


def best_primitive(params, scene, field, state: core.State):
    """(direction, n) of GreedyGeodesicFollower's chosen primitive toward the target of `field`."""
    xz = jnp.stack([state.position[0], state.position[2]])
    geo = core.geodesic_lookup(field, scene, xz)
    dirs, ns = _primitives(params)

    def reward(direction, n):
        yaw = state.yaw + (direction * n).astype(jnp.float32) * jnp.float32(params.turn_radians)
        target = xz + params.forward_step * geometry.forward_xz(yaw)
        end = core.try_step(params, scene, xz, target)
        collided = jnp.sum((end - xz) ** 2) + core.COLLISION_EPS < params.forward_step**2
        geo_after = core.geodesic_lookup(field, scene, end)
        near_wall = core.obstacle_distance(scene, end) < 0.2
        return (geo - geo_after) / params.forward_step - 0.0125 * n - 0.25 * collided - 0.05 * near_wall

    rewards = jax.vmap(reward)(dirs, ns)
    good = rewards > 0.99
    choice = jnp.where(jnp.any(good), jnp.argmax(good), jnp.argmax(rewards))
    return dirs[choice], ns[choice], geo


def _greedy(params, scene, field, radius, state: core.State, oracle: OracleState):
    direction, n, geo = best_primitive(params, scene, field, state)
    turn_action = jnp.where(direction > 0, core.LEFT, core.RIGHT)
    fresh = jnp.where(n == 0, core.FORWARD, turn_action)
    has_plan = (oracle.plan_turns_left > 0) | oracle.plan_forward
    planned = jnp.where(oracle.plan_turns_left > 0, oracle.plan_turn, core.FORWARD)
    at_goal = (geo < radius) | (geo >= UNREACHABLE / 2)
    action = jnp.where(at_goal, core.STOP, jnp.where(has_plan, planned, fresh))

    is_turn = (action == core.LEFT) | (action == core.RIGHT)
    last_turn = (oracle.last_action == core.LEFT) | (oracle.last_action == core.RIGHT)
    alternated = is_turn & last_turn & (action != oracle.last_action)
    alternations = jnp.where(alternated, oracle.alternations + 1, 0)
    commit = ~has_plan & ~at_goal & (alternations >= THRASH_LIMIT) & (n > 0)
    # the committed primitive: the remaining n-1 turns, then FORWARD
    plan_turns_left = jnp.where(
        commit, n - 1, jnp.where(has_plan & (oracle.plan_turns_left > 0), oracle.plan_turns_left - 1, oracle.plan_turns_left)
    )
    plan_forward = jnp.where(commit, True, jnp.where(has_plan & (oracle.plan_turns_left == 0), False, oracle.plan_forward))
    new = OracleState(
        last_action=action.astype(jnp.int32),
        alternations=jnp.where(commit, 0, alternations).astype(jnp.int32),
        plan_turn=jnp.where(commit, turn_action, oracle.plan_turn).astype(jnp.int32),
        plan_turns_left=jnp.where(at_goal, 0, plan_turns_left).astype(jnp.int32),
        plan_forward=jnp.where(at_goal, False, plan_forward),
        waypoint=oracle.waypoint,
    )
    return action.astype(jnp.int32), new


def oracle_action(params, scene, episode: core.EpisodeArrays, state: core.State, oracle_state: OracleState,
                  mode: str = "greedy", goal_radius: float = 0.25):
    """(action, oracle_state). mode "greedy" follows the goal field and stops within `goal_radius`; mode
    "waypoint" follows the reference path (needs `episode_arrays(..., waypoint_fields=True)`)."""
    params = core.as_params(params)
    if mode == "greedy":
        return _greedy(params, scene, episode.distance_field, goal_radius, state, oracle_state)
    if mode != "waypoint":
        raise ValueError(f"oracle_action: mode must be 'greedy' or 'waypoint', got {mode!r}")
    if episode.waypoint_fields.shape[0] == 0:
        raise ValueError("oracle_action(mode='waypoint') needs episode_arrays(..., waypoint_fields=True)")
    last = jnp.sum(episode.reference_mask).astype(jnp.int32) - 1
    xz = jnp.stack([state.position[0], state.position[2]])
    k = oracle_state.waypoint
    reached = core.geodesic_lookup(episode.waypoint_fields[k], scene, xz) < WAYPOINT_RADIUS
    k = jnp.where(reached & (k < last), k + 1, k)
    radius = jnp.where(k == last, FINAL_RADIUS, WAYPOINT_RADIUS)
    # a new target drops any committed primitive
    switched = k != oracle_state.waypoint
    oracle_state = oracle_state._replace(
        waypoint=k,
        plan_turns_left=jnp.where(switched, 0, oracle_state.plan_turns_left),
        plan_forward=jnp.where(switched, False, oracle_state.plan_forward),
    )
    action, new = _greedy(params, scene, episode.waypoint_fields[k], radius, state, oracle_state)
    # inside an intermediate waypoint's radius is not the end: only the last one may STOP
    action = jnp.where((action == core.STOP) & (k < last), core.FORWARD, action)
    return action, new


def rollout_oracle(params, scene, episode: core.EpisodeArrays, mode: str = "greedy", goal_radius: float = 0.25,
                   length: int | None = None):
    """Runs the oracle for `length` (default max_steps) steps under `lax.scan`; returns (actions [T], positions
    [T+1, 3], done [T], distance_to_goal [T+1]); entries after `done` repeat the final state."""
    params = dataclasses.replace(core.as_params(params), render=False)
    length = params.max_steps if length is None else length
    state, _ = core.reset(params, scene, episode)

    def body(carry, _):
        state, ostate = carry
        action, ostate = oracle_action(params, scene, episode, state, ostate, mode, goal_radius)
        was_done = state.done
        state, _, info = core.step(params, scene, episode, state, action)
        return (state, ostate), (jnp.where(was_done, -1, action), info["position"], info["done"], info["distance_to_goal"])

    (_, _), (actions, positions, done, dist) = jax.lax.scan(body, (state, init_oracle_state(episode)), None, length=length)
    d0 = core.distance_to_goal(scene, episode, episode.start_position)
    return (
        actions,
        jnp.concatenate([jnp.asarray(episode.start_position)[None], positions]),
        done,
        jnp.concatenate([d0[None], dist]),
    )

"""Habitat's coordinate conventions (docs/streamvln_facts.md, "Camera, pose and intrinsics", "Habitat settings"): y up,
the identity faces -z, quaternions [x, y, z, w], yaw positive for a left (counter-clockwise seen from above) turn."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from streamvln_jax.vlnce.camera import intrinsics_values


def forward_xz(yaw):
    """Unit forward direction (x, z) for a yaw about +y: R_y(yaw) applied to (0, 0, -1)."""
    return jnp.stack([-jnp.sin(yaw), -jnp.cos(yaw)], axis=-1)


def right_xz(yaw):
    """Unit right direction (x, z): R_y(yaw) applied to (1, 0, 0)."""
    return jnp.stack([jnp.cos(yaw), -jnp.sin(yaw)], axis=-1)


def wrap_angle(angle):
    """Wraps to [-pi, pi)."""
    return (angle + jnp.pi) % (2 * jnp.pi) - jnp.pi


def yaw_to_quaternion(yaw):
    """[x, y, z, w] of a rotation about +y
    (docs/streamvln_facts.md, "Camera, pose and intrinsics": [0, sin(t/2), 0, cos(t/2)])."""
    half = jnp.asarray(yaw, jnp.float32) / 2
    zero = jnp.zeros_like(half)
    return jnp.stack([zero, jnp.sin(half), zero, jnp.cos(half)], axis=-1)


def quaternion_to_yaw(quaternion) -> float:
    """Yaw of a yaw-only [x, y, z, w] quaternion (q and -q give the same yaw)."""
    x, y, z, w = (float(v) for v in quaternion)
    if abs(x) > 1e-4 or abs(z) > 1e-4:
        raise ValueError(f"quaternion {list(quaternion)} is not a rotation about +y only")
    return math.atan2(2.0 * w * y, 1.0 - 2.0 * y * y)


def gps(position, start_position, start_yaw):
    """EpisodicGPSSensor (docs/streamvln_facts.md, "Camera, pose and intrinsics"):
    p = R_start^-1 (pos - start); gps = [-p_z, p_x]."""
    d = jnp.asarray(position, jnp.float32) - jnp.asarray(start_position, jnp.float32)
    c, s = jnp.cos(start_yaw), jnp.sin(start_yaw)
    local_x = c * d[0] - s * d[2]  # R_y(-start_yaw)
    local_z = s * d[0] + c * d[2]
    return jnp.stack([-local_z, local_x]).astype(jnp.float32)


def compass(yaw, start_yaw):
    """EpisodicCompassSensor: heading relative to the start, positive for a left turn, in [-pi, pi)."""
    return wrap_angle(jnp.asarray(yaw - start_yaw, jnp.float32))[None]


def intrinsics_matrix(params) -> np.ndarray:
    """4x4 pinhole intrinsics of the rendered image (StreamVLN's `get_intrinsic_matrix` layout)."""
    fx, fy, cx, cy = intrinsics_values(params.height, params.width, params.hfov, params.squash_from)
    return np.array([[fx, 0, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float32)


def camera_to_world(position, yaw, camera_height):
    """4x4 camera-to-world transform, OpenCV camera axes (x right, y down, z forward) into Habitat's world (y up):
    columns are the camera axes in world coordinates, then the camera centre (agent position + height on y)."""
    yaw = jnp.asarray(yaw, jnp.float32)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    x_axis = jnp.stack([c, zero, -s])
    y_axis = jnp.stack([zero, -one, zero])
    z_axis = jnp.stack([-s, zero, -c])
    centre = jnp.asarray(position, jnp.float32) + jnp.array([0.0, 1.0, 0.0]) * camera_height
    top = jnp.stack([x_axis, y_axis, z_axis, centre], axis=1)
    return jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]])], axis=0).astype(jnp.float32)

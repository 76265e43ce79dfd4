"""Camera maths in Habitat's conventions (docs/streamvln_facts.md, "Camera, pose and intrinsics"): y up, the
identity rotation faces -z, quaternions [x, y, z, w]; StreamVLN's pinhole and its per-axis rescale to the model's
square input. NumPy only: the simulator, the server and the Habitat worker share these."""

from __future__ import annotations

import math
from typing import Optional, Sequence, Tuple

import numpy as np


def pinhole(height: int, width: int, hfov_deg: float) -> np.ndarray:
    """3x3 pinhole of an image [H, W] with horizontal FOV hfov, as StreamVLN builds it:
    fx = fy = (W/2)/tan(hfov/2), cx = (W-1)/2, cy = (H-1)/2."""
    if not 0.0 < hfov_deg < 180.0:
        raise ValueError(f"hfov must be in (0, 180) degrees, got {hfov_deg}")
    focal = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    return np.array([[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def resize_intrinsics(intrinsics: np.ndarray, image_size: Sequence[int], size: int) -> np.ndarray:
    """StreamVLN's rescale of the pinhole to a square model input: row 0 times S/W, row 1 times S/H
    (anisotropic squash, no crop)."""
    height, width = image_size
    out = np.array(intrinsics, dtype=np.float64)[:3, :3].copy()
    out[0] *= size / width
    out[1] *= size / height
    return out


def intrinsics_values(height: int, width: int, hfov_deg: float,
                      squash_from: Optional[Sequence[int]] = (480, 640)) -> Tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of an image of (height, width): the pinhole of a sensor of size `squash_from` rescaled per
    axis to the image; `squash_from` None or (0, 0) means the image is the sensor."""
    sensor_h, sensor_w = (height, width) if not squash_from or not all(squash_from) else squash_from
    k = pinhole(sensor_h, sensor_w, hfov_deg)
    sx, sy = width / sensor_w, height / sensor_h
    return k[0, 0] * sx, k[1, 1] * sy, k[0, 2] * sx, k[1, 2] * sy


def quaternion_matrix(quat_xyzw) -> np.ndarray:
    """3x3 rotation of a unit quaternion [x, y, z, w]."""
    x, y, z, w = (float(v) for v in quat_xyzw)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def camera_to_world(position, quat_xyzw, camera_height: float) -> np.ndarray:
    """4x4 camera-to-world in Habitat's world (y up): the OpenCV camera (x right, y down, z forward) is the
    agent's (+x, -y, -z), at camera_height above the agent (docs/protocol.md `pose`)."""
    pose = np.eye(4)
    pose[:3, :3] = quaternion_matrix(quat_xyzw) @ np.diag([1.0, -1.0, -1.0])
    pose[:3, 3] = np.asarray(position, np.float64) + np.array([0.0, camera_height, 0.0])
    return pose

"""Host-side preparation of one session's frame for the batched agent (REFERENCE Part I §5.7).

Every session's frame is brought to the model's square size S before batching, so sessions with different
camera sizes share one batched call: RGB by PIL bicubic squash (the agent's own `preprocess_rgb`, so the
actions equal an in-process run on the original frames), depth by NEAREST resize of the uint16 millimetres then
/1000 to float metres, and the pinhole intrinsics rescaled per axis to S x S.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np
from PIL import Image

from streamvln_jax.data.image import preprocess_rgb

DEFAULT_HFOV = 79.0  # REFERENCE Part I §5.1: habitat's RGB sensor


def intrinsics_from_hfov(image_size: Sequence[int], hfov_deg: float) -> np.ndarray:
    """3x3 pinhole of an image [H, W] with horizontal FOV hfov (REFERENCE Part I §5.7 `get_intrinsic_matrix`):
    fx = fy = (W/2)/tan(hfov/2), cx = (W-1)/2, cy = (H-1)/2."""
    height, width = image_size
    if not 0.0 < hfov_deg < 180.0:
        raise ValueError(f"hfov must be in (0, 180) degrees, got {hfov_deg}")
    focal = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    return np.array([[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def resize_intrinsics(intrinsics: np.ndarray, image_size: Sequence[int], size: int) -> np.ndarray:
    """REFERENCE Part I §5.7 `preprocess_instrinsic`: row 0 divided by W/S, row 1 by H/S (anisotropic squash,
    no crop for a square target)."""
    height, width = image_size
    out = np.array(intrinsics, dtype=np.float64)[:3, :3].copy()
    out[0] *= size / width
    out[1] *= size / height
    return out


def prepare_rgb(rgb: np.ndarray, size: int) -> np.ndarray:
    """uint8 [H, W, 3] -> uint8 [S, S, 3], the agent's own resize (a no-op at S x S)."""
    if rgb.shape[:2] == (size, size):
        return rgb
    return preprocess_rgb(rgb, size)


def prepare_depth(depth_mm: np.ndarray, size: int) -> np.ndarray:
    """uint16 millimetres [H, W] -> float32 metres [S, S] by NEAREST resize (REFERENCE Part I §5.7); 0 = no
    reading stays 0."""
    if depth_mm.shape != (size, size):
        image = Image.fromarray(np.ascontiguousarray(depth_mm.astype("<u2")))  # mode I;16
        depth_mm = np.asarray(image.resize((size, size), Image.NEAREST)).astype(np.uint16)
    return depth_mm.astype(np.float32) / 1000.0


def session_intrinsics(image_size: Sequence[int], intrinsics: Optional[np.ndarray], hfov: Optional[float],
                       size: int) -> np.ndarray:
    """The session's intrinsics at the model's S x S as the agent takes them (4x4, StreamVLN's
    `get_intrinsic_matrix` layout): the given matrix, or one from hfov (default 79)."""
    if intrinsics is None:
        intrinsics = intrinsics_from_hfov(image_size, DEFAULT_HFOV if hfov is None else hfov)
    out = np.eye(4)
    out[:3, :3] = resize_intrinsics(intrinsics, image_size, size)
    return out

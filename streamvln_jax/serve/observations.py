"""Host-side preparation of one session's frame for the batched agent
(docs/streamvln_facts.md, "Camera, pose and intrinsics").

Every session's frame is brought to the model's square size S before batching, so sessions with different
camera sizes share one batched call: RGB by PIL bicubic squash (the agent's own `preprocess_rgb`, so the
actions equal an in-process run on the original frames), depth by NEAREST resize of the uint16 millimetres then
/1000 to float metres, and the pinhole intrinsics rescaled per axis to S x S.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
from PIL import Image

from streamvln_jax.data.image import preprocess_rgb
from streamvln_jax.vlnce.camera import pinhole, resize_intrinsics

DEFAULT_HFOV = 79.0  # docs/streamvln_facts.md, "Habitat settings": habitat's RGB sensor


def prepare_rgb(rgb: np.ndarray, size: int) -> np.ndarray:
    """uint8 [H, W, 3] -> uint8 [S, S, 3], the agent's own resize (a no-op at S x S)."""
    if rgb.shape[:2] == (size, size):
        return rgb
    return preprocess_rgb(rgb, size)


def prepare_depth(depth_mm: np.ndarray, size: int) -> np.ndarray:
    """uint16 millimetres [H, W] -> float32 metres [S, S] by NEAREST resize
    (docs/streamvln_facts.md, "Camera, pose and intrinsics"); 0 = no reading stays 0."""
    if depth_mm.shape != (size, size):
        image = Image.fromarray(np.ascontiguousarray(depth_mm.astype("<u2")))  # mode I;16
        depth_mm = np.asarray(image.resize((size, size), Image.NEAREST)).astype(np.uint16)
    return depth_mm.astype(np.float32) / 1000.0


def session_intrinsics(image_size: Sequence[int], intrinsics: Optional[np.ndarray], hfov: Optional[float],
                       size: int) -> np.ndarray:
    """The session's intrinsics at the model's S x S as the agent takes them (4x4, StreamVLN's
    `get_intrinsic_matrix` layout): the given matrix, or one from hfov (default 79)."""
    if intrinsics is None:
        intrinsics = pinhole(*image_size, DEFAULT_HFOV if hfov is None else hfov)
    out = np.eye(4)
    out[:3, :3] = resize_intrinsics(intrinsics, image_size, size)
    return out

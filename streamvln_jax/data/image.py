"""Host-side image preprocessing (docs/streamvln_facts.md, "Image preprocessing") and the training augmentation
(docs/streamvln_facts.md, "Augmentation").

Frames are kept as uint8 [S,S,3] on the host and in batches; `encode_frames` turns them into SigLIP inputs
(model.llava.normalize_pixels) on the device, so batches stay 4x smaller than float32 pixels.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageEnhance, ImageOps

from streamvln_jax.model.llava import normalize_pixels  # noqa: F401  (the one definition; encode_frames applies it)


def to_pil_rgb(image) -> Image.Image:
    if isinstance(image, Image.Image):
        return image if image.mode == "RGB" else image.convert("RGB")  # callers never modify it in place
    array = np.asarray(image)
    if array.dtype != np.uint8 or array.ndim != 3 or array.shape[-1] != 3:
        raise ValueError(f"expected a uint8 [H,W,3] image, got {array.dtype} {array.shape}")
    return Image.fromarray(array, mode="RGB")


def preprocess_rgb(image, size: int) -> np.ndarray:
    """uint8 [H,W,3] or PIL -> uint8 [size,size,3]: PIL bicubic squash, no crop or pad
    (docs/streamvln_facts.md, "Image preprocessing", "Quirks of the official code"). PIL's antialiased bicubic on uint8
    rounds back to uint8, as the official processor does."""
    return np.asarray(to_pil_rgb(image).resize((size, size), Image.BICUBIC), dtype=np.uint8)


def augment_frame(image, rng: np.random.Generator) -> Image.Image:
    """docs/streamvln_facts.md, "Augmentation", per frame, before preprocessing: ColorJitter(brightness=0.2,
    saturation=0.2) with the two adjustments in random order, then posterize(4 bits), sharpness(1.5) and
    autocontrast, each with p=0.5.

    PIL implementations of the same operations (torchvision's v2 pipeline runs them on tensors; PIL's
    saturation blends with ITU-R 601 luma 0.299/0.587/0.114 where torchvision uses 0.2989/0.587/0.114), so
    the outputs match torchvision's distribution, not its pixels. Deterministic given the generator."""
    img = to_pil_rgb(image)
    brightness, saturation = rng.uniform(0.8, 1.2, size=2)
    jitters = [lambda im: ImageEnhance.Brightness(im).enhance(brightness), lambda im: ImageEnhance.Color(im).enhance(saturation)]
    for k in rng.permutation(2):
        img = jitters[k](img)
    if rng.random() < 0.5:
        img = ImageOps.posterize(img, 4)
    if rng.random() < 0.5:
        img = ImageEnhance.Sharpness(img).enhance(1.5)
    if rng.random() < 0.5:
        img = ImageOps.autocontrast(img)
    return img

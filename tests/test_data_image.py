"""Image preprocessing (docs/streamvln_facts.md, "Image preprocessing") and augmentation
(docs/streamvln_facts.md, "Augmentation")."""

import jax.numpy as jnp
import numpy as np
from PIL import Image
from transformers.image_transforms import resize
from transformers.image_utils import PILImageResampling

from streamvln_jax.data.image import augment_frame, normalize_pixels, preprocess_rgb


def test_preprocess_matches_the_transformers_resize_path():
    x = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    want = resize(x, (28, 28), resample=PILImageResampling.BICUBIC)  # what SigLipImageProcessor calls
    got = preprocess_rgb(x, 28)
    assert got.dtype == np.uint8 and got.shape == (28, 28, 3)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(preprocess_rgb(Image.fromarray(x), 28), want)


def test_normalize_all_uint8_values_numpy_and_jax():
    x = np.arange(256, dtype=np.uint8)
    # transformers: rescale in float64 then cast to float32, then (x - 0.5) / 0.5 in float32.
    want = ((x.astype(np.float64) * (1 / 255)).astype(np.float32) - np.float32(0.5)) / np.float32(0.5)
    got = normalize_pixels(x)
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, want)
    got_jax = normalize_pixels(jnp.asarray(x))
    assert got_jax.dtype == jnp.float32
    # XLA turns x / 255 into x * (1/255): at most 1 ulp (1.19e-7 near 1.0) from the host path.
    np.testing.assert_allclose(np.asarray(got_jax), want, rtol=0, atol=2e-7)
    assert got.min() == -1.0 and got.max() == 1.0


def test_augmentation_is_deterministic_under_a_seed():
    x = np.random.default_rng(1).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    a = np.asarray(augment_frame(x, np.random.default_rng(7)))
    b = np.asarray(augment_frame(x, np.random.default_rng(7)))
    np.testing.assert_array_equal(a, b)
    assert a.shape == x.shape and a.dtype == np.uint8
    outs = [np.asarray(augment_frame(x, np.random.default_rng(s))) for s in range(6)]
    assert len({o.tobytes() for o in outs}) == 6  # brightness/saturation factors are continuous


def test_augmentation_brightness_only_matches_reference():
    """With the p=0.5 branches off and saturation 1, the output is PIL's brightness blend with black."""

    class FixedRng:
        def uniform(self, low, high, size):
            return np.array([1.15, 1.0])

        def permutation(self, n):
            return np.arange(n)

        def random(self):
            return 0.9  # >= 0.5: posterize, sharpness and autocontrast are skipped

    x = np.random.default_rng(2).integers(0, 200, (16, 16, 3), dtype=np.uint8)
    got = np.asarray(augment_frame(x, FixedRng()))
    want = np.clip(np.floor(x.astype(np.float64) * 1.15 + 0.5), 0, 255).astype(np.uint8)
    assert np.abs(got.astype(int) - want.astype(int)).max() <= 1

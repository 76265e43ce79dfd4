"""Pixels are normalised in one place, inside encode_frames (uint8 in): what reaches the vision tower in training
and at inference is bit-identical, and equals transformers' image processor value for every byte."""

import jax.numpy as jnp
import numpy as np
import pytest

from streamvln_jax.agent import StreamingAgent, agent_step
from streamvln_jax.model import llava
from streamvln_jax.model.params import host_init_params
from streamvln_jax.testing import tiny_config
from streamvln_jax.text.tokenizer import build_tiny_tokenizer
from streamvln_jax.train.step import forward_hidden

CFG = tiny_config()
S = CFG.model.vision.image_size


class Seen(Exception):
    """Carries what encode_frames handed to the vision tower (raised there, so nothing else runs)."""


@pytest.fixture
def capture(monkeypatch):
    def tower(cfg, params, pixels):
        raise Seen(np.asarray(pixels))

    monkeypatch.setattr(llava, "vision_tower", tower)


def tower_input(fn) -> np.ndarray:
    with pytest.raises(Seen) as seen:
        fn()
    return seen.value.args[0]


def transformers_values() -> np.ndarray:
    """SiglipImageProcessor: rescale by 1/255 in float64, cast to float32, normalise (x - 0.5) / 0.5 in float32."""
    x = np.arange(256, dtype=np.uint8)
    return ((x.astype(np.float64) * (1 / 255)).astype(np.float32) - np.float32(0.5)) / np.float32(0.5)


def test_the_table_is_the_processors_value_for_every_byte_in_numpy_and_jax():
    x = np.arange(256, dtype=np.uint8)
    np.testing.assert_array_equal(llava.normalize_pixels(x), transformers_values())
    got = llava.normalize_pixels(jnp.asarray(x))
    assert got.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(got), transformers_values())  # bit-identical, not within 1 ulp


def test_training_and_inference_feed_the_tower_bit_identical_pixels(capture):
    frames = np.random.default_rng(0).integers(0, 256, (2, S, S, 3), dtype=np.uint8)
    frames.reshape(-1)[:256] = np.arange(256, dtype=np.uint8)  # every byte value appears
    params = host_init_params(CFG.model, 0, "float32", 0.1)

    trained = tower_input(lambda: forward_hidden(  # two rows of one frame slot: one tower call
        CFG.model, params, {"frames": frames[:, None], "frame_mask": np.ones((2, 1), bool)}))

    tokenizer = build_tiny_tokenizer(["go to the door"], vocab_size=CFG.model.llm.vocab_size)
    agent = StreamingAgent(CFG, params, tokenizer, batch_size=2)
    state = agent.reset(["go to the door", "go to the door"])
    inferred = tower_input(lambda: agent_step(agent.static, params, state, jnp.asarray(frames)))

    assert trained.dtype == inferred.dtype == np.float32
    np.testing.assert_array_equal(trained, inferred)
    np.testing.assert_array_equal(trained, transformers_values()[frames])


def test_the_agent_step_refuses_float_pixels():
    params = host_init_params(CFG.model, 0, "float32", 0.1)
    tokenizer = build_tiny_tokenizer(["go"], vocab_size=CFG.model.llm.vocab_size)
    agent = StreamingAgent(CFG, params, tokenizer, batch_size=1)
    with pytest.raises(ValueError, match="pixels must be uint8"):
        agent_step(agent.static, params, agent.reset(["go"]), jnp.zeros((1, S, S, 3), jnp.float32))

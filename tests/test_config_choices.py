"""Every enum-like config value is checked when the config loads, with the file and the key in the message; the
allowed values are the ones the modules that use them accept."""

import dataclasses

import jax.numpy as jnp
import pytest

from streamvln_jax import config as C
from streamvln_jax.agent import pruning
from streamvln_jax.model.layers import remat_policy
from streamvln_jax.text import dialogue
from streamvln_jax.train import optimizer

TINY = "configs/tiny.yaml"
CHOICE_KEYS = {  # every field declared with config.choice, by section
    "model": {"dtype", "param_dtype", "remat"},
    "agent": {"prompt_style", "pruning", "depth_reduce"},
    "data": {"frame_decoder"},
    "train": {"tunable_parts", "master_dtype"},
    "mixture": {"order"},
}


def choice_fields():
    for section in dataclasses.fields(C.Config):
        for f in dataclasses.fields(section.type if isinstance(section.type, type) else getattr(C, section.type)):
            if "choices" in f.metadata:
                yield section.name, f


def test_the_declared_choice_keys_are_the_enum_like_ones():
    found = {}
    for section, f in choice_fields():
        found.setdefault(section, set()).add(f.name)
    assert found == CHOICE_KEYS


@pytest.mark.parametrize("section,name", sorted((s, n) for s, names in CHOICE_KEYS.items() for n in names))
def test_a_bad_value_names_the_file_and_the_key(section, name, tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text(f"{section}:\n  {name}: bogus\n")
    with pytest.raises(C.ConfigError, match=rf"bad\.yaml\.{section}\.{name}: 'bogus' is not one of"):
        C.load_config(str(path))
    with pytest.raises(C.ConfigError, match=rf"tiny\.yaml\.{section}\.{name}: 'bogus' is not one of"):
        C.load_config(TINY, [f"{section}.{name}=bogus"])


def test_every_allowed_value_loads_and_tuple_values_are_checked_element_by_element():
    for section, f in choice_fields():
        for value in f.metadata["choices"]:
            value_text = f"[{value}]" if isinstance(f.default, tuple) else value
            loaded = getattr(getattr(C.load_config(TINY, [f"{section}.{f.name}={value_text}"]), section), f.name)
            assert loaded == ((value,) if isinstance(f.default, tuple) else value)
    with pytest.raises(C.ConfigError, match=r"train\.tunable_parts: 'mm_vision' is not one of"):
        C.load_config(TINY, ["train.tunable_parts=[mm_language_model,mm_vision]"])


def test_the_config_choices_are_what_the_modules_accept():
    assert set(C.PROMPT_STYLES) == set(dialogue.PROMPT_STYLES)
    assert C.DEPTH_REDUCTIONS == pruning.REDUCTIONS
    assert set(C.TUNABLE_PARTS) == set(optimizer.TUNABLE_PARTS)
    for name in C.REMAT_POLICIES:
        remat_policy(name)  # raises on an unknown policy
    for name in C.DTYPES:
        assert jnp.issubdtype(jnp.dtype(name), jnp.floating)

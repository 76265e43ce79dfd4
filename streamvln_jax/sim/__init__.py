"""GridWorld-CE: an embedded RGB-D navigation simulator in pure JAX, in Habitat's conventions.

Heavy modules (JAX) load on first attribute access, so `import streamvln_jax.sim.cli` stays light."""

import importlib

_EXPORTS = {
    "Scene": "scene", "generate_scene": "scene", "save_scene": "scene", "load_scene": "scene",
    "stack_scenes": "scene", "pad_scene": "scene",
    "EnvParams": "core", "EpisodeArrays": "core", "State": "core", "episode_arrays": "core", "reset": "core",
    "step": "core", "render": "core", "try_step": "core", "geodesic_lookup": "core", "distance_to_goal": "core",
    "intrinsics_matrix": "geometry", "camera_to_world": "geometry", "yaw_to_quaternion": "geometry",
    "oracle_action": "oracle", "init_oracle_state": "oracle", "OracleState": "oracle", "rollout_oracle": "oracle",
    "GridEnv": "gridenv", "distance_field": "geodesic", "UNREACHABLE": "geodesic",
    "make_dataset": "episodes_gen", "instruction_corpus": "episodes_gen", "word_list": "episodes_gen",
}


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"streamvln_jax.sim.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'streamvln_jax.sim' has no attribute {name!r}")


__all__ = sorted(_EXPORTS)

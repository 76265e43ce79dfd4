"""Fake `habitat.config.default.get_config`: the one benchmark config the worker starts from, with
habitat-lab 0.2.4's structured defaults where they differ from StreamVLN's settings (so a test sees that the
worker overrides them): turn_angle 10, success_distance 0.2, 256x256 sensors with hfov 90, 500 steps."""

from habitat.config import Node

KNOWN = ("benchmark/nav/vln_r2r.yaml",)


def _sensor(kind: str) -> dict:
    sensor = {"type": f"Habitat{kind}Sensor", "width": 256, "height": 256, "hfov": 90,
              "position": [0.0, 1.25, 0.0]}
    if kind == "Depth":
        sensor.update(min_depth=0.0, max_depth=10.0, normalize_depth=True)
    return sensor


def get_config(config_path: str, overrides=None) -> Node:
    if config_path not in KNOWN:
        raise RuntimeError(f"Could not find config file {config_path} (this fake knows {KNOWN})")
    return Node({"habitat": {
        "seed": 100,
        "environment": {"max_episode_steps": 500,
                        "iterator_options": {"shuffle": True, "max_scene_repeat_steps": -1, "cycle": True}},
        "simulator": {
            "forward_step_size": 0.25, "turn_angle": 10,
            "habitat_sim_v0": {"allow_sliding": True, "gpu_device_id": 0},
            "type": "Sim-v0",
            "agents": {"main_agent": {"height": 1.5, "radius": 0.1,
                                      "sim_sensors": {"rgb_sensor": _sensor("RGB"),
                                                      "depth_sensor": _sensor("Depth")}}},
        },
        "task": {"type": "VLN-v0", "measurements": Node({
            "distance_to_goal": {"type": "DistanceToGoal", "distance_to": "POINT"},
            "success": {"type": "Success", "success_distance": 0.2},
            "spl": {"type": "SPL"},
        }, open_keys=True)},
        "dataset": {"type": "R2RVLN-v1", "split": "train", "scenes_dir": "data/scene_datasets", "content_scenes": ["*"],
                    "data_path": "data/datasets/vln/mp3d/r2r/v1/{split}/{split}.json.gz"},
    }})

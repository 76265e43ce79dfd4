"""The Habitat worker's loop over GridWorld-CE (imports JAX): the client's worker with a `gridworld` back-end.

    python -m streamvln_jax.sim.worker --sim gridworld --scenes /tmp/gw/scenes \\
        --episodes '/tmp/gw/episodes/{split}/{split}.json.gz' --sim-config configs/sim/tiny.yaml sim.max_steps=100 --server ws://127.0.0.1:8000 --out /tmp/gw/results

The JAX-free client cannot import the simulator (it sits below it), so the simulator plugs itself into the
client's `habitat_worker.main`; every other option is the worker's own.
"""

from __future__ import annotations

import sys
from typing import List, Optional, Sequence

import numpy as np

from streamvln_jax.client import habitat_worker
from streamvln_jax.config import load_config
from streamvln_jax.errors import UserError
from streamvln_jax.sim import core
from streamvln_jax.sim.gridenv import GridEnv
from streamvln_jax.vlnce.camera import camera_to_world, intrinsics_values
from streamvln_jax.vlnce.episodes import require_goals


class GridWorldAdapter:
    """GridWorld-CE's imperative env behind the worker's simulator interface: reset(episode) -> obs,
    step(action) -> obs, episode_over, frame(obs), finish(actions) -> metrics, path(), close()."""

    def __init__(self, episodes, scenes_dir: str, sim_config: Optional[str], overrides: Sequence[str]):
        config = load_config(sim_config, list(overrides))
        self.params = core.EnvParams.from_config(config.sim)
        self.env = GridEnv(episodes, scenes_dir, self.params)
        self.image_size = (self.params.height, self.params.width)
        fx, fy, cx, cy = intrinsics_values(self.params.height, self.params.width, self.params.hfov,
                                           self.params.squash_from)
        self.intrinsics = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])

    def reset(self, episode) -> dict:
        return self.env.reset(episode)

    def step(self, action: int) -> dict:
        return self.env.step(action)

    @property
    def episode_over(self) -> bool:
        return self.env.episode_over

    def frame(self, obs: dict):
        """(rgb uint8 [H, W, 3], depth metres [H, W], camera-to-world pose)."""
        depth = core.depth_metres(self.params, np.asarray(obs["depth"], np.float64)[..., 0])
        position, rotation = self.env.agent_pose()
        return np.asarray(obs["rgb"]), depth, camera_to_world(position, rotation, self.params.camera_height)

    def finish(self, actions: List[int], episode) -> dict:
        return self.env.get_metrics()  # streamvln_jax.vlnce.metrics.episode_metrics over the logged path

    def path(self) -> None:
        """No pose log: GridWorld-CE episodes are scored, never submitted to a leaderboard."""
        return None

    def close(self) -> None:
        self.env.close()


def gridworld(args, episodes) -> GridWorldAdapter:
    """`--sim gridworld`: the adapter over `--scenes`, with `--sim-config` and the KEY=VALUE overrides."""
    require_goals(episodes, "GridWorld-CE episodes")
    if not args.scenes:
        raise UserError("--sim gridworld needs --scenes DIR")
    return GridWorldAdapter(episodes, args.scenes, args.sim_config, args.overrides)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """habitat_worker.main with `--sim gridworld` available."""
    return habitat_worker.main(argv, simulators={"gridworld": gridworld})


if __name__ == "__main__":
    sys.exit(main())

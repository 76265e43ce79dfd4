"""Training checkpoints: one orbax CheckpointManager holding, per step, the train state (params, optimizer state,
step), the data-iterator state and the config.

Saves are asynchronous (the next steps run while the arrays are written). The data-iterator state is one JSON
file per process (grain's orbax handler). orbax writes each step into a temporary
folder and renames it only when every item is complete, so a run killed during a save leaves an uncommitted tmp
folder that `latest_step()` ignores: the resume starts from the last complete checkpoint.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import jax

from streamvln_jax.config import Config, to_dict
from streamvln_jax.errors import UserError


class TrainCheckpoints:
    """Save every `every` steps (async), keep the last `keep`, restore the latest."""

    def __init__(self, directory: str | os.PathLike, every: int, keep: int, async_save: bool = True):
        import orbax.checkpoint as ocp

        if every <= 0:
            raise UserError(f"train.checkpoint_every must be positive, got {every}")
        self.directory = Path(directory).absolute()
        options = ocp.CheckpointManagerOptions(max_to_keep=keep if keep > 0 else None, create=True,
                                               enable_async_checkpointing=async_save)
        self.manager = ocp.CheckpointManager(self.directory, options=options,
                                             item_names=("state", "data", "config"))
        self.every = every

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.manager.all_steps())

    def should_save(self, step: int, total_steps: int) -> bool:
        return step % self.every == 0 or step == total_steps

    def save(self, step: int, state: Any, iterator: Any, config: Config) -> None:
        """The data iterator goes through grain's orbax handler: one state file per process (each process
        reads its own shard), written when save() is called, before the next batch is drawn."""
        import grain
        import orbax.checkpoint as ocp

        args = ocp.args.Composite(
            state=ocp.args.StandardSave(state._asdict()),
            data=grain.checkpoint.CheckpointSave(iterator),
            config=ocp.args.JsonSave(to_dict(config)),
        )
        self.manager.save(step, args=args, force=True)

    def saved_config(self, step: int) -> dict:
        """The config dict saved with a step (read alone, before anything is built for the resumed run)."""
        import orbax.checkpoint as ocp

        return self.manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))["config"]

    def restore(self, step: int, abstract_state: Any, iterator: Any) -> tuple[Any, dict]:
        """(state, config dict) of a saved step, arrays placed as `abstract_state`'s shardings; `iterator` is
        set to the saved position in place."""
        import grain
        import orbax.checkpoint as ocp

        args = ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state._asdict()),
                                  data=grain.checkpoint.CheckpointRestore(iterator), config=ocp.args.JsonRestore())
        try:
            restored = self.manager.restore(step, args=args)
        except (ValueError, KeyError, FileNotFoundError) as e:
            raise UserError(f"{self.directory}/{step}: cannot restore the checkpoint ({type(e).__name__}: {e}); "
                            "the model or optimizer config probably differs from the saved run") from None
        return type(abstract_state)(**restored["state"]), restored["config"]

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()


def is_primary() -> bool:
    return jax.process_index() == 0

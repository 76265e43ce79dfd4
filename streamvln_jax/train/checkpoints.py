"""Training checkpoints: one orbax CheckpointManager holding, per step, the train state (params, optimizer state,
step), the data-iterator state and the config.

Saves are asynchronous (the next steps run while the arrays are written). orbax writes each step into a temporary
folder and renames it only when every item is complete, so a run killed during a save leaves an uncommitted tmp
folder that `latest_step()` ignores: the resume starts from the last complete checkpoint.
"""

from __future__ import annotations

import base64
import os
from pathlib import Path
from typing import Any

import jax

from streamvln_jax.config import Config, to_dict
from streamvln_jax.errors import UserError


def encode_iterator_state(state: Any) -> dict:
    """grain's DataLoader iterators give bytes, dataset iterators and ours give JSON-able dicts."""
    if isinstance(state, bytes):
        return {"kind": "bytes", "value": base64.b64encode(state).decode("ascii")}
    return {"kind": "json", "value": state}


def decode_iterator_state(saved: dict) -> Any:
    if saved.get("kind") == "bytes":
        return base64.b64decode(saved["value"])
    return saved.get("value")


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

    def save(self, step: int, state: Any, iterator_state: Any, config: Config) -> None:
        import orbax.checkpoint as ocp

        args = ocp.args.Composite(
            state=ocp.args.StandardSave(state._asdict()),
            data=ocp.args.JsonSave(encode_iterator_state(iterator_state)),
            config=ocp.args.JsonSave(to_dict(config)),
        )
        self.manager.save(step, args=args, force=True)

    def restore(self, step: int, abstract_state: Any) -> tuple[Any, Any, dict]:
        """(state, iterator state, config dict) of a saved step; arrays placed as `abstract_state`'s shardings."""
        import orbax.checkpoint as ocp

        args = ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state._asdict()),
                                  data=ocp.args.JsonRestore(), config=ocp.args.JsonRestore())
        try:
            restored = self.manager.restore(step, args=args)
        except (ValueError, KeyError, FileNotFoundError) as e:
            raise UserError(f"{self.directory}/{step}: cannot restore the checkpoint ({type(e).__name__}: {e}); "
                            "the model or optimizer config probably differs from the saved run") from None
        state = type(abstract_state)(**restored["state"])
        return state, decode_iterator_state(restored["data"]), restored["config"]

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()


def is_primary() -> bool:
    return jax.process_index() == 0

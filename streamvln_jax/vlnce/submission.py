"""The leaderboard files, both computed from one per-step pose log (docs/streamvln_facts.md, "Leaderboard files").

Each episode's record carries `path`: one entry after reset (the start pose) and one after every env.step,
`{"position": [x, y, z], "heading": h, "stop": bool}`, as VLN-CE's inference env records them.

* R2R-CE (EvalAI), `predictions.json`: `{episode_id: path, ...}`, the log as it is.
* RxR-Habitat, `predictions.jsonl`: one line `{"instruction_id": int, "path": [[x, y, z], ...]}` per episode,
  sorted by instruction_id, a position kept only where it differs from the one before; every language of the
  run in the one file. Written when every logged episode has an RxR instruction_id.

Stdlib + NumPy only (Python 3.9).
"""

from __future__ import annotations

import math
import os
from typing import Dict, Iterable, List, Sequence

import numpy as np

from streamvln_jax.vlnce.camera import quaternion_matrix
from streamvln_jax.vlnce.files import write_json_atomic, write_lines_atomic
from streamvln_jax.vlnce.metrics import dedup_positions
from streamvln_jax.vlnce.results import is_failed, merge_records, read_results

R2R_PREDICTIONS = "predictions.json"
RXR_PREDICTIONS = "predictions.jsonl"


def heading(quat_xyzw: Sequence[float]) -> float:
    """The agent's yaw about +y in radians, 0 facing -z, positive turning left (counter-clockwise seen from
    above), in (-pi, pi]: VLN-CE's atan2(v_x, -v_z) of v = R^T [0, 0, -1]."""
    inverse_forward = quaternion_matrix(quat_xyzw).T @ np.array([0.0, 0.0, -1.0])
    return float(math.atan2(inverse_forward[0], -inverse_forward[2]))


def path_entry(position: Sequence[float], quat_xyzw: Sequence[float], stop: bool) -> dict:
    return {"position": [float(v) for v in position], "heading": heading(quat_xyzw), "stop": bool(stop)}


def _logged(records: Iterable[dict]) -> List[dict]:
    """One unfailed record per episode that carries a pose log."""
    return [r for r in merge_records(records).values() if "path" in r and not is_failed(r)]


def r2r_predictions(records: Iterable[dict]) -> Dict[str, List[dict]]:
    """{episode_id: path} (VLN-CE's `r2r` inference format)."""
    return {str(r["episode_id"]): r["path"] for r in _logged(records)}


def rxr_predictions(records: Iterable[dict]) -> List[dict]:
    """[{"instruction_id": int, "path": [[x, y, z], ...]}] sorted by instruction_id (VLN-CE's `rxr` format)."""
    lines = [{"instruction_id": int(r["instruction_id"]),
              "path": dedup_positions([e["position"] for e in r["path"]]).tolist()} for r in _logged(records)]
    return sorted(lines, key=lambda line: line["instruction_id"])


def write_leaderboard_files(out_dir: str) -> List[str]:
    """Writes `predictions.json` from the results files of `out_dir` when any episode has a pose log, and
    `predictions.jsonl` too when all those episodes are RxR ones (an instruction_id each); returns the paths."""
    records = _logged(read_results(out_dir))
    if not records:
        return []
    written = [os.path.join(out_dir, R2R_PREDICTIONS)]
    write_json_atomic(written[0], r2r_predictions(records))
    if all(r.get("instruction_id") is not None for r in records):
        written.append(os.path.join(out_dir, RXR_PREDICTIONS))
        write_lines_atomic(written[1], rxr_predictions(records))
    return written

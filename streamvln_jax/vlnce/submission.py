"""The VLN-CE leaderboard submission file, for splits whose goals are held back (the R2R-CE test split).

    {episode_id: [{"position": [x, y, z], "heading": h, "stop": bool}, ...], ...}

One entry after reset (the start pose) and one after every env.step, as VLN-CE's inference env records them:
the agent's position, its heading in radians (`heading` below) and whether STOP has been called. Stdlib + NumPy only (Python 3.9).
"""

from __future__ import annotations

import math
import os
from typing import Dict, Iterable, List, Sequence

import numpy as np

from streamvln_jax.vlnce.camera import quaternion_matrix
from streamvln_jax.vlnce.files import write_json_atomic
from streamvln_jax.vlnce.results import is_failed, merge_records, read_results

SUBMISSION = "submission.json"


def heading(quat_xyzw: Sequence[float]) -> float:
    """The agent's yaw about +y in radians, 0 facing -z, positive turning left (counter-clockwise seen from
    above), in (-pi, pi]: VLN-CE's atan2(v_x, -v_z) of v = R^T [0, 0, -1]."""
    inverse_forward = quaternion_matrix(quat_xyzw).T @ np.array([0.0, 0.0, -1.0])
    return float(math.atan2(inverse_forward[0], -inverse_forward[2]))


def path_entry(position: Sequence[float], quat_xyzw: Sequence[float], stop: bool) -> dict:
    return {"position": [float(v) for v in position], "heading": heading(quat_xyzw), "stop": bool(stop)}


def submission_from_records(records: Iterable[dict]) -> Dict[str, List[dict]]:
    """{episode_id: path} of every unfailed record that carries a `path` (one record per episode)."""
    return {str(r["episode_id"]): r["path"] for r in merge_records(records).values()
            if "path" in r and not is_failed(r)}


def write_submission(out_dir: str) -> str:
    """Writes `out_dir/submission.json` from the results files of `out_dir` (atomically); returns its path."""
    path = os.path.join(out_dir, SUBMISSION)
    write_json_atomic(path, submission_from_records(read_results(out_dir)))
    return path

"""VLN-CE episode metrics from a logged trajectory, in NumPy (docs/streamvln_facts.md, "Metrics").

No JAX here: the Habitat worker runs under another Python and scores episodes with this same code.
`metrics_jax.py` is the in-graph twin, tested equal to this module.
"""

from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence

import numpy as np

# docs/streamvln_facts.md, "Metrics": StreamVLN hard-codes 3.0
# for oracle success; VLN-CE's NDTW.SUCCESS_DISTANCE is 3.0.
ORACLE_SUCCESS_DISTANCE = 3.0
NDTW_DISTANCE = 3.0

METRIC_KEYS = (
    "distance_to_goal", "success", "oracle_success", "spl", "ndtw", "sdtw", "path_length", "steps",
    "oracle_navigation_error",
)
_NAN_IGNORED = ("ndtw", "sdtw")


def dtw_distance(a, b) -> float:
    """Exact DTW with 3-D Euclidean point cost: D[i,j] = c(i,j) + min(D[i-1,j], D[i,j-1], D[i-1,j-1]).

    Evaluated one anti-diagonal at a time (cells with i + j = k depend only on diagonals k-1 and k-2), so the
    Python loop has N + M iterations instead of N * M.
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 3)
    n, m = len(a), len(b)
    if n == 0 or m == 0:
        raise ValueError(f"dtw_distance needs non-empty sequences, got lengths {n} and {m}")
    cost = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
    table = np.full((n + 1, m + 1), np.inf)
    table[0, 0] = 0.0
    for k in range(2, n + m + 1):  # 1-indexed cells (i, j) with i + j = k
        i = np.arange(max(1, k - m), min(n, k - 1) + 1)
        j = k - i
        best = np.minimum(np.minimum(table[i - 1, j], table[i, j - 1]), table[i - 1, j - 1])
        table[i, j] = cost[i - 1, j - 1] + best
    return float(table[n, m])


def dedup_positions(positions) -> np.ndarray:
    """VLN-CE NDTW appends a position only if it differs (exactly) from the last appended one."""
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if len(positions) == 0:
        return positions
    keep = np.ones(len(positions), dtype=bool)
    keep[1:] = np.any(positions[1:] != positions[:-1], axis=1)
    return positions[keep]


def ndtw(positions, gt_locations, distance: float = NDTW_DISTANCE) -> float:
    """nDTW = exp(-DTW(Q, R) / (|R| * d_th)); |R| is the number of reference points
    (docs/streamvln_facts.md, "Metrics")."""
    reference = np.asarray(gt_locations, dtype=np.float64).reshape(-1, 3)
    return float(np.exp(-dtw_distance(dedup_positions(positions), reference) / (len(reference) * distance)))


def path_length(positions) -> float:
    """Sum of Euclidean 3-D steps (habitat SPL's P and VLN-CE PathLength)."""
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    return float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum())


def spl(success: float, start_geodesic: float, length: float) -> float:
    """success * L* / max(L*, P). Habitat divides 0/0 when L* = P = 0 (a stop at a start on the goal);
    we define that optimal case as 1 * success. A failure is 0 without evaluating the ratio."""
    if not success:
        return 0.0
    denominator = max(start_geodesic, length)
    return 1.0 if denominator <= 0.0 else float(start_geodesic / denominator)


def episode_metrics(
    positions,
    geodesic_to_goal,
    stopped: bool,
    gt_locations=None,
    success_distance: float = 3.0,
    *,
    oracle_success_distance: float = ORACLE_SUCCESS_DISTANCE,
    ndtw_distance: float = NDTW_DISTANCE,
) -> Dict[str, float]:
    """Metrics of one finished episode.

    positions [T+1, 3] and geodesic_to_goal [T+1] are logged at reset and after every env.step (STOP included);
    `stopped` says whether the episode ended with STOP (a step-limit timeout is not a success).
    """
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    geodesic = np.asarray(geodesic_to_goal, dtype=np.float64).reshape(-1)
    if len(positions) == 0 or len(positions) != len(geodesic):
        raise ValueError(
            f"positions ({len(positions)}) and geodesic_to_goal ({len(geodesic)}) must have the same "
            "non-zero length T+1"
        )
    final = float(geodesic[-1])
    success = float(bool(stopped) and final < success_distance)  # strict <, docs/streamvln_facts.md, "Metrics"
    length = path_length(positions)
    if gt_locations is None or len(gt_locations) == 0:
        ndtw_value = math.nan
    else:
        ndtw_value = ndtw(positions, gt_locations, ndtw_distance)
    return {
        "distance_to_goal": final,
        "success": success,
        "oracle_success": float(np.any(geodesic < oracle_success_distance)),  # includes the reset position
        "spl": spl(success, float(geodesic[0]), length),
        "ndtw": ndtw_value,
        "sdtw": success * ndtw_value,
        "path_length": length,
        "steps": int(len(positions) - 1),
        "oracle_navigation_error": float(geodesic.min()),
    }


# Undefined for an episode whose goal is unreachable (its start and goal on disconnected navmesh islands: an
# infinite geodesic). Such an episode scores success, oracle success, SPL and SDTW 0 (nothing can reach the goal;
# habitat's SPL would be 0 * inf / inf = NaN) and nDTW as usual (it needs no geodesic); its NE and oracle NE are
# left out of the means and the summary counts it in `unreachable_episodes`.
_GEODESIC_KEYS = ("distance_to_goal", "oracle_navigation_error")


def json_metrics(metrics: Dict[str, float]) -> Dict[str, Optional[float]]:
    """`metrics` for a strict JSON file: an undefined value (NaN nDTW without a reference path, infinite NE of
    an unreachable goal) becomes None (null)."""
    return {k: v if isinstance(v, int) or math.isfinite(v) else None for k, v in metrics.items()}


def _defined(value) -> bool:
    return value is not None and math.isfinite(float(value))


def summarize(results: Sequence[dict]) -> Dict[str, float]:
    """Means over episodes. Accepts metric dicts or result records with a `metrics` dict.

    `episodes` counts the scored ones; ndtw / sdtw average the episodes where they are defined (`ndtw_episodes`),
    NE and oracle NE those whose goal is reachable (`unreachable_episodes` counts the others). Records of failed
    episodes (an `error` field) and unscored ones (`metrics` None: a split without goals) are left out of the
    means and counted in `failed_episodes` / `unscored_episodes` when there are any.
    """
    failed = sum(1 for r in results if r.get("error"))
    unscored = sum(1 for r in results if not r.get("error") and "metrics" in r and r["metrics"] is None)
    rows: List[dict] = [r["metrics"] if isinstance(r.get("metrics"), dict) else r for r in results
                        if not r.get("error") and not ("metrics" in r and r["metrics"] is None)]
    summary: Dict[str, float] = {"episodes": len(rows)}
    if failed:
        summary["failed_episodes"] = failed
    if unscored:
        summary["unscored_episodes"] = unscored
    unreachable = sum(1 for r in rows if "distance_to_goal" in r and not _defined(r["distance_to_goal"]))
    if unreachable:
        summary["unreachable_episodes"] = unreachable
    for key in METRIC_KEYS:
        values = np.array([math.nan if r[key] is None else float(r[key]) for r in rows if key in r], np.float64)
        if key in _NAN_IGNORED or key in _GEODESIC_KEYS:
            values = values[np.isfinite(values)]
        if key in _NAN_IGNORED:
            summary[f"{key}_episodes"] = int(len(values))
        summary[key] = float(values.mean()) if len(values) else math.nan
    return summary


def format_summary(summary: Dict[str, float]) -> str:
    """One line in the papers' units: NE in metres, rates in percent."""
    def pct(key: str) -> str:
        value = summary.get(key)
        return "nan" if value is None or value != value else f"{100.0 * value:.1f}"

    ne = summary.get("distance_to_goal")
    ne = math.nan if ne is None else ne  # summary.json writes an undefined mean as null
    return (
        f"episodes {summary.get('episodes', 0)}  NE {ne:.2f}  OS {pct('oracle_success')}  SR {pct('success')}  "
        f"SPL {pct('spl')}  nDTW {pct('ndtw')}  SDTW {pct('sdtw')}"
    ) + (f"  FAILED {summary['failed_episodes']} (not in the means)" if summary.get("failed_episodes") else "") + (
        f"  unscored {summary['unscored_episodes']}" if summary.get("unscored_episodes") else "") + (
        f"  unreachable goal {summary['unreachable_episodes']} (not in NE)" if summary.get("unreachable_episodes")
        else "")


"""R2R-CE and RxR-CE episode files: loading, validation and writing (docs/streamvln_facts.md, "Episode files").

Stdlib + NumPy only and Python 3.9 compatible: the simulator, the JAX runner and the Habitat worker (which runs
under habitat's own Python) all read episodes through this module.
"""

from __future__ import annotations

import gzip
import json
import math
import os
from dataclasses import dataclass, field
from typing import Any, Dict, Iterable, List, Optional, Sequence

from streamvln_jax.errors import UserError
from streamvln_jax.vlnce.files import write_json_atomic

RXR_ROLES = ("guide", "follower")
DEFAULT_RXR_ROLES = ("guide",)  # VLN-CE's RxR loader reads the guide annotations unless told otherwise
RXR_LANGUAGES = ("en-US", "en-IN", "hi-IN", "te-IN")


@dataclass
class Episode:
    """One VLN-CE episode. Ids are strings, as VLN-CE casts them; positions are world frame, y up."""

    episode_id: str
    trajectory_id: str
    scene_id: str
    start_position: List[float]
    # [x, y, z, w]; identity faces -z (docs/streamvln_facts.md, "Camera, pose and intrinsics")
    start_rotation: List[float]
    goal_position: List[float]
    goal_radius: float
    reference_path: List[List[float]]
    instruction: str
    instruction_tokens: List[Any] = field(default_factory=list)
    geodesic_distance: Optional[float] = None  # R2R `info.geodesic_distance`; absent in RxR
    language: Optional[str] = None  # RxR only, e.g. "en-US"
    role: Optional[str] = None  # RxR only, "guide" or "follower"
    instruction_id: Optional[str] = None  # RxR only
    gt_locations: Optional[List[List[float]]] = None  # from the `_gt` file; nDTW's reference R
    gt_actions: Optional[List[int]] = None
    gt_forward_steps: Optional[int] = None
    info: Dict[str, Any] = field(default_factory=dict)
    # RxR instruction keys we do not interpret (annotator_id, edit_distance, timed_instruction, ...), kept so
    # that a written file round-trips.
    instruction_extra: Dict[str, Any] = field(default_factory=dict)
    # False for a split published without `goals` and `reference_path` (the R2R-CE test split): goal_position
    # and reference_path are then empty, goal_radius NaN, and nothing can be scored (require_goals).
    has_goal: bool = True

    @property
    def scene_name(self) -> str:
        """`mp3d/<scan>/<scan>.glb` -> `<scan>`."""
        return os.path.splitext(os.path.basename(self.scene_id))[0]


# ----------------------------------------------------------------------------------------------------------------
# Reading


def _read_json(path: str) -> Any:
    """Reads `.json.gz` or plain `.json` (detected by the gzip magic bytes)."""
    if not os.path.isfile(path):
        raise UserError(f"{path}: episode file not found")
    try:
        with open(path, "rb") as handle:
            raw = handle.read()
        if raw[:2] == b"\x1f\x8b":
            raw = gzip.decompress(raw)
        return json.loads(raw.decode("utf-8"))
    except (OSError, EOFError, ValueError) as err:  # ValueError covers JSON and unicode errors
        raise UserError(f"{path}: cannot read JSON ({err})") from None


class _EpisodeReader:
    """Validates one episode dict; every error names the file, the episode and the field."""

    def __init__(self, path: str, index: int, raw: Any):
        self.path = path
        self.raw = raw
        self.where = f"{path}: episode #{index}"
        if not isinstance(raw, dict):
            raise UserError(f"{self.where}: expected an object, got {type(raw).__name__}")
        if "episode_id" in raw:
            self.where = f"{path}: episode {raw['episode_id']!r}"

    def fail(self, key: str, message: str) -> UserError:
        return UserError(f"{self.where}: field '{key}' {message}")

    def get(self, key: str, container: Optional[dict] = None, prefix: str = "") -> Any:
        container = self.raw if container is None else container
        if key not in container:
            raise self.fail(prefix + key, "is missing")
        return container[key]

    def ident(self, key: str) -> str:
        value = self.get(key)
        if isinstance(value, bool) or not isinstance(value, (int, str)):
            raise self.fail(key, f"must be an int or a string, got {value!r}")
        return str(value)

    def vector(self, key: str, value: Any, length: int) -> List[float]:
        ok = isinstance(value, (list, tuple)) and len(value) == length
        ok = ok and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
        if not ok or not all(math.isfinite(v) for v in value):
            raise self.fail(key, f"must be {length} finite numbers, got {value!r}")
        return [float(v) for v in value]

    def points(self, key: str, value: Any) -> List[List[float]]:
        if not isinstance(value, (list, tuple)) or len(value) == 0:
            raise self.fail(key, f"must be a non-empty list of [x, y, z], got {value!r}")
        return [self.vector(f"{key}[{i}]", p, 3) for i, p in enumerate(value)]

    def goal(self) -> tuple:
        if self.raw.get("goals") is None and self.raw.get("reference_path") is None:
            return [], math.nan  # a test split: the goals are held back by the benchmark
        goals = self.get("goals")
        if not isinstance(goals, list) or not goals or not isinstance(goals[0], dict):
            raise self.fail("goals", f"must be a non-empty list of {{position, radius}}, got {goals!r}")
        position = self.vector("goals[0].position", self.get("position", goals[0], "goals[0]."), 3)
        radius = goals[0].get("radius", 3.0)
        if radius is None:
            radius = 3.0
        if isinstance(radius, bool) or not isinstance(radius, (int, float)):
            raise self.fail("goals[0].radius", f"must be a number, got {radius!r}")
        return position, float(radius)

    def episode(self) -> Episode:
        raw = self.raw
        episode_id = self.ident("episode_id")
        trajectory_id = self.ident("trajectory_id") if "trajectory_id" in raw else episode_id
        scene_id = self.get("scene_id")
        if not isinstance(scene_id, str) or not scene_id:
            raise self.fail("scene_id", f"must be a non-empty string, got {scene_id!r}")
        goal_position, goal_radius = self.goal()
        instruction = self.get("instruction")
        if not isinstance(instruction, dict):
            raise self.fail("instruction", "must be an object with 'instruction_text'")
        text = self.get("instruction_text", instruction, "instruction.")
        if not isinstance(text, str):
            raise self.fail("instruction.instruction_text", f"must be a string, got {text!r}")
        tokens = instruction.get("instruction_tokens") or []
        if not isinstance(tokens, list):
            raise self.fail("instruction.instruction_tokens", f"must be a list, got {tokens!r}")
        info = raw.get("info") or {}
        if not isinstance(info, dict):
            raise self.fail("info", f"must be an object, got {info!r}")
        geodesic = info.get("geodesic_distance")
        if geodesic is not None and (isinstance(geodesic, bool) or not isinstance(geodesic, (int, float))):
            raise self.fail("info.geodesic_distance", f"must be a number, got {geodesic!r}")
        known = {"instruction_text", "instruction_tokens", "language", "instruction_id"}
        instruction_id = instruction.get("instruction_id")
        return Episode(
            episode_id=episode_id,
            trajectory_id=trajectory_id,
            scene_id=scene_id,
            start_position=self.vector("start_position", self.get("start_position"), 3),
            start_rotation=self.vector("start_rotation", self.get("start_rotation"), 4),
            goal_position=goal_position,
            goal_radius=goal_radius,
            reference_path=self.points("reference_path", self.get("reference_path")) if goal_position else [],
            instruction=text,
            instruction_tokens=list(tokens),
            geodesic_distance=None if geodesic is None else float(geodesic),
            language=instruction.get("language"),
            role=info.get("role"),
            instruction_id=None if instruction_id is None else str(instruction_id),
            info=dict(info),
            instruction_extra={k: v for k, v in instruction.items() if k not in known},
            has_goal=bool(goal_position),
        )


def _episodes_from_file(path: str) -> List[Episode]:
    data = _read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("episodes"), list):
        raise UserError(f"{path}: expected a top-level object with an 'episodes' list")
    vocab = data.get("instruction_vocab")
    if vocab is not None and not isinstance(vocab, dict):
        raise UserError(f"{path}: field 'instruction_vocab' must be an object")
    episodes = [_EpisodeReader(path, i, raw).episode() for i, raw in enumerate(data["episodes"])]
    seen = set()
    for episode in episodes:
        if episode.episode_id in seen:
            raise UserError(f"{path}: episode id {episode.episode_id!r} appears twice")
        seen.add(episode.episode_id)
    return episodes


def default_scenes_dir(episodes_path: str) -> str:
    """The scene folder of an episode file in make-episodes' layout: DIR/episodes/<split>/<file> -> DIR/scenes."""
    split_dir = os.path.dirname(os.path.abspath(episodes_path))
    return os.path.join(os.path.dirname(os.path.dirname(split_dir)), "scenes")


def require_goals(episodes: Sequence[Episode], what: str = "metrics") -> None:
    """Raises UserError naming the first episode without goals: `what` needs them (a test split has none)."""
    missing = [e for e in episodes if not e.has_goal]
    if missing:
        raise UserError(f"episode {missing[0].episode_id!r} (and {len(missing) - 1} more) has no 'goals' / "
                        f"'reference_path' (a test split): {what} cannot be computed without them; the Habitat "
                        "worker writes the leaderboard submission file for such a split instead")


def filter_episodes(episodes: Sequence[Episode], episode_ids: Optional[Sequence[str]] = None,
                    scenes: Optional[Sequence[str]] = None) -> List[Episode]:
    """Keeps the listed episode ids and/or scenes (a scan name `<scan>` or the full scene_id), in file order.
    A listed id or scene that matches nothing is an error naming it (a typo would otherwise run nothing)."""
    kept = list(episodes)
    if episode_ids is not None:
        wanted = [str(i) for i in episode_ids]
        unknown = sorted(set(wanted) - {e.episode_id for e in kept})
        if unknown:
            raise UserError(f"episode id(s) {', '.join(unknown[:5])} not in the episode file")
        kept = [e for e in kept if e.episode_id in set(wanted)]
    if scenes is not None:
        wanted_scenes = set(scenes)
        known = {e.scene_name for e in episodes} | {e.scene_id for e in episodes}
        unknown = sorted(wanted_scenes - known)
        if unknown:
            raise UserError(f"scene(s) {', '.join(unknown[:5])} not in the episode file (use the scan name, "
                            f"e.g. {sorted(known)[0]!r}, or the scene_id)")
        kept = [e for e in kept if e.scene_name in wanted_scenes or e.scene_id in wanted_scenes]
    return kept


def _stem(path: str) -> str:
    for suffix in (".json.gz", ".json"):
        if path.endswith(suffix):
            return path[: -len(suffix)]
    return path


def gt_path_candidates(path: str, roles: Iterable[str] = ()) -> List[str]:
    """Where VLN-CE keeps the gt file beside an episode file: `{split}_gt.json.gz` (R2R, and RxR's
    `{split}_{role}.json.gz` -> `{split}_{role}_gt.json.gz`), else `{split}_{role}_gt.json.gz`."""
    stem = _stem(path)
    candidates = [stem + "_gt.json.gz", stem + "_gt.json"]
    candidates += [f"{stem}_{role}_gt.json.gz" for role in roles]
    return candidates


def load_gt(path: str) -> Dict[str, dict]:
    """Reads a `_gt` file: `{episode_id: {"locations", "actions", "forward_steps"}}`
    (docs/streamvln_facts.md, "Episode files")."""
    data = _read_json(path)
    if not isinstance(data, dict):
        raise UserError(f"{path}: expected an object keyed by episode id")
    for key, entry in data.items():
        if not isinstance(entry, dict) or "locations" not in entry:
            raise UserError(f"{path}: episode {key!r}: field 'locations' is missing")
        locations = entry["locations"]
        if not isinstance(locations, list) or not all(
            isinstance(p, (list, tuple)) and len(p) == 3 for p in locations
        ):
            raise UserError(f"{path}: episode {key!r}: field 'locations' must be a list of [x, y, z]")
    return {str(k): v for k, v in data.items()}


def _attach_gt(episodes: List[Episode], gt: Dict[str, dict]) -> None:
    for episode in episodes:
        entry = gt.get(episode.episode_id)
        if entry is None:
            continue
        episode.gt_locations = [[float(v) for v in p] for p in entry["locations"]]
        actions = entry.get("actions")
        episode.gt_actions = None if actions is None else [int(a) for a in actions]
        forward = entry.get("forward_steps")
        episode.gt_forward_steps = None if forward is None else int(forward)


def _expand_role_paths(path: str, roles: Optional[Sequence[str]]) -> List[str]:
    """`.../{split}_{role}.json.gz` with a literal `{role}` loads one file per role, as VLN-CE's RxR loader does."""
    if "{role}" not in path:
        return [path]
    return [path.replace("{role}", role) for role in (roles or ["guide"])]


def load_episodes(
    path: str,
    gt_path: Optional[str] = None,
    languages: Optional[Sequence[str]] = None,
    roles: Optional[Sequence[str]] = None,
) -> List[Episode]:
    """Loads R2R-CE or RxR-CE episodes (docs/streamvln_facts.md, "Episode files").

    `path` may contain a literal `{role}` (RxR), expanded over `roles` (default guide). The gt file is found
    beside each file when `gt_path` is None; its absence is fine (gt fields stay None, nDTW is NaN).
    `languages` / `roles` keep only episodes whose instruction language / `info.role` is listed (RXR_LANGUAGES,
    RXR_ROLES; another value is an error); episodes with no language (R2R) or no role never match a given filter.
    """
    path = os.fspath(path)
    for kind, given, known in (("language", languages, RXR_LANGUAGES), ("role", roles, RXR_ROLES)):
        unknown = sorted(set(given or ()) - set(known))
        if unknown:
            raise UserError(f"unknown RxR {kind}(s) {', '.join(unknown)}: choose from {', '.join(known)}")
    episodes: List[Episode] = []
    for file_path in _expand_role_paths(path, roles):
        file_episodes = _episodes_from_file(file_path)
        if gt_path is not None:
            _attach_gt(file_episodes, load_gt(os.fspath(gt_path)))
        else:
            file_roles = sorted({e.role for e in file_episodes if e.role})
            found = [p for p in gt_path_candidates(file_path, file_roles) if os.path.isfile(p)]
            if found:
                _attach_gt(file_episodes, load_gt(found[0]))
        episodes.extend(file_episodes)
    if languages is not None:
        wanted = set(languages)
        episodes = [e for e in episodes if e.language in wanted]
    if roles is not None:
        wanted = set(roles)
        episodes = [e for e in episodes if e.role in wanted]
    return episodes


# ----------------------------------------------------------------------------------------------------------------
# Writing


def _file_id(value: str) -> Any:
    """R2R-CE stores numeric ids as ints (docs/streamvln_facts.md, "Episode files")."""
    return int(value) if value.isdigit() and str(int(value)) == value else value


def vocab_dict(word_list: Sequence[str]) -> dict:
    """The `instruction_vocab` object of VLN-CE's R2R files (habitat's VocabDict reads `word_list`)."""
    words = list(word_list)
    stoi = {word: i for i, word in enumerate(words)}
    return {
        "word_list": words,
        "word2idx_dict": stoi,
        "itos": words,
        "stoi": stoi,
        "num_vocab": len(words),
        "UNK_INDEX": stoi.get("<unk>"),
        "PAD_INDEX": stoi.get("<pad>"),
    }


def _common_fields(episode: Episode, ids: Any) -> dict:
    record = {
        "episode_id": ids(episode.episode_id),
        "trajectory_id": ids(episode.trajectory_id),
        "scene_id": episode.scene_id,
        "start_position": [float(v) for v in episode.start_position],
        "start_rotation": [float(v) for v in episode.start_rotation],
    }
    if episode.has_goal:  # a test split's file has neither key
        record["goals"] = [{"position": [float(v) for v in episode.goal_position],
                            "radius": float(episode.goal_radius)}]
        record["reference_path"] = [[float(v) for v in p] for p in episode.reference_path]
    return record


def _r2r_record(episode: Episode) -> dict:
    record = _common_fields(episode, _file_id)
    info = dict(episode.info)
    if episode.geodesic_distance is not None:
        info["geodesic_distance"] = float(episode.geodesic_distance)
    record["info"] = info
    record["instruction"] = {
        "instruction_text": episode.instruction,
        "instruction_tokens": list(episode.instruction_tokens),
    }
    record["start_room"] = None
    record["shortest_paths"] = None
    return record


def _rxr_record(episode: Episode, role: str) -> dict:
    record = _common_fields(episode, str)
    info = {k: v for k, v in episode.info.items() if k != "geodesic_distance"}
    info["role"] = role
    record["info"] = info
    instruction = dict(episode.instruction_extra)
    instruction.update(
        instruction_text=episode.instruction,
        instruction_id=episode.instruction_id if episode.instruction_id is not None else episode.episode_id,
        language=episode.language if episode.language is not None else "en-US",
        instruction_tokens=list(episode.instruction_tokens),
    )
    record["instruction"] = instruction
    return record


def _gt_record(episodes: Sequence[Episode]) -> dict:
    out = {}
    for episode in episodes:
        if episode.gt_locations is None:
            continue
        out[episode.episode_id] = {
            "locations": [[float(v) for v in p] for p in episode.gt_locations],
            "actions": [int(a) for a in (episode.gt_actions or [])],
            "forward_steps": int(episode.gt_forward_steps or 0),
        }
    return out


def write_r2r(out_dir: str, split: str, episodes: Sequence[Episode], word_list: Sequence[str]) -> tuple:
    """Writes `{out_dir}/{split}/{split}.json.gz` and `{split}_gt.json.gz` in the R2R-CE schema; returns both paths."""
    folder = os.path.join(os.fspath(out_dir), split)
    os.makedirs(folder, exist_ok=True)
    episode_path = os.path.join(folder, f"{split}.json.gz")
    gt_path = os.path.join(folder, f"{split}_gt.json.gz")
    payload = {"episodes": [_r2r_record(e) for e in episodes], "instruction_vocab": vocab_dict(word_list)}
    write_json_atomic(episode_path, payload, compress=True)
    write_json_atomic(gt_path, _gt_record(episodes), compress=True)
    return episode_path, gt_path


def write_rxr(out_dir: str, split: str, episodes: Sequence[Episode], role: str = "guide") -> tuple:
    """Writes `{out_dir}/{split}/{split}_{role}.json.gz` and `{split}_{role}_gt.json.gz` (RxR-CE schema: string
    ids, `info.role`, language and instruction_id, no vocab); returns both paths."""
    if role not in RXR_ROLES:
        raise UserError(f"RxR role must be one of {RXR_ROLES}, got {role!r}")
    folder = os.path.join(os.fspath(out_dir), split)
    os.makedirs(folder, exist_ok=True)
    episode_path = os.path.join(folder, f"{split}_{role}.json.gz")
    gt_path = os.path.join(folder, f"{split}_{role}_gt.json.gz")
    write_json_atomic(episode_path, {"episodes": [_rxr_record(e, role) for e in episodes]}, compress=True)
    write_json_atomic(gt_path, _gt_record(episodes), compress=True)
    return episode_path, gt_path

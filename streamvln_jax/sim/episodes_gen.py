"""Episode generation for GridWorld-CE (docs/streamvln_facts.md, "GridWorld-CE design"): start/goal pairs at 5-20 m
geodesic whose paths bend, reference paths resampled every 2-2.5 m along the string-pulled shortest path,
templated English instructions, and the greedy oracle's gt locations/actions, written in the R2R-CE and RxR-CE
schemas through `streamvln_jax.vlnce.episodes`."""

from __future__ import annotations

import functools
import math
import os
import re

import numpy as np

from streamvln_jax.sim import scene as scene_lib
from streamvln_jax.sim.geodesic import distance_field, grid_graph
from streamvln_jax.vlnce.episodes import Episode, write_r2r, write_rxr

MIN_GEODESIC, MAX_GEODESIC = 5.0, 20.0
MAX_STRAIGHTNESS = 0.9  # Euclidean / geodesic below this, so paths bend
VIEWPOINT_SPACING = (2.0, 2.5)
OBJECT_NEAR = 1.2  # a landmark is "passed" when the path comes this close (m)
START_TURN_DEGREES = 30.0  # with describe_start_turn, a start heading farther than this from the path is described

# ------------------------------------------------------------------------------------------------------------
# Instruction lexicon (kept small: the tiny model must learn from it)

OPENINGS_OUT = ("walk out of the {room}", "exit the {room}", "leave the {room}")
OPENINGS_IN = ("walk through the {room}", "go forward in the {room}")
TURNS = {"left": ("turn left", "go left"), "right": ("turn right", "go right")}
# With name_turn_amount, the opening turn says how far, by the start heading's angle to the path (degrees, at
# most). Its words are outside instruction_corpus(), so that the tiny tokenizer stays the one of every other run;
# the byte-level tokenizer spells them from pieces.
START_TURN_AMOUNTS = ((60.0, "turn slightly {side}"), (120.0, "turn {side}"), (180.0, "turn around to the {side}"))
PASS = ("past the {obj}", "go past the {obj}", "walk by the {obj}")
ENTER = ("enter the {room}", "go into the {room}")
STOP_NEAR = ("stop next to the {obj}", "wait by the {obj}")
STOP_IN = ("stop in the {room}", "wait in the {room}")
SPECIAL_TOKENS = ("<pad>", "<unk>")


def _words(text: str) -> list:
    return re.findall(r"[a-z]+|[.,]", text.lower())


def instruction_corpus() -> list:
    """Every word the templates can produce (the vocabulary a tiny tokenizer is trained on), sorted."""
    phrases = list(OPENINGS_OUT + OPENINGS_IN + PASS + ENTER + STOP_NEAR + STOP_IN) + [p for v in TURNS.values() for p in v]
    words = {w for p in phrases for w in _words(p.replace("{room}", "").replace("{obj}", ""))}
    words |= {w for r in scene_lib.ROOM_TYPES for w in _words(r)}
    words |= {w for c in scene_lib.COLOURS for w in _words(c)}
    words |= {w for c, _, _ in scene_lib.OBJECT_CATEGORIES for w in _words(c)}
    words |= {"then", "and", ".", ","}
    return sorted(words)


def word_list() -> list:
    return list(SPECIAL_TOKENS) + instruction_corpus()


def tokenize(text: str, words: list) -> list:
    index = {w: i for i, w in enumerate(words)}
    return [index.get(w, index["<unk>"]) for w in _words(text)]


# ------------------------------------------------------------------------------------------------------------
# Paths


def descent_path(field: np.ndarray, navigable: np.ndarray, start_ij) -> np.ndarray:
    """Cells from start_ij to the field's source by steepest descent over the 8 neighbours."""
    path = [tuple(start_ij)]
    nx, nz = field.shape
    seen = {tuple(start_ij)}
    while True:
        i, j = path[-1]
        best, best_val = None, field[i, j]
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                a, b = i + di, j + dj
                if (di or dj) and 0 <= a < nx and 0 <= b < nz and field[a, b] < best_val and (a, b) not in seen:
                    best, best_val = (a, b), field[a, b]
        if best is None:
            return np.array(path)
        path.append(best)
        seen.add(best)


def line_of_sight(navigable: np.ndarray, a, b, step: float = 0.25) -> bool:
    """Every sample (in cell units, spaced `step`) of the segment a-b lies on navigable cells."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(2, int(np.ceil(np.linalg.norm(b - a) / step)) + 1)
    pts = a + (b - a) * np.linspace(0, 1, n)[:, None]
    ij = np.floor(pts).astype(int)
    return bool(navigable[ij[:, 0], ij[:, 1]].all())


def string_pull(navigable: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Greedy farthest-visible simplification of a cell path (centres, cell units)."""
    centres = cells + 0.5
    out, k = [centres[0]], 0
    while k < len(centres) - 1:
        nxt = k + 1
        for m in range(len(centres) - 1, k, -1):
            if line_of_sight(navigable, centres[k], centres[m]):
                nxt = m
                break
        out.append(centres[nxt])
        k = nxt
    return np.array(out)


def resample(polyline: np.ndarray, spacing: float) -> np.ndarray:
    """Points every `spacing` along a polyline, its first and last points included (the last gap may be short)."""
    seg = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    total = float(seg.sum())
    count = max(1, int(np.ceil(total / spacing - 1e-9)))  # gaps never exceed `spacing`
    targets = np.linspace(0, total, count + 1)
    cum = np.r_[0, np.cumsum(seg)]
    out = []
    for t in targets:
        s = min(np.searchsorted(cum, t, side="right") - 1, len(seg) - 1)
        frac = 0.0 if seg[s] == 0 else (t - cum[s]) / seg[s]
        out.append(polyline[s] + frac * (polyline[s + 1] - polyline[s]))
    return np.array(out)


# ------------------------------------------------------------------------------------------------------------
# Instructions


def _object_name(scene, k: int) -> str:
    return f"{scene_lib.COLOURS[int(scene.object_colour[k])]} {scene_lib.OBJECT_CATEGORIES[int(scene.object_category[k])][0]}"


def _room_name(scene, k: int) -> str:
    return scene_lib.ROOM_TYPES[int(scene.room_types[k])]


def _room_at(scene, xz) -> int:
    ij = scene_lib.world_to_cell(scene, xz)
    return int(scene.room_ids[ij[0], ij[1]])


def _object_distance(scene, k: int, xz) -> float:
    x0, z0, x1, z1 = scene.object_boxes[k]
    dx = max(x0 - xz[0], 0.0, xz[0] - x1)
    dz = max(z0 - xz[1], 0.0, xz[1] - z1)
    return math.hypot(dx, dz)


def path_events(scene, dense_xz: np.ndarray, viewpoints_xz: np.ndarray) -> list:
    """Ordered events along a path: ("turn", "left"/"right"), ("room", room index), ("object", index)."""
    events = []  # (arc position, kind, value)
    arc = np.r_[0, np.cumsum(np.linalg.norm(np.diff(dense_xz, axis=0), axis=1))]
    rooms = [_room_at(scene, p) for p in dense_xz]
    for k in range(1, len(rooms)):
        if rooms[k] != rooms[k - 1] and rooms[k] >= 0 and rooms[k] not in [e[2] for e in events if e[1] == "room"]:
            events.append((arc[k], "room", rooms[k]))
    varc = np.r_[0, np.cumsum(np.linalg.norm(np.diff(viewpoints_xz, axis=0), axis=1))]
    for k in range(1, len(viewpoints_xz) - 1):
        a, b = viewpoints_xz[k] - viewpoints_xz[k - 1], viewpoints_xz[k + 1] - viewpoints_xz[k]
        cross = a[0] * b[1] - a[1] * b[0]  # x-z plane seen from above (y up): z x -> cross>0 is a right turn
        angle = math.degrees(math.atan2(abs(cross), float(a @ b)))
        if angle > 35:
            events.append((varc[k], "turn", "right" if cross > 0 else "left"))
    for obj in range(scene.num_objects):
        d = [_object_distance(scene, obj, p) for p in dense_xz]
        k = int(np.argmin(d))
        if d[k] < OBJECT_NEAR and arc[k] < arc[-1] - 1.0:
            events.append((arc[k], "object", obj))
    events.sort(key=lambda e: e[0])
    return [(kind, value) for _, kind, value in events]


def start_offset(yaw: float, viewpoints_xz: np.ndarray) -> float:
    """The start heading `yaw` relative to the path's first segment, in radians in [-pi, pi): positive when the
    heading is to the left of it (yaw grows turning left, seen from above)."""
    d = viewpoints_xz[1] - viewpoints_xz[0]
    return (yaw - math.atan2(-d[0], -d[1]) + math.pi) % (2 * math.pi) - math.pi  # the segment's yaw: forward = d


def start_turn(yaw: float, viewpoints_xz: np.ndarray) -> str | None:
    """"left" or "right": the shorter way from the start heading onto the path's first segment, when they are more
    than START_TURN_DEGREES apart; None when the start faces the path."""
    offset = start_offset(yaw, viewpoints_xz)
    if abs(math.degrees(offset)) <= START_TURN_DEGREES:
        return None
    return "right" if offset > 0 else "left"


def start_turn_phrase(offset_degrees: float, side: str) -> str:
    """The opening turn naming its amount (START_TURN_AMOUNTS) for a start heading `offset_degrees` from the path."""
    return next(p for limit, p in START_TURN_AMOUNTS if abs(offset_degrees) <= limit).format(side=side)


def make_instruction(rng, scene, dense_xz: np.ndarray, viewpoints_xz: np.ndarray, opening: str | None = None) -> str:
    """"Walk out of the bedroom, turn left, go past the red sofa and stop next to the wooden table." The clauses
    follow the order in which rooms, turns and landmarks are met, after `opening` if given (the turn onto the path,
    as a person describing the start would say it: "Turn right, walk out of ...")."""
    pick = lambda options: options[int(rng.integers(len(options)))]  # noqa: E731
    start_room, goal_room = _room_at(scene, dense_xz[0]), _room_at(scene, dense_xz[-1])
    clauses = [opening] if opening else []
    opening_room = pick(OPENINGS_OUT if start_room != goal_room else OPENINGS_IN)
    clauses.append(opening_room.format(room=_room_name(scene, start_room)))
    for kind, value in path_events(scene, dense_xz, viewpoints_xz)[:6]:
        if kind == "turn":
            clauses.append(pick(TURNS[value]))
        elif kind == "room" and value != start_room:
            clauses.append(pick(ENTER).format(room=_room_name(scene, value)))
        elif kind == "object":
            clauses.append(pick(PASS).format(obj=_object_name(scene, value)))
    near = [k for k in range(scene.num_objects) if _object_distance(scene, k, dense_xz[-1]) < 1.5]
    if near:
        closest = min(near, key=lambda k: _object_distance(scene, k, dense_xz[-1]))
        ending = pick(STOP_NEAR).format(obj=_object_name(scene, closest))
    else:
        ending = pick(STOP_IN).format(room=_room_name(scene, goal_room))
    clauses = [c for i, c in enumerate(clauses) if i == 0 or c != clauses[i - 1]]
    text = ", ".join(clauses) + " and " + ending + "."
    return text[0].upper() + text[1:]


# ------------------------------------------------------------------------------------------------------------
# Start / goal sampling


def sample_path(rng, scene, graph, main_component: np.ndarray, tries: int = 40,
                geodesic_range: tuple = (MIN_GEODESIC, MAX_GEODESIC)):
    """A (start_xz, goal_xz, geodesic, dense path xz, viewpoints xz) with a bending shortest path whose length is
    within geodesic_range (5-20 m by default), or None."""
    low, high = geodesic_range
    navigable = np.asarray(scene.navigable)
    cells = np.argwhere(main_component & (np.asarray(scene.obstacle_distance) >= 0.15))
    origin, res = np.asarray(scene.origin, float), float(scene.res)
    for attempt in range(tries):
        start_ij = cells[rng.integers(len(cells))]
        start_xz = scene_lib.cell_to_world(scene, start_ij)
        field = distance_field(navigable, origin, res, start_xz, graph=graph)
        geo = field[cells[:, 0], cells[:, 1]]
        euclid = np.linalg.norm(scene_lib.cell_to_world(scene, cells) - start_xz, axis=1)
        straightness = MAX_STRAIGHTNESS if attempt < tries // 2 else 0.97
        ok = (geo >= low) & (geo <= high) & (euclid < straightness * geo)
        if not ok.any():
            continue
        goal_ij = cells[rng.choice(np.flatnonzero(ok))]
        goal_xz = scene_lib.cell_to_world(scene, goal_ij)
        cell_path = descent_path(field, navigable, goal_ij)[::-1]  # start -> goal
        pulled = string_pull(navigable, cell_path)
        polyline = np.r_[[start_xz], pulled[1:-1] * res + origin, [goal_xz]]
        viewpoints = resample(polyline, float(rng.uniform(*VIEWPOINT_SPACING)))
        dense = resample(polyline, 0.1)
        return start_xz, goal_xz, float(field[goal_ij[0], goal_ij[1]]), dense, viewpoints
    return None


def main_component(scene) -> np.ndarray:
    from scipy import ndimage

    labels, n = ndimage.label(np.asarray(scene.navigable))
    if n == 0:
        raise RuntimeError("scene has no navigable cells")
    sizes = np.bincount(labels.ravel())[1:]
    return labels == (1 + int(np.argmax(sizes)))


def scene_id(name: str) -> str:
    return f"gridworld/{name}/{name}.npz"


def generate_scene_episodes(rng, scene, name: str, count: int, first_id: int, words: list,
                            geodesic_range: tuple = (MIN_GEODESIC, MAX_GEODESIC),
                            describe_start_turn: bool = False, name_turn_amount: bool = False) -> list:
    """`count` Episodes (without gt) in `scene`, ids from `first_id`; with describe_start_turn, an instruction
    whose start heading is turned away from the path opens with the turn onto it, and with name_turn_amount that
    turn says how far ("turn slightly left", "turn around to the right")."""

    graph = grid_graph(np.asarray(scene.navigable), float(scene.res))
    component = main_component(scene)
    y = float(scene.floor_y)
    episodes = []
    while len(episodes) < count:
        sample = sample_path(rng, scene, graph, component, geodesic_range=geodesic_range)
        if sample is None:
            raise RuntimeError(f"scene {name}: no start/goal pair at {geodesic_range[0]}-{geodesic_range[1]} m geodesic")
        start_xz, goal_xz, geodesic, dense, viewpoints = sample
        d = viewpoints[1] - viewpoints[0]
        yaw = math.atan2(-d[0], -d[1]) + float(rng.uniform(-math.pi, math.pi)) * float(rng.random() < 0.5)
        eid = first_id + len(episodes)
        side = start_turn(yaw, viewpoints) if describe_start_turn else None
        # the phrase is drawn from its own stream: the option changes no episode's path or other clauses
        if side and name_turn_amount:
            opening = start_turn_phrase(math.degrees(start_offset(yaw, viewpoints)), side)
        else:
            opening = TURNS[side][int(np.random.default_rng(eid).integers(2))] if side else None
        text = make_instruction(rng, scene, dense, viewpoints, opening)
        episodes.append(
            Episode(
                episode_id=str(eid), trajectory_id=str(eid), scene_id=scene_id(name),
                start_position=[float(start_xz[0]), y, float(start_xz[1])],
                start_rotation=[0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2)],
                goal_position=[float(goal_xz[0]), y, float(goal_xz[1])], goal_radius=3.0,
                reference_path=[[float(p[0]), y, float(p[1])] for p in viewpoints],
                instruction=text, instruction_tokens=tokenize(text, words), geodesic_distance=geodesic,
                language="en-US", instruction_id=str(eid), info={"geodesic_distance": geodesic},
            )
        )
    return episodes


def attach_oracle_gt(params, scene, episodes: list, goal_radius: float = 0.25) -> list:
    """Runs the greedy oracle on every episode (jitted, vmapped over the scene's episodes) and stores
    gt_locations (positions appended when they change, the start first), gt_actions (up to and including STOP)
    and gt_forward_steps. Returns the per-episode (success, spl) of the oracle."""
    import jax

    from streamvln_jax.sim import core

    arrays = [core.episode_arrays(scene, e) for e in episodes]
    batch = core.to_device(jax.tree.map(lambda *xs: np.stack(xs), *arrays))
    dev_scene = core.to_device(scene)
    run = _batched_oracle(core.as_params(params), goal_radius)
    actions, positions, done, dist = map(np.asarray, run(dev_scene, batch))
    scores = []
    for b, episode in enumerate(episodes):
        n = int(np.argmax(done[b])) + 1 if done[b].any() else len(done[b])
        acts = actions[b, :n].tolist()
        path = positions[b, : n + 1]
        keep = [0] + [t for t in range(1, len(path)) if np.any(path[t] != path[t - 1])]
        episode.gt_locations = path[keep].astype(float).tolist()
        episode.gt_actions = [int(a) for a in acts]
        episode.gt_forward_steps = int(sum(a == 1 for a in acts))
        length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
        success = float(acts[-1] == 0 and dist[b, n] < params.success_distance)
        d0 = float(dist[b, 0])
        scores.append((success, success * d0 / max(d0, length, 1e-9)))
    return scores


@functools.lru_cache(maxsize=None)
def _batched_oracle(params, goal_radius: float):
    """The jitted oracle rollout over a batch of episodes of one scene, one per (params, goal_radius)."""
    import jax

    from streamvln_jax.sim import oracle

    one = lambda s, e: oracle.rollout_oracle(params, s, e, "greedy", goal_radius)  # noqa: E731
    return jax.jit(jax.vmap(one, in_axes=(None, 0)))


def make_dataset(out_dir: str, num_scenes: int = 10, episodes_per_scene: int = 10, seed: int = 0,
                 val_fraction: float = 0.2, params=None, progress: bool = True,
                 geodesic_range: tuple = (MIN_GEODESIC, MAX_GEODESIC), describe_start_turn: bool = False,
                 name_turn_amount: bool = False) -> dict:
    """Writes scenes to {out}/scenes/gridworld/<name>/<name>.npz and episodes to {out}/episodes/{train,val_unseen}
    in the R2R-CE schema ({split}/{split}.json.gz + _gt) and the RxR-CE schema ({split}_guide.json.gz + _gt).
    train and val_unseen never share a scene. describe_start_turn, name_turn_amount: see generate_scene_episodes.
    Returns a summary dict."""
    from tqdm import tqdm

    from streamvln_jax.sim import core

    if name_turn_amount and not describe_start_turn:
        raise ValueError("name_turn_amount names the amount of the described start turn: it needs describe_start_turn")

    params = core.EnvParams.from_config(params, render=False)
    rng = np.random.default_rng(seed)
    words = word_list()
    num_val = 0 if num_scenes < 2 else max(1, int(round(num_scenes * val_fraction)))
    splits = {"train": [], "val_unseen": []}
    scores = []
    for k in tqdm(range(num_scenes), desc="make-episodes", unit="scene", disable=not progress):
        name = f"grid{seed:03d}_{k:03d}"
        scene = scene_lib.generate_scene(int(rng.integers(2**31)), agent_radius=params.agent_radius)
        scene_lib.save_scene(os.path.join(out_dir, "scenes", scene_id(name)), scene)
        split = "val_unseen" if k >= num_scenes - num_val else "train"
        first = k * episodes_per_scene
        episodes = generate_scene_episodes(rng, scene, name, episodes_per_scene, first, words, geodesic_range,
                                           describe_start_turn, name_turn_amount)
        scores += attach_oracle_gt(params, scene, episodes)
        splits[split].extend(episodes)
    episode_dir = os.path.join(out_dir, "episodes")
    for split, episodes in splits.items():
        if episodes:
            write_r2r(episode_dir, split, episodes, words)
            write_rxr(episode_dir, split, episodes, "guide")
    success = float(np.mean([s for s, _ in scores])) if scores else float("nan")
    spl = float(np.mean([s for _, s in scores])) if scores else float("nan")
    return {"scenes": num_scenes, "train": len(splits["train"]), "val_unseen": len(splits["val_unseen"]),
            "oracle_success": success, "oracle_spl": spl, "vocab": len(words)}

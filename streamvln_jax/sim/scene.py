"""GridWorld-CE scenes: a 2.5D heightfield world and its seeded procedural generator
(docs/streamvln_facts.md, "GridWorld-CE design").

A scene is a grid of 5 cm columns indexed [i, j] = [x, z] (Habitat's world frame, y up). Each column is occupied
from the floor up to `height`: 0 is free floor, `ceiling` is a wall, anything between is furniture. Arrays are
padded (padding is wall) so scenes of different sizes batch under `vmap` after `stack_scenes`.
"""

from __future__ import annotations

import os
from typing import NamedTuple, Sequence

import numpy as np
from scipy import ndimage

from streamvln_jax.config import SimConfig
from streamvln_jax.errors import UserError
from streamvln_jax.vlnce.files import atomic_write

RESOLUTION = 0.05
MAX_CLIMB = 0.2  # docs/streamvln_facts.md, "Habitat settings": agentMaxClimb
AGENT_RADIUS = SimConfig.agent_radius  # the default sim.agent_radius
MAX_ROOMS = 12
MAX_OBJECTS = 40
WALL_CELLS = 1  # each room rect paints a one-cell ring, so a wall between two rooms is 2 cells (10 cm)

ROOM_TYPES = ("bedroom", "kitchen", "bathroom", "living room", "hallway", "office", "dining room", "hall")
COLOURS = ("red", "blue", "green", "yellow", "white", "black", "wooden", "grey")
COLOUR_RGB = (
    (196, 40, 40), (40, 70, 190), (40, 150, 60), (225, 200, 40),
    (235, 235, 230), (30, 30, 34), (140, 90, 45), (128, 128, 128),
)
# category: (height range m, footprint range m)
OBJECT_CATEGORIES = (
    ("sofa", (0.8, 0.9), (0.8, 2.0)),
    ("table", (0.7, 0.8), (0.7, 1.4)),
    ("bed", (0.55, 0.65), (1.4, 2.0)),
    ("chair", (0.9, 1.0), (0.45, 0.6)),
    ("cabinet", (1.7, 2.0), (0.5, 1.0)),
    ("plant", (1.1, 1.4), (0.4, 0.6)),
    ("shelf", (1.8, 2.1), (0.35, 1.2)),
    ("lamp", (1.5, 1.7), (0.3, 0.4)),
)
# Materials: floors, then walls, then one per furniture colour, then the ceiling. The texture kind is used by the
# renderer: 0 tiles, 1 wood planks, 2 carpet, 3 painted wall, 4 furniture.
FLOOR_MATERIALS = (((200, 190, 170), 0), ((150, 105, 65), 1), ((120, 60, 60), 2), ((170, 175, 180), 0))
WALL_MATERIALS = (((215, 210, 190), 3), ((170, 195, 215), 3), ((200, 170, 150), 3), ((185, 205, 170), 3))
FIRST_WALL = len(FLOOR_MATERIALS)
FIRST_FURNITURE = FIRST_WALL + len(WALL_MATERIALS)
CEILING_MATERIAL = FIRST_FURNITURE + len(COLOURS)
MATERIAL_RGB = np.array(
    [m[0] for m in FLOOR_MATERIALS] + [m[0] for m in WALL_MATERIALS] + list(COLOUR_RGB) + [(235, 235, 235)],
    dtype=np.float32,
)
MATERIAL_KIND = np.array(
    [m[1] for m in FLOOR_MATERIALS] + [m[1] for m in WALL_MATERIALS] + [4] * len(COLOURS) + [3], dtype=np.int32
)


class Scene(NamedTuple):
    """A padded scene; every field is an array, so a stack of scenes is a batch for `vmap`."""

    height: np.ndarray  # f32 [nx, nz] occupied height above the floor (m)
    material: np.ndarray  # i32 [nx, nz] material of the column (floor material where free)
    room_ids: np.ndarray  # i32 [nx, nz] room index, -1 outside
    object_ids: np.ndarray  # i32 [nx, nz] object index, -1 none
    navigable: np.ndarray  # bool [nx, nz] free floor eroded by the agent radius (with_agent_radius)
    obstacle_distance: np.ndarray  # f32 [nx, nz] distance (m) from a cell centre to the nearest non-navigable cell
    ceiling: np.ndarray  # f32 [] ceiling height above the floor (m)
    floor_y: np.ndarray  # f32 [] world y of the floor
    origin: np.ndarray  # f32 [2] world (x, z) of the corner of cell [0, 0]
    res: np.ndarray  # f32 [] cell size (m)
    valid_size: np.ndarray  # i32 [2] unpadded (nx, nz)
    room_types: np.ndarray  # i32 [MAX_ROOMS] index into ROOM_TYPES, -1 padding
    room_boxes: np.ndarray  # f32 [MAX_ROOMS, 4] world (x0, z0, x1, z1)
    object_category: np.ndarray  # i32 [MAX_OBJECTS] index into OBJECT_CATEGORIES, -1 padding
    object_colour: np.ndarray  # i32 [MAX_OBJECTS] index into COLOURS
    object_boxes: np.ndarray  # f32 [MAX_OBJECTS, 4] world (x0, z0, x1, z1)

    @property
    def num_rooms(self) -> int:
        return int(np.sum(np.asarray(self.room_types) >= 0))

    @property
    def num_objects(self) -> int:
        return int(np.sum(np.asarray(self.object_category) >= 0))


# ------------------------------------------------------------------------------------------------------------
# Derived fields


def navigable_from_height(height: np.ndarray, res: float = RESOLUTION,
                          agent_radius: float = AGENT_RADIUS) -> np.ndarray:
    """free = height <= max climb, eroded by a disk of the agent radius (rounded to whole cells)
    (docs/streamvln_facts.md, "GridWorld-CE design")."""
    free = height <= MAX_CLIMB
    r = int(round(agent_radius / res))
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    disk = (xx**2 + yy**2) <= r * r
    return ndimage.binary_erosion(free, structure=disk, border_value=0)


def obstacle_distance_from_navigable(navigable: np.ndarray, res: float = RESOLUTION) -> np.ndarray:
    padded = np.pad(navigable, 1, constant_values=False)
    return (ndimage.distance_transform_edt(padded)[1:-1, 1:-1] * res).astype(np.float32)


def with_agent_radius(scene: Scene, agent_radius: float) -> Scene:
    """The scene's navigable grid and obstacle distances for an agent of `agent_radius` (m), from its heights:
    everything that depends on the radius (collisions, sliding, geodesics, the oracle) reads these two fields."""
    navigable = navigable_from_height(np.asarray(scene.height), float(scene.res), agent_radius)
    return scene._replace(navigable=navigable,
                          obstacle_distance=obstacle_distance_from_navigable(navigable, float(scene.res)))


def world_to_cell(scene: Scene, xz) -> np.ndarray:
    xz = np.asarray(xz, dtype=np.float64)
    return np.floor((xz - np.asarray(scene.origin, np.float64)) / float(scene.res)).astype(np.int64)


def cell_to_world(scene: Scene, ij) -> np.ndarray:
    """Cell centre in world (x, z)."""
    return (np.asarray(ij, np.float64) + 0.5) * float(scene.res) + np.asarray(scene.origin, np.float64)


# ------------------------------------------------------------------------------------------------------------
# Generator


class _Rect(NamedTuple):
    i0: int
    j0: int
    i1: int  # exclusive
    j1: int


def _split_rooms(rng, rect: _Rect, doors: list, min_size: int, depth: int) -> list:
    """Recursive splits of a rectangle. Each split wall gets one door; a later split keeps clear of the doors on
    its rectangle's border so the tree stays connected."""
    w, d = rect.i1 - rect.i0, rect.j1 - rect.j0
    if depth >= 4 or max(w, d) < 2 * min_size or (depth >= 2 and rng.random() < 0.3):
        return [rect]
    axis = 0 if (w > d or (w == d and rng.random() < 0.5)) else 1
    lo, hi = (rect.i0, rect.i1) if axis == 0 else (rect.j0, rect.j1)
    for _ in range(20):
        cut = int(rng.integers(lo + min_size, hi - min_size + 1))
        if all(abs(cut - (dc[axis])) > 18 for dc in doors if _on_border(rect, dc)):
            break
    else:
        return [rect]
    door_w = int(rng.integers(16, 25))  # 0.8-1.2 m
    olo, ohi = (rect.j0, rect.j1) if axis == 0 else (rect.i0, rect.i1)
    centre = int(rng.integers(olo + door_w // 2 + 6, ohi - door_w // 2 - 6 + 1))
    door = (cut, centre, door_w, axis) if axis == 0 else (centre, cut, door_w, axis)
    doors.append(door)
    if axis == 0:
        a, b = _Rect(rect.i0, rect.j0, cut, rect.j1), _Rect(cut, rect.j0, rect.i1, rect.j1)
    else:
        a, b = _Rect(rect.i0, rect.j0, rect.i1, cut), _Rect(rect.i0, cut, rect.i1, rect.j1)
    return _split_rooms(rng, a, doors, min_size, depth + 1) + _split_rooms(rng, b, doors, min_size, depth + 1)


def _on_border(rect: _Rect, door) -> bool:
    di, dj, _, axis = door
    if axis == 0:
        return rect.j0 <= dj < rect.j1 and di in (rect.i0, rect.i1)
    return rect.i0 <= di < rect.i1 and dj in (rect.j0, rect.j1)


def _paint_rooms(rng, nx, nz, rooms, doors, ceiling):
    height = np.full((nx, nz), ceiling, np.float32)
    material = np.full((nx, nz), FIRST_WALL, np.int32)
    room_ids = np.full((nx, nz), -1, np.int32)
    for k, r in enumerate(rooms):
        floor_mat = int(rng.integers(0, len(FLOOR_MATERIALS)))
        wall_mat = FIRST_WALL + int(rng.integers(0, len(WALL_MATERIALS)))
        room_ids[r.i0 : r.i1, r.j0 : r.j1] = k
        material[r.i0 : r.i1, r.j0 : r.j1] = wall_mat
        material[r.i0 + 1 : r.i1 - 1, r.j0 + 1 : r.j1 - 1] = floor_mat
        height[r.i0 + 1 : r.i1 - 1, r.j0 + 1 : r.j1 - 1] = 0.0
    for di, dj, w, axis in doors:
        if axis == 0:  # wall at i = di (cells di-1, di), door spans j
            js = slice(dj - w // 2, dj - w // 2 + w)
            height[di - 1 : di + 1, js] = 0.0
            material[di - 1 : di + 1, js] = material[di - 2, js]
        else:
            is_ = slice(di - w // 2, di - w // 2 + w)
            height[is_, dj - 1 : dj + 1] = 0.0
            material[is_, dj - 1 : dj + 1] = material[is_, dj - 2][:, None]
    return height, material, room_ids


def _connected(height: np.ndarray, agent_radius: float) -> bool:
    nav = navigable_from_height(height, agent_radius=agent_radius)
    labels, n = ndimage.label(nav)
    return n == 1


def _place_objects(rng, height, material, rooms, doors, agent_radius):
    object_ids = np.full(height.shape, -1, np.int32)
    objects = []  # (category, colour, (i0, j0, i1, j1))
    door_cells = [(d[0], d[1]) for d in doors]
    for k, r in enumerate(rooms):
        for _ in range(int(rng.integers(1, 4))):
            if len(objects) >= MAX_OBJECTS:
                break
            cat = int(rng.integers(0, len(OBJECT_CATEGORIES)))
            _, (hlo, hhi), (flo, fhi) = OBJECT_CATEGORIES[cat]
            sx = int(rng.uniform(flo, fhi) / RESOLUTION)
            sz = int(rng.uniform(flo, fhi) * (0.5 + rng.random()) / RESOLUTION)
            sx, sz = max(sx, 6), max(sz, 6)
            if sx >= r.i1 - r.i0 - 14 or sz >= r.j1 - r.j0 - 14:
                continue
            i0 = int(rng.integers(r.i0 + 2, r.i1 - 2 - sx))
            j0 = int(rng.integers(r.j0 + 2, r.j1 - 2 - sz))
            box = (i0, j0, i0 + sx, j0 + sz)
            near_door = any(box[0] - 22 < di < box[2] + 22 and box[1] - 22 < dj < box[3] + 22 for di, dj in door_cells)
            if near_door or np.any(object_ids[i0 - 8 : box[2] + 8, j0 - 8 : box[3] + 8] >= 0):
                continue
            trial = height.copy()
            trial[i0 : box[2], j0 : box[3]] = rng.uniform(hlo, hhi)
            if not _connected(trial, agent_radius):
                continue
            colour = int(rng.integers(0, len(COLOURS)))
            height[:] = trial
            material[i0 : box[2], j0 : box[3]] = FIRST_FURNITURE + colour
            object_ids[i0 : box[2], j0 : box[3]] = len(objects)
            objects.append((cat, colour, box))
    return object_ids, objects


def generate_scene(seed: int, size_range: tuple = (9.0, 14.0), pad_to: int = 320, min_room: float = 2.6,
                   agent_radius: float = AGENT_RADIUS) -> Scene:
    """A seeded random scene: rooms from recursive splits, doors of 0.8-1.2 m, furniture boxes with a category and a
    colour, per-room floor and wall materials, its floor connected for an agent of `agent_radius`. Padded to
    `pad_to` cells a side (or the next multiple of 32)."""
    for attempt in range(50):
        rng = np.random.default_rng([int(seed), attempt])
        nx = int(rng.uniform(*size_range) / RESOLUTION)
        nz = int(rng.uniform(*size_range) / RESOLUTION)
        doors: list = []
        rooms = _split_rooms(rng, _Rect(0, 0, nx, nz), doors, int(min_room / RESOLUTION), 0)
        if len(rooms) < 2 or len(rooms) > MAX_ROOMS:
            continue
        ceiling = float(rng.uniform(2.6, 3.0))
        height, material, room_ids = _paint_rooms(rng, nx, nz, rooms, doors, ceiling)
        if not _connected(height, agent_radius):
            continue
        object_ids, objects = _place_objects(rng, height, material, rooms, doors, agent_radius)
        floor_y = float(np.round(rng.uniform(-1.0, 3.0), 3))
        origin = np.array([-nx * RESOLUTION / 2, -nz * RESOLUTION / 2], np.float32).round(2)
        return _assemble(rng, height, material, room_ids, object_ids, rooms, objects, ceiling, floor_y, origin, pad_to,
                         agent_radius)
    raise RuntimeError(f"generate_scene(seed={seed}): no connected layout in 50 attempts")


def _assemble(rng, height, material, room_ids, object_ids, rooms, objects, ceiling, floor_y, origin, pad_to,
              agent_radius=AGENT_RADIUS):
    nx, nz = height.shape
    res = RESOLUTION
    room_types = np.full(MAX_ROOMS, -1, np.int32)
    room_boxes = np.zeros((MAX_ROOMS, 4), np.float32)
    hall_like = [ROOM_TYPES.index("hallway"), ROOM_TYPES.index("hall")]
    order = rng.permutation([t for t in range(len(ROOM_TYPES)) if t not in hall_like])
    for k, r in enumerate(rooms):
        elongated = max(r.i1 - r.i0, r.j1 - r.j0) > 2.5 * min(r.i1 - r.i0, r.j1 - r.j0)
        room_types[k] = hall_like[k % 2] if elongated else order[k % len(order)]
        room_boxes[k] = [origin[0] + r.i0 * res, origin[1] + r.j0 * res, origin[0] + r.i1 * res, origin[1] + r.j1 * res]
    object_category = np.full(MAX_OBJECTS, -1, np.int32)
    object_colour = np.full(MAX_OBJECTS, -1, np.int32)
    object_boxes = np.zeros((MAX_OBJECTS, 4), np.float32)
    for k, (cat, colour, (i0, j0, i1, j1)) in enumerate(objects):
        object_category[k], object_colour[k] = cat, colour
        object_boxes[k] = [origin[0] + i0 * res, origin[1] + j0 * res, origin[0] + i1 * res, origin[1] + j1 * res]
    scene = Scene(
        height=height.astype(np.float32), material=material, room_ids=room_ids, object_ids=object_ids,
        navigable=np.zeros_like(height, bool), obstacle_distance=np.zeros_like(height, np.float32),
        ceiling=np.float32(ceiling), floor_y=np.float32(floor_y), origin=np.asarray(origin, np.float32),
        res=np.float32(res), valid_size=np.array([nx, nz], np.int32), room_types=room_types, room_boxes=room_boxes,
        object_category=object_category, object_colour=object_colour, object_boxes=object_boxes,
    )
    target = max(pad_to, -(-max(nx, nz) // 32) * 32)
    return with_agent_radius(pad_scene(scene, (target, target)), agent_radius)


def pad_scene(scene: Scene, shape: tuple) -> Scene:
    """Pads the grids to `shape` with wall (height = ceiling, not navigable). The erosion treats the grid's edge
    as wall, so the navigable cells and their obstacle distances are those of the unpadded scene."""
    nx, nz = np.asarray(scene.height).shape
    px, pz = int(shape[0]) - nx, int(shape[1]) - nz
    if px < 0 or pz < 0:
        raise ValueError(f"pad_scene: scene grid {nx}x{nz} is larger than the target {shape}")
    pad = ((0, px), (0, pz))
    height = np.pad(np.asarray(scene.height, np.float32), pad, constant_values=float(scene.ceiling))
    navigable = np.pad(np.asarray(scene.navigable, bool), pad, constant_values=False)
    return scene._replace(
        height=height,
        material=np.pad(np.asarray(scene.material), pad, constant_values=FIRST_WALL),
        room_ids=np.pad(np.asarray(scene.room_ids), pad, constant_values=-1),
        object_ids=np.pad(np.asarray(scene.object_ids), pad, constant_values=-1),
        navigable=navigable,
        obstacle_distance=obstacle_distance_from_navigable(navigable, float(scene.res)),
    )


def stack_scenes(scenes: Sequence[Scene]) -> Scene:
    """Pads scenes to a common grid size and stacks every field on a new leading axis (a batch for `vmap`)."""
    if not scenes:
        raise ValueError("stack_scenes: no scenes given")
    nx = max(np.asarray(s.height).shape[0] for s in scenes)
    nz = max(np.asarray(s.height).shape[1] for s in scenes)
    padded = [pad_scene(_as_numpy(s), (nx, nz)) for s in scenes]
    return Scene(*[np.stack(fields) for fields in zip(*padded)])


def _as_numpy(scene: Scene) -> Scene:
    return Scene(*[np.asarray(f) for f in scene])


# ------------------------------------------------------------------------------------------------------------
# Files

SCENE_FORMAT = 1


def save_scene(path: str | os.PathLike, scene: Scene) -> None:
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    arrays = {name: np.asarray(value) for name, value in zip(Scene._fields, scene)}
    with atomic_write(path, binary=True) as handle:
        np.savez_compressed(handle, format=np.int32(SCENE_FORMAT), **arrays)


def load_scene(path: str | os.PathLike) -> Scene:
    """Loads a scene `.npz`; a missing file or field raises UserError naming it."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise UserError(f"{path}: scene file not found")
    try:
        data = np.load(path)
    except (OSError, ValueError) as err:
        raise UserError(f"{path}: not a readable .npz scene ({err})") from None
    with data:
        missing = [k for k in Scene._fields if k not in data]
        if missing:
            raise UserError(f"{path}: scene field(s) {missing} missing")
        fields = {k: data[k] for k in Scene._fields}
    shape = fields["height"].shape
    for key in ("material", "room_ids", "object_ids", "navigable", "obstacle_distance"):
        if fields[key].shape != shape:
            raise UserError(f"{path}: field '{key}' has shape {fields[key].shape}, expected {shape} like 'height'")
    return Scene(**fields)

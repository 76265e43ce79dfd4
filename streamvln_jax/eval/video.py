"""Episode videos and top-down maps: RGB frames beside a map with the reference path, the agent's path so far and
the goal, with the action written on each frame. NumPy + Pillow; MP4 needs imageio-ffmpeg, GIF does not.

Map convention (docs/streamvln_facts.md, "GridWorld-CE design"): grid cell (ix, iz) covers x = origin_x + ix * res, z =
origin_z + iz * res. The image shows x to the right and z downwards, so the habitat forward direction -z points up.
"""

from __future__ import annotations

import os
from typing import Any, Dict, Optional, Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from streamvln_jax.errors import UserError
from streamvln_jax.vlnce.actions import ACTION_NAMES


FREE_SHADE, WALL_SHADE = 235, 70
REF_PATH_COLOR = (40, 110, 230)
AGENT_COLOR = (230, 60, 30)
GOAL_COLOR = (20, 170, 60)
START_COLOR = (250, 190, 0)


def _grid_shades(grid) -> np.ndarray:
    """Bool grids are navigable masks (True = free); float grids are heights (0 = floor, higher = darker)."""
    grid = np.asarray(grid)
    if grid.ndim != 2:
        raise ValueError(f"top_down_map: grid must be 2-D [nx, nz], got shape {grid.shape}")
    if grid.dtype == bool:
        shade = np.where(grid, FREE_SHADE, WALL_SHADE).astype(np.float32)
    else:
        heights = np.nan_to_num(grid.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        top = max(float(heights.max()), 1e-6)
        shade = FREE_SHADE - np.clip(heights / top, 0.0, 1.0) * (FREE_SHADE - WALL_SHADE)
    return shade.T  # rows = z, columns = x


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has no sized default font
        return ImageFont.load_default()


class _MapPainter:
    """World (x, z) -> pixel transform for one map at one scale."""

    def __init__(self, origin_xz, res: float, scale: float):
        self.origin = np.asarray(origin_xz, dtype=np.float64).reshape(2)
        self.factor = scale / float(res)

    def pixels(self, points) -> list:
        points = np.asarray(points, dtype=np.float64)
        if points.size == 0:
            return []
        points = points.reshape(-1, points.shape[-1])
        xz = points[:, [0, 2]] if points.shape[1] == 3 else points[:, :2]
        uv = (xz - self.origin) * self.factor
        return [(float(u), float(v)) for u, v in uv]

    def metres(self, value: float) -> float:
        return value * self.factor


class _MapLayers:
    """The static layers of a map (grid, goal, reference path), drawn once; agent paths are drawn on copies."""

    def __init__(self, grid, origin_xz, res, reference_path=None, goal=None, goal_radius=3.0, scale=None,
                 max_side=384):
        shades = _grid_shades(grid)
        rows, cols = shades.shape
        if scale is None:
            scale = max(1.0, max_side / float(max(rows, cols)))
        size = (max(1, int(round(cols * scale))), max(1, int(round(rows * scale))))
        self.base = Image.fromarray(shades.astype(np.uint8), mode="L").resize(size, Image.NEAREST).convert("RGB")
        self.painter = _MapPainter(origin_xz, res, scale)
        self.width = max(1, int(round(scale * 0.4)))
        self.dot = max(2.0, scale * 0.6)
        self._draw_static(ImageDraw.Draw(self.base), reference_path, goal, goal_radius)

    def _draw_static(self, draw, reference_path, goal, goal_radius) -> None:
        dot, width = self.dot, self.width
        if goal is not None:
            (gu, gv), = self.painter.pixels(goal)
            if goal_radius:
                r = self.painter.metres(goal_radius)
                draw.ellipse([gu - r, gv - r, gu + r, gv + r], outline=GOAL_COLOR, width=width)
            draw.ellipse([gu - 2 * dot, gv - 2 * dot, gu + 2 * dot, gv + 2 * dot], fill=GOAL_COLOR)
        if reference_path is not None and len(reference_path):
            points = self.painter.pixels(reference_path)
            if len(points) > 1:
                draw.line(points, fill=REF_PATH_COLOR, width=width, joint="curve")
            for u, v in points:
                draw.ellipse([u - dot, v - dot, u + dot, v + dot], fill=REF_PATH_COLOR)

    def render(self, agent_path=None, heading: Optional[float] = None) -> np.ndarray:
        image = self.base.copy()
        if agent_path is not None and len(agent_path):
            draw = ImageDraw.Draw(image)
            points = self.painter.pixels(agent_path)
            su, sv, half = points[0][0], points[0][1], 1.5 * self.dot
            draw.rectangle([su - half, sv - half, su + half, sv + half], fill=START_COLOR)
            if len(points) > 1:
                draw.line(points, fill=AGENT_COLOR, width=self.width + 1, joint="curve")
            _draw_agent(draw, points[-1], heading, 2.5 * self.dot)
        return np.asarray(image, dtype=np.uint8)


def top_down_map(
    grid,
    origin_xz,
    res: float,
    reference_path=None,
    agent_path=None,
    goal=None,
    *,
    goal_radius: Optional[float] = 3.0,
    heading: Optional[float] = None,
    scale: Optional[float] = None,
    max_side: int = 384,
) -> np.ndarray:
    """Draws the map as a uint8 [H, W, 3] image.

    grid: occupancy (bool, True = navigable) or heights [nx, nz]; reference_path / agent_path: [N, 3] world points
    (or [N, 2] as (x, z)); goal: [3]. goal_radius draws the success circle (3 m). heading (radians, habitat yaw
    about +y, 0 = facing -z) adds an arrow at the agent. scale: pixels per cell (default fits max_side).
    """
    layers = _MapLayers(grid, origin_xz, res, reference_path, goal, goal_radius, scale, max_side)
    return layers.render(agent_path, heading)


def _draw_agent(draw: ImageDraw.ImageDraw, where, heading: Optional[float], size: float) -> None:
    u, v = where
    if heading is None:
        draw.ellipse([u - size, v - size, u + size, v + size], fill=AGENT_COLOR, outline=(0, 0, 0))
        return
    # yaw about +y: forward = (-sin(yaw), -cos(yaw)) in (x, z); image v grows with z
    forward = np.array([-np.sin(heading), -np.cos(heading)])
    side = np.array([-forward[1], forward[0]])
    tip = np.array([u, v]) + 1.6 * size * forward
    left = np.array([u, v]) - size * forward + size * side
    right = np.array([u, v]) - size * forward - size * side
    draw.polygon([tuple(tip), tuple(left), tuple(right)], fill=AGENT_COLOR, outline=(0, 0, 0))


def _caption(frame: np.ndarray, text: str) -> np.ndarray:
    """Writes `text` in a dark box at the frame's top-left corner."""
    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    font = _font(max(10, frame.shape[0] // 22))
    left, top, right, bottom = draw.textbbox((6, 4), text, font=font)
    draw.rectangle([left - 4, top - 3, right + 4, bottom + 3], fill=(0, 0, 0))
    draw.text((6, 4), text, fill=(255, 255, 255), font=font)
    return np.asarray(image)


def _fit_height(image: np.ndarray, height: int) -> np.ndarray:
    if image.shape[0] == height:
        return image
    width = max(1, int(round(image.shape[1] * height / image.shape[0])))
    return np.asarray(Image.fromarray(image).resize((width, height), Image.BILINEAR))


def _action_text(step: int, action: Any) -> str:
    if action is None or int(action) < 0:
        return f"t={step}"
    return f"t={step}  {(ACTION_NAMES[action] if 0 <= int(action) < len(ACTION_NAMES) else str(action))}"


def compose_frames(frames, actions=None, top_down=None) -> list:
    """RGB frames [T, H, W, 3] with captions, each beside its top-down map.

    top_down: None, a uint8 array [T, h, w, 3] of ready maps, or a dict of `top_down_map` keyword arguments whose
    `agent_path` [T, 3] (and optional `headings` [T]) hold the whole episode; frame t shows the path up to t.
    """
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 [T, H, W, 3], got {frames.dtype} {frames.shape}")
    count, height = frames.shape[0], frames.shape[1]
    if actions is not None and len(actions) != count:
        raise ValueError(f"got {len(actions)} actions for {count} frames")
    maps = _map_sequence(top_down, count)
    out = []
    for t in range(count):
        panel = _caption(frames[t], _action_text(t, None if actions is None else actions[t]))
        if maps is not None:
            panel = np.concatenate([panel, _fit_height(maps(t), height)], axis=1)
        out.append(panel)
    return out


def _map_sequence(top_down, count: int):
    if top_down is None:
        return None
    if isinstance(top_down, dict):
        inputs: Dict[str, Any] = dict(top_down)
        path = np.asarray(inputs.pop("agent_path"))
        headings = inputs.pop("headings", None)
        if len(path) < count:
            raise ValueError(f"map agent_path has {len(path)} points for {count} frames")
        layers = _MapLayers(**inputs)
        return lambda t: layers.render(path[: t + 1], None if headings is None else float(headings[t]))
    maps = np.asarray(top_down)
    if maps.ndim != 4 or len(maps) != count:
        raise ValueError(f"top_down frames must be [T={count}, h, w, 3], got shape {maps.shape}")
    return lambda t: maps[t].astype(np.uint8)


def write_episode_video(path, frames, actions=None, top_down=None, fps: float = 4.0) -> str:
    """Writes a `.gif` (Pillow, no ffmpeg needed) or `.mp4` (needs imageio-ffmpeg); returns the path."""
    path = os.fspath(path)
    extension = os.path.splitext(path)[1].lower()
    if extension not in (".gif", ".mp4"):
        raise UserError(f"{path}: video must end in .gif or .mp4")
    panels = compose_frames(frames, actions, top_down)
    if not panels:
        raise UserError(f"{path}: no frames to write")
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    if extension == ".gif":
        _write_gif(path, panels, fps)
    else:
        _write_mp4(path, panels, fps)
    return path


def _write_gif(path: str, panels: Sequence[np.ndarray], fps: float) -> None:
    images = [Image.fromarray(p).quantize(colors=255, method=Image.Quantize.FASTOCTREE) for p in panels]
    images[0].save(
        path, save_all=True, append_images=images[1:], duration=int(round(1000.0 / fps)), loop=0, optimize=False
    )


def _write_mp4(path: str, panels: Sequence[np.ndarray], fps: float) -> None:
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (the ffmpeg binary imageio uses)
    except ImportError:
        raise UserError(f"{path}: MP4 needs the imageio-ffmpeg package; install it or write a .gif") from None
    height, width = panels[0].shape[:2]
    even = (height + height % 2, width + width % 2)  # libx264 wants even sizes
    with imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=1, quality=7) as writer:
        for panel in panels:
            padded = np.zeros(even + (3,), np.uint8)
            padded[:height, :width] = panel
            writer.append_data(padded)


def save_png(path, image: np.ndarray) -> str:
    """Saves a uint8 image (e.g. a `top_down_map`) as PNG."""
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(path)
    return path

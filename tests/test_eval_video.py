"""Top-down maps and episode videos: pixel placement, orientation, GIF frame count, MP4 handling."""

import time

import numpy as np
import pytest
from PIL import Image

from streamvln_jax.errors import UserError
from streamvln_jax.eval import video
from streamvln_jax.eval.video import compose_frames, top_down_map, write_episode_video


def room(nx=60, nz=40):
    navigable = np.ones((nx, nz), bool)
    navigable[:, 0] = navigable[:, -1] = navigable[0, :] = navigable[-1, :] = False
    return navigable


def test_map_places_goal_and_paths_at_world_coordinates():
    origin, res, scale = (-1.0, 2.0), 0.05, 4.0
    image = top_down_map(
        room(), origin, res,
        reference_path=[[0.0, 0.0, 2.5], [1.0, 0.0, 3.0]],
        agent_path=[[0.0, 0.0, 3.5], [0.5, 0.0, 3.5]],
        goal=[1.5, 0.0, 3.0], goal_radius=None, scale=scale,
    )
    assert image.shape == (40 * 4, 60 * 4, 3) and image.dtype == np.uint8

    def pixel(x, z):  # the plain transform: column from x, row from z
        return image[int((z - origin[1]) / res * scale), int((x - origin[0]) / res * scale)]

    assert tuple(pixel(1.5, 3.0)) == video.GOAL_COLOR
    assert tuple(pixel(0.0, 2.5)) == video.REF_PATH_COLOR
    assert tuple(pixel(0.25, 3.5)) == video.AGENT_COLOR  # the path segment between the two agent points
    assert tuple(image[1, 1]) == (video.WALL_SHADE,) * 3
    assert tuple(pixel(1.5, 2.2)) == (video.FREE_SHADE,) * 3


def test_height_grid_shading_and_orientation():
    heights = np.zeros((20, 10), np.float32)
    heights[15:, :] = 3.0  # a wall at large x: right side of the image
    heights[:, 8:] = 0.6  # furniture at large z: bottom of the image
    image = top_down_map(heights, (0.0, 0.0), 0.1, scale=1.0)
    assert image.shape == (10, 20, 3)
    assert image[2, 18, 0] == video.WALL_SHADE
    assert video.WALL_SHADE < image[9, 2, 0] < video.FREE_SHADE
    assert image[2, 2, 0] == video.FREE_SHADE


def test_heading_arrow_points_forward_minus_z():
    image = top_down_map(room(40, 40), (0.0, 0.0), 0.05, agent_path=[[1.0, 0.0, 1.0]], heading=0.0, scale=4.0)
    red = np.all(image == video.AGENT_COLOR, axis=-1)
    rows = np.nonzero(red.any(axis=1))[0]
    centre = int(1.0 / 0.05 * 4)
    assert centre - rows.min() > rows.max() - centre  # the tip reaches further up (towards -z)


def test_gif_has_one_frame_per_step_and_map_beside(tmp_path):
    steps = 6
    frames = np.random.default_rng(0).integers(0, 255, size=(steps, 48, 64, 3), dtype=np.uint8)
    path = np.array([[0.5 + 0.25 * t, 0.0, 1.0] for t in range(steps)])
    inputs = dict(grid=room(), origin_xz=(0.0, 0.0), res=0.05, reference_path=path[::2], goal=path[-1],
                  agent_path=path, headings=np.zeros(steps))
    out = write_episode_video(tmp_path / "ep" / "a.gif", frames, [1, 1, 2, 3, 1, 0], inputs, fps=4)
    with Image.open(out) as gif:
        assert gif.n_frames == steps
        assert gif.info["duration"] == 250
        assert gif.size[1] == 48 and gif.size[0] > 64  # RGB frame plus the map to its right


def test_compose_writes_action_caption_and_ready_maps():
    frames = np.full((2, 60, 80, 3), 128, np.uint8)
    maps = np.zeros((2, 30, 30, 3), np.uint8)
    panels = compose_frames(frames, [0, 2], maps)
    assert panels[0].shape == (60, 80 + 60, 3)
    caption_box = panels[0][:20, :60]
    assert (caption_box > 200).any() and (caption_box == 0).any()  # white (anti-aliased) text on a black box
    assert not np.array_equal(panels[0][:20, :80], panels[1][:20, :80])  # STOP vs TURN LEFT
    with pytest.raises(ValueError, match="3 actions for 2 frames"):
        compose_frames(frames, [0, 1, 2])


def test_video_errors(tmp_path):
    frames = np.zeros((1, 8, 8, 3), np.uint8)
    with pytest.raises(UserError, match="x.avi: video must end in .gif or .mp4"):
        write_episode_video(tmp_path / "x.avi", frames)
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        with pytest.raises(UserError, match="MP4 needs the imageio-ffmpeg package"):
            write_episode_video(tmp_path / "x.mp4", frames)


def test_long_episode_video_is_fast(tmp_path):
    steps = 60
    frames = np.zeros((steps, 96, 96, 3), np.uint8)
    path = np.stack([np.linspace(0.2, 2.8, steps), np.zeros(steps), np.full(steps, 1.0)], 1)
    inputs = dict(grid=room(), origin_xz=(0.0, 0.0), res=0.05, reference_path=path, goal=path[-1], agent_path=path)
    start = time.perf_counter()
    write_episode_video(tmp_path / "long.gif", frames, [1] * steps, inputs)
    assert time.perf_counter() - start < 5.0  # recorded budget on 2 shared cores: ~10 ms per frame

"""Video decoding for the video-QA source (docs/streamvln_facts.md, "Co-training data"), with PyAV (FFmpeg).

`decode_uniform` samples frames uniformly as the official loader does (indices linspace(0, N-1, n) truncated to
integers, times index / fps, duration N / fps) and converts only those frames, straight from the decoder's YUV to
RGB at the model's square size with FFmpeg's bicubic scaler: no full-size RGB frame is ever made. Between two
sampled frames the decoder skips the frames no other frame references (B-frames): the sampled frames are decoded
bit for bit as in a full decode.
`decode_uniform_full` is the official order of work (every sampled frame to a full-size RGB array, then a PIL
bicubic resize), kept as the reference the fast path is measured and tested against (tools/bench_data.py).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from streamvln_jax.data import image as image_ops
from streamvln_jax.data.trajectories import BadEpisode


class Clip(NamedTuple):
    frames: np.ndarray  # uint8 [n, S, S, 3]
    times: np.ndarray  # float64 [n], seconds from the start
    duration: float  # seconds (frame count / average frame rate)


SKIP_MARGIN = 8  # frames: more than the usual reordering delay (B-frames); a frame lost anyway means a re-decode


def uniform_indices(total: int, count: int) -> np.ndarray:
    return np.linspace(0, total - 1, count).astype(np.int64)


def _frames(container, stream, needed: set, skip_ahead: bool):
    """(display index, frame) of the decoded frames up to the last needed one. With `skip_ahead` the decoder skips
    non-reference frames (no other frame depends on them) while the next needed frame is more than SKIP_MARGIN
    frames ahead; indices then come from the timestamps (constant frame rate)."""
    todo = sorted(needed)
    rate = stream.average_rate
    first = None
    k = -1
    for frame in container.decode(stream):
        if skip_ahead and frame.pts is not None:
            first = frame.pts if first is None else first
            k = int(round(float((frame.pts - first) * stream.time_base * rate)))
        else:
            k += 1
        if todo and todo[0] < k:  # a needed frame was skipped or its pts is off the grid
            raise _Missed
        yield k, frame
        if todo and todo[0] == k:
            todo.pop(0)
        if not todo:
            return
        if skip_ahead:
            stream.codec_context.skip_frame = "NONREF" if todo[0] - k > SKIP_MARGIN else "DEFAULT"


class _Missed(Exception):
    """Skipping ahead lost a needed frame (long reordering, variable frame rate): decode again without it."""


def _decode(path: str, count: int, convert, skip_ahead: bool = True) -> Clip:
    import av

    try:
        with av.open(path) as container:
            stream = container.streams.video[0]
            fps = float(stream.average_rate or 0) or 30.0
            total = stream.frames
            if total <= 0:  # no count in the header: one counting pass
                total = sum(1 for _ in container.decode(stream))
                container.seek(0)
            if total <= 0:
                raise BadEpisode("unreadable video", f"video {path} holds no frames")
            wanted = uniform_indices(total, count)
            needed = set(wanted.tolist())
            # frame threading would apply a skip_frame change late, on frames already in flight
            stream.thread_type = "SLICE" if skip_ahead else "AUTO"
            out = {k: convert(frame) for k, frame in _frames(container, stream, needed, skip_ahead) if k in needed}
    except _Missed:
        return _decode(path, count, convert, skip_ahead=False)
    except BadEpisode:
        raise
    except (av.FFmpegError, OSError, IndexError, ValueError) as e:
        raise BadEpisode("unreadable video", f"video {path} is unreadable ({e})") from None
    if len(out) < len(needed):
        raise BadEpisode("unreadable video", f"video {path} ended after {len(out)} of the frames its header counts")
    return Clip(np.stack([out[int(k)] for k in wanted]), wanted / fps, total / fps)


def decode_uniform(path: str, count: int, size: int) -> Clip:
    """`count` uniformly sampled frames of the video at `path`, as uint8 [count, size, size, 3]."""
    return _decode(path, count, lambda f: f.to_ndarray(format="rgb24", width=size, height=size,
                                                       interpolation="BICUBIC"))


def decode_uniform_full(path: str, count: int, size: int) -> Clip:
    """The same frames, decoded to full-size RGB and resized with PIL (the official order of work)."""
    return _decode(path, count, lambda f: image_ops.preprocess_rgb(f.to_ndarray(format="rgb24"), size))


def decode_image(path: str, size: int | None = None, what: str = "image") -> np.ndarray:
    """uint8 [size, size, 3] of an image file (JPEG: FFmpeg's decoder output, YUV, scaled and converted in one
    pass as video frames are), or its full-size RGB when `size` is None: for camera-sized JPEGs (640x480) about
    1.5x PIL's decode + bicubic resize, within about 2 levels of it on average (tools/bench_data.py,
    tests/test_data_sources.py). A bad file raises BadEpisode("unreadable <what>")."""
    import av

    try:
        with av.open(path) as container:
            frame = next(container.decode(video=0))
            if size is None:
                return frame.to_ndarray(format="rgb24")
            return frame.to_ndarray(format="rgb24", width=size, height=size, interpolation="BICUBIC")
    except (av.FFmpegError, OSError, IndexError, StopIteration, ValueError) as e:
        raise BadEpisode(f"unreadable {what}", f"{what} {path} is unreadable ({e})") from None


def write_mp4(path: str, frames, fps: int = 10) -> None:
    """Encode uint8 [H,W,3] frames (even H and W) as an H.264 mp4 with PyAV (the GridWorld-QA generator, tests)."""
    import av

    frames = [np.asarray(f, np.uint8) for f in frames]
    with av.open(path, "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.height, stream.width = frames[0].shape[:2]
        stream.pix_fmt = "yuv420p"
        for f in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")))
        container.mux(stream.encode())

"""Video decoding for the video-QA source (docs/streamvln_facts.md, "Co-training data"), with PyAV (FFmpeg).

`decode_uniform` samples frames uniformly as the official loader does (indices linspace(0, N-1, n) truncated to
integers, times index / fps, duration N / fps) and converts only those frames, straight from the decoder's YUV to
RGB at the model's square size with FFmpeg's bicubic scaler: no full-size RGB frame is ever made.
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


def uniform_indices(total: int, count: int) -> np.ndarray:
    return np.linspace(0, total - 1, count).astype(np.int64)


def _decode(path: str, count: int, convert) -> Clip:
    import av

    try:
        with av.open(path) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            fps = float(stream.average_rate or 0) or 30.0
            total = stream.frames
            if total <= 0:  # no count in the header: one counting pass
                total = sum(1 for _ in container.decode(stream))
                container.seek(0)
            if total <= 0:
                raise BadEpisode("unreadable video", f"video {path} holds no frames")
            wanted = uniform_indices(total, count)
            needed, last = set(wanted.tolist()), int(wanted[-1])
            out: dict[int, np.ndarray] = {}
            for k, frame in enumerate(container.decode(stream)):
                if k in needed:
                    out[k] = convert(frame)
                if k >= last:
                    break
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

"""Decoding of video-backed image columns (LeRobot's `dtype: "video"` features).

Video decoding is optional: it needs `av` (PyAV) or `imageio` with its ffmpeg plugin
(`pip install 'driftjax[video]'`). Without either, opening a dataset that stores a camera as
video fails at once with an error that names the column and the packages, rather than
deep inside the loader.
"""

from __future__ import annotations

import functools
import importlib
import threading

import numpy as np

_PACKAGES = ("av", "imageio")


class VideoBackendMissing(ImportError):
    """Neither `av` nor `imageio` can be imported."""


def video_backend() -> str | None:
    """Name of the first importable video package (`"av"` or `"imageio"`), else None."""
    for name in _PACKAGES:
        try:
            importlib.import_module(name)
        except ImportError:
            continue
        return name
    return None


def require_video_backend(column: str, path: str) -> str:
    """Returns the video package to use, or raises naming the column and what to install."""
    backend = video_backend()
    if backend is None:
        raise VideoBackendMissing(
            f"image column {column!r} is stored as video ({path}); decoding it needs the "
            "'av' package (PyAV) or 'imageio' with 'imageio-ffmpeg', and neither is installed. "
            "Install one, e.g. `pip install 'driftjax[video]'` (imageio + imageio-ffmpeg) or "
            "`pip install av`."
        )
    return backend


def _decode_all_av(path: str) -> np.ndarray:
    import av  # noqa: PLC0415 (optional dependency)

    with av.open(path) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    return np.stack(frames)


def _decode_all_imageio(path: str) -> np.ndarray:
    import imageio.v2 as iio  # noqa: PLC0415 (optional dependency)

    reader = iio.get_reader(path, format="FFMPEG")
    try:
        frames = [np.asarray(f)[..., :3] for f in reader]
    finally:
        reader.close()
    return np.stack(frames)


_lock = threading.Lock()


@functools.lru_cache(maxsize=4)
def _decoded(path: str, backend: str) -> np.ndarray:
    # A whole file is decoded once and kept for a few files: LeRobot videos are short per
    # episode (v2.1) or hold consecutive episodes (v3.0), and the loader caches the resized
    # frames it needs, so re-decoding is rare.
    decode = _decode_all_av if backend == "av" else _decode_all_imageio
    return decode(path)


def read_video_frame(path: str, timestamp: float, fps: float, column: str) -> np.ndarray:
    """One RGB frame (H, W, 3) uint8 of the video at `path`, nearest to `timestamp` seconds."""
    backend = require_video_backend(column, path)
    with _lock:
        frames = _decoded(path, backend)
    i = int(round(timestamp * fps))
    if not 0 <= i < len(frames):
        raise ValueError(
            f"{path}: column {column!r} has no frame at t={timestamp:.3f}s "
            f"(frame {i}, the video holds {len(frames)})"
        )
    return frames[i]

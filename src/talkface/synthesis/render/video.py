"""A mesh trajectory at the marker rate as a video with the speech."""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Protocol

import numpy as np

from talkface.errors import ParameterError
from talkface.signal import FRAME_RATE
from talkface.synthesis.mesh import vertex_normals
from talkface.synthesis.render.media import DEFAULT_FPS, _speech_duration, write_mp4
from talkface.synthesis.render.renderer import DEFAULT_SIZE, Renderer

log = logging.getLogger(__name__)

#: video frames whose vertex normals are computed together
NORMALS_BLOCK = 64


class FrameSource(Protocol):
    """Frames (T, V, 3) fetched by index arrays, computed on demand: ``len(source)`` = T,
    ``source[index_array]`` -> (n, V, 3)."""

    def __len__(self) -> int: ...

    def __getitem__(self, index: np.ndarray) -> np.ndarray: ...


def video_frame_indices(n_samples: int, rate: float = FRAME_RATE,
                        fps: float = DEFAULT_FPS, duration: float | None = None) -> np.ndarray:
    """Trajectory samples shown by each video frame: (N,) int.

    Frame i is at time i / fps and shows the sample nearest to it, round(i * rate / fps),
    clipped to the trajectory; N = ceil(duration * fps) with ``duration`` defaulting to
    ``n_samples / rate``.
    """
    if n_samples < 1:
        raise ParameterError("n_samples: expected at least one trajectory sample")
    if rate <= 0 or fps <= 0:
        raise ParameterError(f"rate, fps: expected > 0, got {rate}, {fps}")
    duration = n_samples / rate if duration is None else float(duration)
    n = max(1, math.ceil(duration * fps - 1e-9))
    return np.minimum(np.round(np.arange(n) * rate / fps).astype(int), n_samples - 1)


def render_video(
    path: str | Path,
    vertices: np.ndarray | FrameSource,
    faces: np.ndarray,
    *,
    audio: str | Path | None = None,
    audio_samples: np.ndarray | None = None,
    audio_rate: int | None = None,
    rate: float = FRAME_RATE,
    fps: float = DEFAULT_FPS,
    size: int = DEFAULT_SIZE,
    neutral: np.ndarray | None = None,
    compare: np.ndarray | FrameSource | None = None,
    points: np.ndarray | None = None,
    compare_points: np.ndarray | None = None,
    duration: float | None = None,
    backend: str = "auto",
    part: np.ndarray | None = None,
) -> Path:
    """Render a mesh trajectory into an MP4 with the speech.

    Parameters
    ----------
    path : str or Path
    vertices : ndarray of shape (T, V, 3), or a lazy source (see :func:`frame_source`)
        The animated mesh at ``rate`` Hz (e.g. from :func:`talkface.synthesis.deform.deform`).
    faces : ndarray of shape (F, 3)
    audio, audio_samples, audio_rate
        The speech (see :func:`write_mp4`); its duration sets the video's unless ``duration``.
    rate : float
        Trajectory rate (120 Hz).
    fps : float
        Video frame rate (30).
    size : int
        Height and width of each face panel in pixels.
    neutral : ndarray of shape (V, 3), optional
        Frames the camera; defaults to the first frame.
    compare : ndarray of shape (T2, V, 3) or a lazy source, optional
        A second trajectory (e.g. the mesh driven by the recorded markers) shown on the right.
    points, compare_points : ndarray of shape (T, P, 3), optional
        Dots drawn over the left / right face (key points, recorded markers).
    duration : float, optional
        Video duration in seconds; default: the speech's, else T / rate.
    part : ndarray of shape (V,), optional
        ``FaceMesh.part`` (see :class:`Renderer`).
    """
    vertices = frame_source(vertices, "vertices")
    first = vertices[np.array([0])][0]
    if duration is None:
        duration = _speech_duration(audio, audio_samples, audio_rate)
    idx = video_frame_indices(len(vertices), rate, fps, duration)
    neutral = first if neutral is None else np.asarray(neutral, float)
    if compare is not None:
        compare = frame_source(compare, "compare")
        if compare[np.array([0])].shape[1:] != first.shape:
            raise ParameterError(f"compare: expected frames of shape {first.shape}")
        cidx = np.minimum(idx, len(compare) - 1)
    with Renderer(faces, neutral, width=size, height=size, backend=backend, part=part) as r:
        def frames() -> Iterator[np.ndarray]:
            # frames are fetched (and, from a lazy source, computed) in blocks: batched
            # normals, bounded memory
            for start in range(0, len(idx), NORMALS_BLOCK):
                block = np.asarray(vertices[idx[start:start + NORMALS_BLOCK]], dtype=np.float64)
                normals = vertex_normals(block, faces)
                if compare is not None:
                    cblock = np.asarray(compare[cidx[start:start + NORMALS_BLOCK]], np.float64)
                for n in range(len(block)):
                    i = idx[start + n]
                    img = r.render(block[n], normals[n],
                                   None if points is None else points[min(i, len(points) - 1)])
                    if compare is not None:
                        j = cidx[start + n]
                        pts = None if compare_points is None else compare_points[
                            min(j, len(compare_points) - 1)]
                        img = np.hstack([img, r.render(cblock[n], points=pts)])
                    yield img

        write_mp4(path, frames(), fps=fps, audio=audio, audio_samples=audio_samples,
                  audio_rate=audio_rate)
    log.info("wrote %s: %d frames at %g fps (%s)", path, len(idx), fps, r.backend)
    return Path(path)


def frame_source(frames: np.ndarray | FrameSource,
                 name: str = "vertices") -> np.ndarray | FrameSource:
    """An array (T, V, 3), or a lazy source of frames: anything with ``len()`` whose
    ``source[index_array]`` returns those frames as (n, V, 3) (e.g. a deformation computed on
    demand, so that long speech never holds every frame in memory)."""
    if isinstance(frames, np.ndarray) or not (hasattr(frames, "__len__")
                                              and hasattr(frames, "__getitem__")):
        frames = np.asarray(frames, dtype=np.float64)
        if frames.ndim != 3 or frames.shape[2] != 3:
            raise ParameterError(f"{name}: expected shape (T, V, 3), got {frames.shape}")
    if len(frames) == 0:
        raise ParameterError(f"{name}: no frames")
    probe = np.asarray(frames[np.array([0])])
    if probe.ndim != 3 or probe.shape[0] != 1 or probe.shape[2] != 3:
        raise ParameterError(f"{name}: frames must come as (n, V, 3), got {probe.shape}")
    return frames

"""Step 3: head-motion compensation (rigid fits to the neutral face, smoothed pose), the
neutral face of a take, and step 5: head-size normalisation."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from talkface.corpus.roles import MarkerRoles
from talkface.errors import DataError, ParameterError
from talkface.features.optical._checks import _check_labels, _check_markers, _missing
from talkface.features.optical.config import OpticalConfig
from talkface.features.optical.gaps import fill_gaps
from talkface.geometry import apply_rigid, kabsch, nearest_rotation
from talkface.signal import FRAME_RATE, lowpass


def compensate_head_motion(
    markers: np.ndarray,
    neutral: np.ndarray,
    ref_index: Sequence[int],
    *,
    weights: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Move every frame so that its head references fit the neutral ones (rigid, no scale).

    ``(T, M, 3), (M, 3) -> (T, M, 3), R (T, 3, 3), t (T, 3)``.  For each frame the Kabsch fit
    of ``markers[:, ref_index]`` onto ``neutral[ref_index]`` is applied to all its markers, so
    the output is in the head frame of the neutral face and what remains is facial motion.

    Parameters
    ----------
    markers : ndarray of shape (T, M, 3)
        Finite (fill gaps first).
    neutral : ndarray of shape (M, 3)
    ref_index : sequence of int, at least 3
        The head-reference markers.
    weights : ndarray of shape (T, len(ref_index)), optional
        Per-frame weights of the references (e.g. 0 for a filled reference while 3 others were
        seen, so that a reconstructed position cannot tilt the head).
    """
    x = _check_markers(markers, "markers")
    n = np.asarray(neutral, dtype=np.float64)
    idx = list(ref_index)
    if len(idx) < 3:
        raise ParameterError(f"ref_index needs at least 3 markers; got {idx}")
    r, t = kabsch(x[:, idx], n[idx], weights)
    return apply_rigid(r, t, x), r, t


def smooth_pose(
    rotation: np.ndarray, translation: np.ndarray, cutoff_hz: float,
    frame_rate: float = FRAME_RATE, order: int = 4, centre: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Low-pass a rigid-motion track: ``(T, 3, 3), (T, 3) -> (T, 3, 3), (T, 3)``.

    The pose ``x -> R x + t`` is written as the motion of ``centre`` c (default the origin),
    ``x -> R (x - c) + m`` with ``m = R c + t``; the 9 entries of R and the 3 of m are filtered
    by :func:`talkface.signal.lowpass` (a linear operation, accurate for the few degrees a head
    turns), each R is projected back onto the nearest rotation (SVD, det +1) and
    ``t = m - R c``. With c the head's centre the result does not depend on where the lab's
    origin is: smoothing t about a far origin carried the projection's correction of R, times
    the lever arm, into the markers (0.01-0.03 mm for a head 1.5 m from the origin).
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    c = np.zeros(3) if centre is None else np.asarray(centre, dtype=np.float64)
    moved = np.asarray(translation, dtype=np.float64) + rotation @ c
    # one filter call for the 12 columns (the filter runs on each column on its own)
    both = lowpass(np.hstack([rotation.reshape(-1, 9), moved]), cutoff_hz, frame_rate, order)
    r = nearest_rotation(both[:, :9].reshape(-1, 3, 3))
    m = both[:, 9:]
    return r, m - r @ c


def neutral_frame(
    neutral: np.ndarray,
    roles: MarkerRoles,
    *,
    config: OpticalConfig = OpticalConfig(),  # noqa: B008
    source: str | Path | None = None,
    n_iter: int = 3,
) -> np.ndarray:
    """One neutral face from a neutral take: ``(N, M, 3) or (M, 3) -> (M, 3)``.

    The take's gaps are filled (when N >= ``config.min_frames``), every frame is fitted rigidly
    (head references) onto the current mean, and the frames are averaged; a few iterations of
    this generalised Procrustes mean remove the head motion of the take and average its jitter
    down by sqrt(N).  The result is in the head frame of the take's first frame (to within the
    drift of the mean).

    Raises
    ------
    DataError
        A single frame with a missing marker, or a marker never seen in the take.
    """
    n = np.asarray(neutral, dtype=np.float64)
    if n.ndim == 2:
        n = n[None]
    n = _check_markers(n, "neutral")
    _check_labels(n, roles.labels)
    if len(n) == 1 or len(n) < config.min_frames:
        bad = np.flatnonzero(_missing(n).any(axis=0))
        if bad.size:
            raise DataError(source, f"neutral marker {roles.labels[bad[0]]!r} is missing")
    else:
        n, _ = fill_gaps(n, roles.labels, config=config, source=source)
    idx = roles.index(roles.head_reference)
    mean = n[0]
    for _ in range(n_iter):
        aligned, _, _ = compensate_head_motion(n, mean, idx)
        mean = aligned.mean(axis=0)
    return mean


def normalise_head_size(
    markers: np.ndarray,
    neutral: np.ndarray,
    pair_index: tuple[int, int],
    reference_mm: float | None,
    centre: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Scale markers and neutral so that the neutral's head-size pair is ``reference_mm`` apart.

    ``(T, M, 3), (M, 3) -> (T, M, 3), (M, 3), s`` with ``s = reference_mm / |n_a - n_b|`` and
    ``x -> c + s (x - c)``.  One factor per talker, taken from the neutral face: after head-motion
    compensation the skull markers of every frame sit on the neutral ones, so an utterance has no
    size of its own, and a per-utterance factor would only add its jitter.  Displacements scale
    by s whatever the centre c (default: the centroid of the neutral); a face k times larger
    gives the same features.  ``reference_mm=None`` means s = 1.
    """
    x = np.asarray(markers, dtype=np.float64)
    n = np.asarray(neutral, dtype=np.float64)
    if reference_mm is None:
        return x.copy(), n.copy(), 1.0
    d = float(np.linalg.norm(n[pair_index[0]] - n[pair_index[1]]))
    if not d > 0:
        raise ParameterError("the head-size pair of the neutral face coincides (distance 0)")
    s = float(reference_mm) / d
    c = n.mean(axis=0) if centre is None else np.asarray(centre, dtype=np.float64)
    return c + s * (x - c), c + s * (n - c), s

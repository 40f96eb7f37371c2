"""The paper's five preprocessing steps in its order, and ``V_disp``."""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from talkface.corpus.roles import MarkerRoles
from talkface.errors import ParameterError
from talkface.features.optical._checks import _check_labels, _check_markers, _missing
from talkface.features.optical.config import OpticalConfig
from talkface.features.optical.gaps import MarkerFill, fill_gaps
from talkface.features.optical.head import neutral_frame, normalise_head_size, smooth_pose
from talkface.features.optical.noise import spatial_denoise
from talkface.geometry import apply_rigid, kabsch
from talkface.signal import lowpass


@dataclass(frozen=True)
class CleanResult:
    """Output of :func:`clean_markers`.

    Attributes
    ----------
    markers : ndarray of shape (T, M', 3)
        Cleaned markers, mm, in the head frame of the neutral face (scaled by ``scale``).
    labels : tuple of str, length M'
        Their labels (eyebrows and nose ridge removed).
    neutral : ndarray of shape (M', 3)
        The neutral face in the same frame and scale: ``displacements(markers, neutral)``.
    filled : ndarray of shape (T, M') bool
        True where the recorded marker was missing and has been filled.
    fill_report : dict of str to MarkerFill
        For every recorded marker (including those later dropped).
    rotation : ndarray of shape (T, 3, 3)
    translation : ndarray of shape (T, 3)
        The head-motion compensation: frame t was mapped by x -> R_t x + t_t.
    scale : float
        The head-size factor s.
    """

    markers: np.ndarray
    labels: tuple[str, ...]
    neutral: np.ndarray
    filled: np.ndarray
    fill_report: dict[str, MarkerFill]
    rotation: np.ndarray = field(repr=False)
    translation: np.ndarray = field(repr=False)
    scale: float = 1.0


def clean_markers(
    recorded: np.ndarray,
    neutral: np.ndarray,
    roles: MarkerRoles,
    config: OpticalConfig = OpticalConfig(),  # noqa: B008
    *,
    source: str | Path | None = None,
) -> CleanResult:
    """The paper's five preprocessing steps, in its order (Sec. 2.1).

    ``(T, M, 3), (N, M, 3) -> CleanResult`` with markers (T, M', 3).

    1. :func:`fill_gaps`;
    2. eyebrow markers dropped (``config.drop_eyebrows``);
    3. head-motion compensation onto :func:`neutral_frame` of ``neutral``: per-frame
       :func:`talkface.geometry.kabsch` of the head references (a filled reference gets
       weight 0 in frames where 3 others were seen), the pose track smoothed by
       :func:`smooth_pose` at ``config.head_pose_hz``, applied to all markers; then the nose
       ridge is dropped (``config.drop_nose_ridge``);
    4. :func:`talkface.signal.lowpass` at ``config.lowpass_hz``, then :func:`spatial_denoise`
       (``config.spatial_denoise``);
    5. :func:`normalise_head_size` to ``config.head_size_mm``.

    Parameters
    ----------
    recorded : ndarray of shape (T, M, 3)
        Recorded markers, mm, NaN where missing, labels ``roles.labels``.
    neutral : ndarray of shape (N, M, 3) or (M, 3)
        The neutral take (recorded the same way) or one neutral face.
    roles : MarkerRoles
    config : OpticalConfig
    source : str or Path, optional
        The recorded file, named in error messages.

    Raises
    ------
    DataError
        Too few frames, a marker never seen (naming it), a bad neutral.
    """
    x = _check_markers(recorded, "recorded")
    labels = _check_labels(x, roles.labels)
    # the neutral is checked first: a bad neutral is a problem of another file
    n = _neutral_face(neutral, roles, config, None if source is None
                      else f"{source} (neutral)")
    filled, report = fill_gaps(x, labels, config=config, source=source)
    miss = _missing(x)

    keep = [m for m, lab in enumerate(labels)
            if not (config.drop_eyebrows and lab in roles.eyebrows)]

    ref = roles.index(roles.head_reference)
    seen = ~miss[:, ref]
    # a reconstructed reference is only trusted when the fit would otherwise be underdetermined
    w = np.where(seen.sum(axis=1, keepdims=True) >= 3, seen.astype(np.float64), 1.0)
    # the head is a heavy rigid body: its pose changes slowly, while the jitter of 4 references
    # would tilt it frame by frame and carry the noise, amplified by the lever arm, to the lips
    r, t = kabsch(filled[:, ref], n[ref], w)
    if config.head_pose_hz is not None:
        r, t = smooth_pose(r, t, config.head_pose_hz, config.frame_rate, config.lowpass_order,
                           centre=n[ref].mean(axis=0))
    moved = apply_rigid(r, t, filled)
    if config.drop_nose_ridge and roles.nose_ridge is not None:
        keep = [m for m in keep if labels[m] != roles.nose_ridge]

    out = moved[:, keep]
    if config.lowpass_hz is not None:
        smooth = lowpass(out, config.lowpass_hz, config.frame_rate, config.lowpass_order)
        if config.spatial_denoise:
            smooth = spatial_denoise(smooth, out - smooth, config.lowpass_hz,
                                     config.frame_rate, config.lowpass_order)
        out = smooth

    # the size is measured on the full neutral (the pair may include a dropped marker) and the
    # same scaling about the same centre is applied to the markers and the neutral
    pair = roles.index(roles.head_size_pair)
    _, n_scaled, s = normalise_head_size(n[None], n, (pair[0], pair[1]), config.head_size_mm)
    c = n.mean(axis=0)
    out = c + s * (out - c)
    if config.drop_head_reference:
        sel = [k for k, m in enumerate(keep) if labels[m] not in roles.head_reference]
        out, keep = out[:, sel], [keep[k] for k in sel]
    return CleanResult(
        markers=out,
        labels=tuple(labels[m] for m in keep),
        neutral=n_scaled[keep],
        filled=miss[:, keep],
        fill_report=report,
        rotation=r,
        translation=t,
        scale=s,
    )


#: neutral faces computed in this process, by (shape, sha256 of the take, roles, config)
_NEUTRAL_FACES: OrderedDict[tuple[object, ...], np.ndarray] = OrderedDict()
_NEUTRAL_FACES_KEPT = 8


def _neutral_face(neutral: np.ndarray, roles: MarkerRoles, config: OpticalConfig,
                  source: str | None) -> np.ndarray:
    """:func:`neutral_frame` of the take, computed once per process for the same take.

    Every utterance of a corpus is cleaned against the same neutral take, and the take's gap
    fill and Procrustes mean cost as much as the utterance's own cleaning.  The key is the
    take's bytes (not its identity: a caller may edit an array in place), the roles and the
    configuration; the face is returned read-only.  A take that fails is not remembered, so
    the error names the current ``source`` every time.
    """
    n = np.ascontiguousarray(neutral, dtype=np.float64)
    key = (n.shape, hashlib.sha256(n.tobytes()).hexdigest(), roles, config)
    face = _NEUTRAL_FACES.get(key)
    if face is None:
        face = neutral_frame(n, roles, config=config, source=source)
        face.setflags(write=False)
        _NEUTRAL_FACES[key] = face
        while len(_NEUTRAL_FACES) > _NEUTRAL_FACES_KEPT:
            _NEUTRAL_FACES.popitem(last=False)
    else:
        _NEUTRAL_FACES.move_to_end(key)
    return face


def displacements(markers: np.ndarray, neutral: np.ndarray) -> np.ndarray:
    """``V_disp``: ``(T, M', 3), (M', 3) -> (T, 3M')``, marker-major ``[x0, y0, z0, x1, ...]``.

    Cleaned markers minus the cleaned neutral face (both from :class:`CleanResult`).
    """
    x = _check_markers(markers, "markers")
    n = np.asarray(neutral, dtype=np.float64)
    if n.shape != x.shape[1:]:
        raise ParameterError(f"neutral must have shape {x.shape[1:]}; got {n.shape}")
    return (x - n).reshape(len(x), -1)

"""Optical preprocessing and optical features (paper Sec. 2.1 and 4.1).

The recorded markers (T, M, 3) in mm, NaN where a marker was not seen, go through the paper's
five preprocessing steps, in its order:

1. gap filling: short interior gaps by a cubic spline through the marker's own track, longer
   and edge gaps by a low-rank (iterative PCA) reconstruction from the correlated markers;
2. eyebrow-motion removal: the eyebrow markers move on their own and are dropped;
3. head-motion compensation: a rigid Kabsch fit of the head-reference markers of every frame to
   the neutral face (the pose track low-passed), applied to all markers; the nose-ridge marker
   is dropped afterwards;
4. noise removal: a zero-phase Butterworth low-pass, then Wiener shrinkage of the principal
   components (jitter is spread over all coordinates, facial motion over a few axes);
5. head-size normalisation: a scale so that the head-size pair of the neutral face is a given
   distance.

Then ``V_disp`` (T, 3M') = markers - neutral, and :class:`OpticalTransform` holds the global
linear map ``W_lms`` from ``[lsp, 1]`` (Eq. 1) and the PCA of the residual (``W_ipca``, Eq. 2).
See docs/features-optical.md.

Public API
----------
MarkerRoles          which label plays which role (corpus.toml ``[markers]``)
OpticalConfig        frozen preprocessing settings
CleanResult          markers, labels, neutral, fill mask and report of :func:`clean_markers`
MarkerFill           per-marker fill report entry
fill_gaps            (T, M, 3) with NaN -> (T, M, 3) filled, report
kabsch               rigid (rotation + translation) least-squares fit, batched over frames
compensate_head_motion  (T, M, 3) -> (T, M, 3) in the neutral head frame, R (T,3,3), t (T,3)
smooth_pose          low-pass of a (R, t) track, re-projected onto rotations
neutral_frame        (N, M, 3) recorded neutral take -> (M, 3) one neutral face
lowpass              zero-phase Butterworth low-pass along time
spatial_denoise      Wiener shrinkage of the markers' principal components
normalise_head_size  scale markers and neutral so that the head-size pair has a given length
clean_markers        the five steps
displacements        (T, M', 3), (M', 3) -> (T, 3M')  V_disp
OpticalTransform     W_lms + PCA of the residual: fit / transform / inverse / save / load
marker_errors        (T, M', 3) cleaned vs truth -> (T, M') Euclidean displacement error, mm
truth_errors         RMS and 99th percentile of those, overall / outside gaps / inside gaps
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.interpolate
import scipy.signal

from talkface.errors import DataError, NotFittedError, ParameterError
from talkface.io import load_artifact, save_artifact

__all__ = [
    "CleanResult",
    "MarkerFill",
    "MarkerRoles",
    "OpticalConfig",
    "OpticalTransform",
    "clean_markers",
    "compensate_head_motion",
    "displacements",
    "fill_gaps",
    "kabsch",
    "lowpass",
    "marker_errors",
    "neutral_frame",
    "normalise_head_size",
    "smooth_pose",
    "spatial_denoise",
    "truth_errors",
]

TRANSFORM_KIND = "optical-transform"
TRANSFORM_VERSION = 1


# --------------------------------------------------------------------------------------------
# roles and configuration
# --------------------------------------------------------------------------------------------


def _names(value: object, key: str) -> tuple[str, ...]:
    if isinstance(value, str):
        return (value,)
    if not isinstance(value, Sequence) or not all(isinstance(v, str) for v in value):
        raise ParameterError(f"marker role {key!r} must be a label or a list of labels; "
                             f"got {value!r}")
    return tuple(value)


@dataclass(frozen=True)
class MarkerRoles:
    """Which marker label plays which role in preprocessing.

    Attributes
    ----------
    labels : tuple of str, length M
        The labels in the order of the marker axis of the arrays they describe.
    head_reference : tuple of str, at least 3
        Markers rigid on the skull; their fit to the neutral face defines the head motion.
    nose_ridge : str or None
        Dropped after head-motion compensation (the paper, Sec. 4.1).
    head_size_pair : tuple of (str, str)
        Two skull markers whose distance measures the head size.
    eyebrows : tuple of str
        Markers that move on their own, not with speech; excluded from the features.
    lips : tuple of str
        Lip markers (informational; used by evaluation, not by preprocessing).
    """

    labels: tuple[str, ...]
    head_reference: tuple[str, ...]
    nose_ridge: str | None
    head_size_pair: tuple[str, str]
    eyebrows: tuple[str, ...] = ()
    lips: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        labels = tuple(self.labels)
        object.__setattr__(self, "labels", labels)
        for name in ("head_reference", "head_size_pair", "eyebrows", "lips"):
            object.__setattr__(self, name, _names(getattr(self, name), name))
        if len(set(labels)) != len(labels):
            dup = sorted({x for x in labels if labels.count(x) > 1})
            raise ParameterError(f"marker labels must be unique; repeated: {dup}")
        known = set(labels)
        roles = {"head_reference": self.head_reference, "head_size_pair": self.head_size_pair,
                 "eyebrows": self.eyebrows, "lips": self.lips,
                 "nose_ridge": () if self.nose_ridge is None else (self.nose_ridge,)}
        for key, names in roles.items():
            missing = [n for n in names if n not in known]
            if missing:
                raise ParameterError(f"marker role {key!r} names {missing}, not among the "
                                     f"labels {list(labels)}")
        if len(set(self.head_reference)) < 3:
            raise ParameterError("head_reference must name at least 3 distinct markers (a rigid "
                                 f"fit needs 3); got {list(self.head_reference)}")
        if len(self.head_size_pair) != 2 or self.head_size_pair[0] == self.head_size_pair[1]:
            raise ParameterError("head_size_pair must name 2 distinct markers; got "
                                 f"{list(self.head_size_pair)}")
        if set(self.eyebrows) & set(self.head_reference):
            raise ParameterError("a marker cannot be both an eyebrow and a head reference")

    @classmethod
    def from_mapping(
        cls,
        mapping: Mapping[str, Any],
        *,
        labels: Sequence[str] | None = None,
        source: str | Path | None = None,
    ) -> MarkerRoles:
        """Build the roles from a corpus.toml ``[markers]`` table.

        Parameters
        ----------
        mapping : mapping
            Keys ``head_reference``, ``nose_ridge``, ``head_size_pair``, optional ``eyebrows``,
            ``lips`` and (unless ``labels`` is given) ``labels``; other keys are ignored.
        labels : sequence of str, optional
            The labels of the file the roles will be applied to (its marker order); default
            ``mapping["labels"]``.
        source : str or Path, optional
            Named in the error message (e.g. the corpus.toml path).

        Raises
        ------
        DataError
            A required key is absent or a role names an unknown label.
        """
        try:
            labs = mapping["labels"] if labels is None else labels
            return cls(
                labels=tuple(labs),
                head_reference=_names(mapping["head_reference"], "head_reference"),
                nose_ridge=mapping.get("nose_ridge"),
                head_size_pair=_names(mapping["head_size_pair"], "head_size_pair"),  # type: ignore[arg-type]
                eyebrows=_names(mapping.get("eyebrows", ()), "eyebrows"),
                lips=_names(mapping.get("lips", ()), "lips"),
            )
        except KeyError as exc:
            raise DataError(source, f"marker roles: missing key {exc.args[0]!r}") from None
        except ParameterError as exc:
            raise DataError(source, f"marker roles: {exc}") from None

    def index(self, names: Sequence[str]) -> list[int]:
        """Positions of ``names`` on the marker axis."""
        return [self.labels.index(n) for n in names]


def _require(ok: bool, name: str, expected: str, got: object) -> None:
    if not ok:
        raise ParameterError(f"{name} must be {expected}; got {got!r}")


@dataclass(frozen=True)
class OpticalConfig:
    """Settings of the optical preprocessing (:func:`clean_markers`).

    Attributes
    ----------
    frame_rate : float > 0
        Marker frames per second (the paper: 120).
    max_spline_gap : int >= 0
        Interior gaps of at most this many frames are filled by a cubic spline through the
        marker's own track; longer and edge gaps by the low-rank fill.
    fill_rank : int >= 1 or None
        Principal components of the other markers used to reconstruct a long gap; None chooses
        it per gap by blocked cross-validation on the frames where the marker was seen.
    fill_max_rank : int >= 1
        Largest rank the cross-validation tries.
    drop_eyebrows : bool
        Step 2: exclude the eyebrow markers from the output.
    drop_nose_ridge : bool
        Drop the nose-ridge marker after head-motion compensation (as the paper).
    drop_head_reference : bool
        Also leave the other head-reference markers out of the output (after all five steps, so
        the cleaning itself is unchanged). After head-motion compensation they are constant
        but for noise: as speech features they carry nothing, drag the mean per-dimension
        correlation towards zero and blow up range- and variance-normalised distances.
    lowpass_hz : float > 0 or None
        Step 4 cutoff (-6 dB point of the zero-phase filter); None skips the step.
    lowpass_order : int >= 1
        Butterworth order of one pass (sosfiltfilt doubles it).
    head_size_mm : float > 0 or None
        Step 5: the head-size pair of the neutral face is scaled to this distance; None keeps the
        talker's own size (scale 1), which is right for a single-talker corpus.
    min_frames : int >= 4
        Fewer recorded frames than this is a DataError.
    head_pose_hz : float > 0 or None
        Cutoff of the low-pass applied to the per-frame head pose (:func:`smooth_pose`); None
        uses every frame's own fit.  The head is a heavy rigid body whose motion lies well
        below this, while the pose fitted to 4 jittering references is noisy, and a lever arm of
        about 100 mm from the references to the lips magnifies that noise.
    spatial_denoise : bool
        After the low-pass, shrink the principal components of the utterance's markers by
        their Wiener gain (:func:`spatial_denoise`); needs ``lowpass_hz``.
    """

    frame_rate: float = 120.0
    max_spline_gap: int = 10
    fill_rank: int | None = None
    fill_max_rank: int = 30
    drop_eyebrows: bool = True
    drop_nose_ridge: bool = True
    drop_head_reference: bool = True
    lowpass_hz: float | None = 15.0
    lowpass_order: int = 4
    head_size_mm: float | None = None
    min_frames: int = 8
    head_pose_hz: float | None = 4.0
    spatial_denoise: bool = True

    def __post_init__(self) -> None:
        _require(self.frame_rate > 0, "frame_rate", "> 0", self.frame_rate)
        _require(isinstance(self.max_spline_gap, int) and self.max_spline_gap >= 0,
                 "max_spline_gap", "an int >= 0", self.max_spline_gap)
        _require(self.fill_rank is None or (isinstance(self.fill_rank, int)
                                            and self.fill_rank >= 1),
                 "fill_rank", "None or an int >= 1", self.fill_rank)
        _require(isinstance(self.fill_max_rank, int) and self.fill_max_rank >= 1,
                 "fill_max_rank", "an int >= 1", self.fill_max_rank)
        _require(self.lowpass_hz is None or 0 < self.lowpass_hz < self.frame_rate / 2,
                 "lowpass_hz", f"None or in (0, {self.frame_rate / 2}) Hz", self.lowpass_hz)
        _require(isinstance(self.lowpass_order, int) and self.lowpass_order >= 1,
                 "lowpass_order", "an int >= 1", self.lowpass_order)
        _require(self.head_size_mm is None or self.head_size_mm > 0, "head_size_mm",
                 "None or > 0", self.head_size_mm)
        _require(isinstance(self.min_frames, int) and self.min_frames >= 4, "min_frames",
                 "an int >= 4", self.min_frames)

    def to_dict(self) -> dict[str, object]:
        """The settings as a JSON-serialisable dict (for transform metadata)."""
        return dataclasses.asdict(self)


# --------------------------------------------------------------------------------------------
# input checks
# --------------------------------------------------------------------------------------------


def _check_markers(markers: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(markers, dtype=np.float64)
    if x.ndim != 3 or x.shape[2] != 3:
        raise ParameterError(f"{name} must have shape (T, M, 3); got {x.shape}")
    return x


def _check_labels(x: np.ndarray, labels: Sequence[str]) -> tuple[str, ...]:
    labels = tuple(labels)
    if len(labels) != x.shape[1]:
        raise ParameterError(f"{len(labels)} labels for {x.shape[1]} markers")
    return labels


def _missing(x: np.ndarray) -> np.ndarray:
    """(T, M, 3) -> (T, M) True where any coordinate is not finite (the marker was not seen)."""
    return ~np.isfinite(x).all(axis=2)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(T,) bool -> [(start, length)] of the True runs."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1)
    return [(int(s), int(e - s)) for s, e in zip(starts, ends, strict=True)]


# --------------------------------------------------------------------------------------------
# 1. gap filling
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MarkerFill:
    """What :func:`fill_gaps` did to one marker.

    Attributes
    ----------
    frames_filled : int
        Frames in which the marker was missing and is now filled.
    gaps : tuple of (start, length, method)
        Each gap (a run of missing frames) and how it was filled: ``"spline"`` (short interior
        gap), ``"pca"`` (long or edge gap, low-rank reconstruction from the other markers) or
        ``"interp"`` (frames in which no marker at all was seen: spline inside, hold at edges).
    """

    frames_filled: int = 0
    gaps: tuple[tuple[int, int, str], ...] = ()

    def frames_by(self, method: str) -> int:
        """Frames filled with ``method``."""
        return sum(n for _, n, m in self.gaps if m == method)


def _spline(t: np.ndarray, y: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Interpolate (n, 3) samples y at times t onto ``at``; not-a-knot cubic from 4 samples."""
    if len(t) >= 4:
        # outside the seen range the nearest value is held: a cubic would run away
        return scipy.interpolate.CubicSpline(t, y, axis=0)(np.clip(at, t[0], t[-1]))
    # 1-3 samples cannot carry a cubic; linear (held flat outside) is the honest fallback
    return np.stack([np.interp(at, t, y[:, k]) for k in range(y.shape[1])], axis=1)


def _principal_axes(xc: np.ndarray) -> np.ndarray:
    """(n, D) centred -> (D, D) principal axes as rows, by decreasing variance.

    An eigendecomposition of the D x D scatter matrix: for the tall matrices here (frames by
    coordinates) it is several times cheaper than an SVD of the data.
    """
    lam, vec = np.linalg.eigh(xc.T @ xc)
    return vec[:, ::-1].T


def _pcr_fit(
    x: np.ndarray, y: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Principal component regression y ~ [scores_k(x), 1]: returns (mean_x, axes (k, D), coef)."""
    mu = x.mean(axis=0)
    axes = _principal_axes(x - mu)[:k]
    z = np.hstack([(x - mu) @ axes.T, np.ones((len(x), 1))])
    coef = np.linalg.lstsq(z, y, rcond=None)[0]
    return mu, axes, coef


def _pcr_predict(fit: tuple[np.ndarray, np.ndarray, np.ndarray], x: np.ndarray) -> np.ndarray:
    mu, axes, coef = fit
    return np.hstack([(x - mu) @ axes.T, np.ones((len(x), 1))]) @ coef


def _choose_rank(x: np.ndarray, y: np.ndarray, max_rank: int, n_folds: int = 5) -> int:
    """Rank with the least error predicting contiguous held-out blocks (gaps are contiguous)."""
    n = len(x)
    top = max(1, min(max_rank, x.shape[1], (n * (n_folds - 1)) // n_folds - 2))
    err = np.zeros(top)
    for fold in np.array_split(np.arange(n), n_folds):
        train = np.ones(n, dtype=bool)
        train[fold] = False
        mu = x[train].mean(axis=0)
        vt = _principal_axes(x[train] - mu)
        ztr, zte = (x[train] - mu) @ vt[:top].T, (x[fold] - mu) @ vt[:top].T
        for k in range(1, top + 1):
            a = np.hstack([ztr[:, :k], np.ones((len(ztr), 1))])
            coef = np.linalg.lstsq(a, y[train], rcond=None)[0]
            pred = np.hstack([zte[:, :k], np.ones((len(zte), 1))]) @ coef
            err[k - 1] += float(np.sum((pred - y[fold]) ** 2))
    return int(np.argmin(err) + 1)


#: seen frames on each side of a gap over which the model-to-track offset is averaged
_BRIDGE_FRAMES = 5


def _regression_fill(
    x: np.ndarray, avail: np.ndarray, m: int, frames: np.ndarray, rank: int | None,
    max_rank: int,
) -> np.ndarray | None:
    """Reconstruct marker m over one gap from the markers seen throughout it.

    Principal component regression of m's coordinates on the other markers, fitted on the
    frames where m and all of them were seen; the rank is cross-validated unless given.  The
    prediction is then shifted by the residual at the gap's ends (interpolated linearly across
    the gap), so that the filled track joins the seen one without a step.  Returns (n, 3), or
    None when no other marker was seen throughout the gap.
    """
    T, M, _ = x.shape
    pred = [j for j in range(M) if j != m and avail[frames, j].all()]
    if not pred:
        return None
    train = avail[:, m] & avail[:, pred].all(axis=1)
    if train.sum() < 8:
        return None
    xs = x[:, pred].reshape(T, -1)
    k = rank if rank is not None else _choose_rank(xs[train], x[train, m], max_rank)
    k = max(1, min(k, int(train.sum()) - 2, xs.shape[1]))
    fit = _pcr_fit(xs[train], x[train, m], k)
    out = _pcr_predict(fit, xs[frames])
    # bridge the offset between model and track at the seen neighbours of the gap, averaged
    # over a few frames on each side so that one jittered sample does not shift the whole fill
    offsets, anchors = [], []
    for side in (-1, 1):
        edge = frames[0] if side < 0 else frames[-1]
        near = edge + side * np.arange(1, _BRIDGE_FRAMES + 1)
        near = near[(near >= 0) & (near < T)]
        near = near[train[near]]
        if near.size:
            offsets.append(np.mean(x[near, m] - _pcr_predict(fit, xs[near]), axis=0))
            anchors.append(edge + side)
    if len(offsets) == 2:
        w = (frames - anchors[0]) / (anchors[1] - anchors[0])
        out += (1 - w)[:, None] * offsets[0] + w[:, None] * offsets[1]
    elif offsets:
        out += offsets[0]
    return out


def fill_gaps(
    markers: np.ndarray,
    labels: Sequence[str],
    *,
    config: OpticalConfig = OpticalConfig(),  # noqa: B008 (frozen, so a shared default is safe)
    source: str | Path | None = None,
) -> tuple[np.ndarray, dict[str, MarkerFill]]:
    """Fill the gaps (non-finite frames) of every marker track.

    ``(T, M, 3) -> (T, M, 3)`` float64, finite.

    A gap of at most ``config.max_spline_gap`` frames with seen frames on both sides is filled
    by a not-a-knot cubic spline through the marker's own seen frames (exact for a cubic
    polynomial; over a few frames a marker is smooth).  Longer gaps and gaps touching the start
    or end, where a spline would have to extrapolate, are reconstructed from the correlated
    markers by principal component regression: the marker's coordinates are regressed on the
    leading principal components of the markers seen throughout the gap, fitted on the frames
    where all of them were seen (rank ``config.fill_rank``, or chosen by blocked
    cross-validation), and the result is shifted to join the track at the gap's ends
    (method ``"pca"``).  A gap that no other marker saw throughout is interpolated from the
    track itself (spline inside, nearest value held at the edges; method ``"interp"``).

    Parameters
    ----------
    markers : ndarray of shape (T, M, 3)
        mm; NaN (or any non-finite coordinate) marks a marker not seen in that frame.
    labels : sequence of str, length M
        Named in the report and in errors.
    config : OpticalConfig
    source : str or Path, optional
        The file, named in error messages.

    Returns
    -------
    filled : ndarray of shape (T, M, 3)
    report : dict of str to MarkerFill
        One entry per label (``frames_filled`` 0 if nothing was missing).

    Raises
    ------
    DataError
        Fewer than ``config.min_frames`` frames, or a marker never seen.
    """
    x = _check_markers(markers, "markers")
    labels = _check_labels(x, labels)
    T, M, _ = x.shape
    if T < config.min_frames:
        raise DataError(source, f"only {T} marker frames (need at least {config.min_frames})")
    miss = _missing(x)
    for m in np.flatnonzero(miss.all(axis=0)):
        raise DataError(source, f"marker {labels[m]!r} is missing in every frame")
    out = np.where(miss[:, :, None], np.nan, x)
    t = np.arange(T, dtype=np.float64)
    gaps: dict[int, list[tuple[int, int, str]]] = {m: [] for m in range(M)}
    for m in range(M):
        seen = ~miss[:, m]
        for s, n in _runs(miss[:, m]):
            interior = s > 0 and s + n < T
            frames = np.arange(s, s + n)
            if interior and n <= config.max_spline_gap:
                out[frames, m] = _spline(t[seen], x[seen, m], t[frames])
                gaps[m].append((s, n, "spline"))
            else:
                gaps[m].append((s, n, "pca"))
    # long and edge gaps, after the splines so that spline-filled frames can serve as
    # predictors; a gap that no other marker saw throughout falls back to the track itself
    avail = np.isfinite(out).all(axis=2)
    for m in range(M):
        for i, (s0, n, method) in enumerate(gaps[m]):
            if method != "pca":
                continue
            frames = np.arange(s0, s0 + n)
            fill = _regression_fill(out, avail, m, frames, config.fill_rank,
                                    config.fill_max_rank)
            if fill is None:
                gaps[m][i] = (s0, n, "interp")
            else:
                out[frames, m] = fill
    left = ~np.isfinite(out).all(axis=2)
    for m in np.flatnonzero(left.any(axis=0)):
        ok = ~left[:, m]
        out[left[:, m], m] = _spline(t[ok], out[ok, m], t[left[:, m]])
    report = {labels[m]: MarkerFill(int(miss[:, m].sum()), tuple(gaps[m])) for m in range(M)}
    return out, report


# --------------------------------------------------------------------------------------------
# 3. head-motion compensation
# --------------------------------------------------------------------------------------------


def kabsch(
    source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid motion (rotation, translation; no scaling, no reflection).

    ``(..., K, 3), (..., K, 3) -> R (..., 3, 3), t (..., 3)`` minimising
    ``sum_k w_k |R source_k + t - target_k|^2`` (Kabsch 1976: SVD of the weighted
    cross-covariance, with the sign of the last singular vector fixed so that det R = +1).

    Parameters
    ----------
    source : ndarray of shape (..., K, 3)
        Points to move, e.g. the head references of every frame, (T, K, 3).
    target : ndarray of shape (K, 3) or (..., K, 3)
        Where they should go (broadcast against ``source``), e.g. the neutral references.
    weights : ndarray of shape (..., K), optional
        Non-negative point weights; default all 1.  At least 3 non-collinear points need a
        positive weight for the rotation to be unique.

    Returns
    -------
    R : ndarray of shape (..., 3, 3)
    t : ndarray of shape (..., 3)
        ``target ≈ source @ R.swapaxes(-1, -2) + t[..., None, :]``.
    """
    p = np.asarray(source, dtype=np.float64)
    q = np.broadcast_to(np.asarray(target, dtype=np.float64), p.shape)
    w = np.ones(p.shape[:-1]) if weights is None else np.broadcast_to(
        np.asarray(weights, dtype=np.float64), p.shape[:-1])
    wn = w / np.sum(w, axis=-1, keepdims=True)
    pc = np.einsum("...k,...ki->...i", wn, p)
    qc = np.einsum("...k,...ki->...i", wn, q)
    h = np.einsum("...k,...ki,...kj->...ij", wn, p - pc[..., None, :], q - qc[..., None, :])
    u, _, vt = np.linalg.svd(h)
    v = np.swapaxes(vt, -1, -2)
    ut = np.swapaxes(u, -1, -2)
    d = np.sign(np.linalg.det(v @ ut))
    d = np.where(d == 0, 1.0, d)
    v = v.copy()
    v[..., :, 2] *= d[..., None]
    r = v @ ut
    t = qc - np.einsum("...ij,...j->...i", r, pc)
    return r, t


def _apply(r: np.ndarray, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """R (T, 3, 3), t (T, 3) applied to x (T, M, 3)."""
    return np.einsum("tij,tmj->tmi", r, x) + t[:, None, :]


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
    return _apply(r, t, x), r, t


def smooth_pose(
    rotation: np.ndarray, translation: np.ndarray, cutoff_hz: float, frame_rate: float = 120.0,
    order: int = 4,
) -> tuple[np.ndarray, np.ndarray]:
    """Low-pass a rigid-motion track: ``(T, 3, 3), (T, 3) -> (T, 3, 3), (T, 3)``.

    The 12 entries of (R, t) are filtered by :func:`lowpass` (a linear operation on the affine
    map, accurate for the few degrees a head turns) and each R is projected back onto the
    nearest rotation (SVD, det +1).
    """
    r = lowpass(np.asarray(rotation, dtype=np.float64).reshape(-1, 9), cutoff_hz, frame_rate,
                order).reshape(-1, 3, 3)
    t = lowpass(np.asarray(translation, dtype=np.float64), cutoff_hz, frame_rate, order)
    u, _, vt = np.linalg.svd(r)
    d = np.sign(np.linalg.det(u @ vt))
    u[..., :, 2] *= d[..., None]
    return u @ vt, t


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


# --------------------------------------------------------------------------------------------
# 4. noise removal, 5. head-size normalisation
# --------------------------------------------------------------------------------------------


def lowpass(
    x: np.ndarray, cutoff_hz: float, frame_rate: float = 120.0, order: int = 4
) -> np.ndarray:
    """Zero-phase Butterworth low-pass along the first (time) axis.

    ``(T, ...) -> (T, ...)``.  ``sosfiltfilt`` runs the order-``order`` filter forwards and
    backwards: no delay (lip events stay aligned with the audio), magnitude |H|^2, i.e. -6 dB
    at ``cutoff_hz`` and an effective order 2 * ``order``.  The ends are odd-extended by
    3 * frame_rate / cutoff_hz samples (at most T - 1), which carries a linear trend through
    the edges without a start-up transient.
    """
    _require(0 < cutoff_hz < frame_rate / 2, "cutoff_hz", f"in (0, {frame_rate / 2})", cutoff_hz)
    x = np.asarray(x, dtype=np.float64)
    sos = scipy.signal.butter(order, cutoff_hz, fs=frame_rate, output="sos")
    # the odd extension must outlast the filter's transient (about fs / fc samples), or a low
    # cutoff leaves edge artefacts; scipy's default (3 * (2 * sections + 1)) is for high cutoffs
    padlen = min(max(3 * (2 * len(sos) + 1), int(np.ceil(3 * frame_rate / cutoff_hz))),
                 x.shape[0] - 1)
    return scipy.signal.sosfiltfilt(sos, x, axis=0, padlen=padlen)


def _noise_gains(cutoff_hz: float, frame_rate: float, order: int) -> tuple[float, float]:
    """Power fractions of white noise passed by :func:`lowpass` and by its complement."""
    sos = scipy.signal.butter(order, cutoff_hz, fs=frame_rate, output="sos")
    _, h = scipy.signal.sosfreqz(sos, worN=4096)
    h2 = np.abs(h) ** 2  # filtfilt: |H|^2 in amplitude
    return float(np.mean(h2**2)), float(np.mean((1.0 - h2) ** 2))


def spatial_denoise(
    smooth: np.ndarray, residual: np.ndarray, cutoff_hz: float, frame_rate: float = 120.0,
    order: int = 4,
) -> np.ndarray:
    """Wiener shrinkage of the low-passed markers along their principal axes.

    ``(T, M, 3), (T, M, 3) -> (T, M, 3)``.  The jitter that survives the low-pass is spread over
    all 3M coordinates, the facial motion over a few principal axes.  The per-coordinate noise
    variance is estimated from ``residual`` (what the low-pass removed, which is nearly all
    noise), scaled to the pass band; each principal component of ``smooth`` (variance lambda) is
    then multiplied by max(0, 1 - sigma^2 / lambda), the Wiener gain: axes carrying motion keep
    it, axes carrying only noise are removed.
    """
    x = np.asarray(smooth, dtype=np.float64)
    T = len(x)
    y = x.reshape(T, -1)
    passed, removed = _noise_gains(cutoff_hz, frame_rate, order)
    sigma2 = float(np.mean(np.asarray(residual) ** 2)) / removed * passed
    mu = y.mean(axis=0)
    u, s, vt = np.linalg.svd(y - mu, full_matrices=False)
    lam = s**2 / max(T - 1, 1)
    gain = np.clip(1.0 - sigma2 / np.maximum(lam, np.finfo(float).tiny), 0.0, 1.0)
    return (mu + (u * (s * gain)) @ vt).reshape(x.shape)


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


# --------------------------------------------------------------------------------------------
# the five steps
# --------------------------------------------------------------------------------------------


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
       :func:`kabsch` of the head references (a filled reference gets weight 0 in frames where 3
       others were seen), the pose track smoothed by :func:`smooth_pose` at
       ``config.head_pose_hz``, applied to all markers; then the nose ridge is dropped
       (``config.drop_nose_ridge``);
    4. :func:`lowpass` at ``config.lowpass_hz``, then :func:`spatial_denoise`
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
    n = neutral_frame(neutral, roles, config=config, source=None if source is None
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
        r, t = smooth_pose(r, t, config.head_pose_hz, config.frame_rate, config.lowpass_order)
    moved = _apply(r, t, filled)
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


def displacements(markers: np.ndarray, neutral: np.ndarray) -> np.ndarray:
    """``V_disp``: ``(T, M', 3), (M', 3) -> (T, 3M')``, marker-major ``[x0, y0, z0, x1, ...]``.

    Cleaned markers minus the cleaned neutral face (both from :class:`CleanResult`).
    """
    x = _check_markers(markers, "markers")
    n = np.asarray(neutral, dtype=np.float64)
    if n.shape != x.shape[1:]:
        raise ParameterError(f"neutral must have shape {x.shape[1:]}; got {n.shape}")
    return (x - n).reshape(len(x), -1)


# --------------------------------------------------------------------------------------------
# W_lms and PCA (Eq. 1, 2)
# --------------------------------------------------------------------------------------------


def _with_intercept(lsp: np.ndarray) -> np.ndarray:
    return np.hstack([lsp, np.ones((len(lsp), 1))])


def _pairs(lsp: np.ndarray, vdisp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(lsp, dtype=np.float64)
    v = np.asarray(vdisp, dtype=np.float64)
    if a.ndim != 2 or v.ndim != 2 or len(a) != len(v):
        raise ParameterError(f"lsp (T, P) and vdisp (T, D) must be 2-D with equal T; got "
                             f"{a.shape} and {v.shape}")
    if not (np.isfinite(a).all() and np.isfinite(v).all()):
        raise ParameterError("lsp and vdisp must be finite")
    return a, v


class OpticalTransform:
    """The global linear map ``W_lms`` and the PCA of its residual (Eq. 1 and 2).

    Fitted on training utterances only; applied to any utterance::

        V_r   = V_disp - [lsp, 1] W_lms                      (Eq. 1)
        V_rpc = (V_r - mean) W_ipca^T                         (T, K)
        V_disp = [lsp, 1] W_lms + V_rpc W_ipca + mean         (Eq. 2)

    Parameters
    ----------
    labels : sequence of str, optional
        Marker labels of the V_disp columns (stored in the saved file).
    config : OpticalConfig, optional
        The preprocessing that produced V_disp (stored in the saved file).

    Attributes
    ----------
    w_lms_ : ndarray of shape (P + 1, D)
        ``[lsp, 1] @ w_lms_`` predicts V_disp; the last row is the intercept.
    mean_ : ndarray of shape (D,)
        Mean of the residual V_r over the training frames.
    components_ : ndarray of shape (K, D)
        ``W_ipca``: the K leading principal axes of V_r (orthonormal rows).
    explained_variance_ : ndarray of shape (min(n_frames, D),)
        Variance of V_r along every principal axis (all, not only the K kept).
    explained_variance_lms_ : float
        Fraction of the total V_disp variance (over all training frames) removed by W_lms.
    n_lms_frames_, n_frames_ : int
        Frames used for W_lms and for the PCA.
    """

    def __init__(self, *, labels: Sequence[str] | None = None,
                 config: OpticalConfig | None = None) -> None:
        self.labels = None if labels is None else tuple(labels)
        self.config = config

    # -- fitting -------------------------------------------------------------------------------

    def fit(
        self,
        lsp_list: Sequence[np.ndarray],
        vdisp_list: Sequence[np.ndarray],
        *,
        lms_seconds: float | None = 120.0,
        frame_rate: float = 120.0,
        n_components: int | None = None,
        variance: float | None = None,
    ) -> OpticalTransform:
        """Fit W_lms and the residual PCA on training utterances.

        Parameters
        ----------
        lsp_list : sequence of ndarray of shape (T_i, P)
            LSP features (P = 17) of each training utterance.
        vdisp_list : sequence of ndarray of shape (T_i, D)
            Their displacements (:func:`displacements`).
        lms_seconds : float > 0 or None
            W_lms is estimated on the first ``lms_seconds`` of training speech, utterances taken
            in the given order (the paper: 2 minutes); None uses all frames.
        frame_rate : float
            Frames per second, to turn ``lms_seconds`` into frames.
        n_components : int >= 1, optional
            Principal components kept (the paper: 20).
        variance : float in (0, 1], optional
            Keep the fewest components explaining this fraction of the residual variance
            instead.  At most one of ``n_components`` / ``variance``; neither means 20.

        Returns
        -------
        self
        """
        if len(lsp_list) == 0 or len(lsp_list) != len(vdisp_list):
            raise ParameterError("lsp_list and vdisp_list must be non-empty and of equal length")
        if n_components is not None and variance is not None:
            raise ParameterError("give n_components or variance, not both")
        pairs = [_pairs(a, v) for a, v in zip(lsp_list, vdisp_list, strict=True)]
        dims = {(a.shape[1], v.shape[1]) for a, v in pairs}
        if len(dims) != 1:
            raise ParameterError(f"utterances differ in feature dimensions: {sorted(dims)}")
        a = np.vstack([p[0] for p in pairs])
        v = np.vstack([p[1] for p in pairs])
        n_lms = len(a)
        if lms_seconds is not None:
            _require(lms_seconds > 0, "lms_seconds", "None or > 0", lms_seconds)
            n_lms = min(len(a), int(round(lms_seconds * frame_rate)))
        x = _with_intercept(a)
        if n_lms < x.shape[1]:
            raise ParameterError(f"W_lms needs at least {x.shape[1]} frames; lms_seconds gives "
                                 f"{n_lms}")
        self.w_lms_ = np.linalg.lstsq(x[:n_lms], v[:n_lms], rcond=None)[0]
        resid = v - x @ self.w_lms_  # Eq. 1, on all training frames
        total = float(np.sum(np.var(v, axis=0)))
        self.explained_variance_lms_ = (1.0 - float(np.sum(np.var(resid, axis=0))) / total
                                        if total > 0 else 0.0)
        self.mean_ = resid.mean(axis=0)
        _, s, vt = np.linalg.svd(resid - self.mean_, full_matrices=False)
        self.explained_variance_ = s**2 / max(len(resid) - 1, 1)
        self.n_lms_frames_ = n_lms
        self.n_frames_ = len(a)
        if variance is not None:
            _require(0 < variance <= 1, "variance", "in (0, 1]", variance)
            k = self.n_components_for(variance)
        else:
            k = 20 if n_components is None else n_components
            _require(isinstance(k, int | np.integer) and 1 <= k <= len(s), "n_components",
                     f"an int in [1, {len(s)}]", k)
        self.components_ = vt[: int(k)]
        return self

    def _check_fitted(self) -> None:
        if not hasattr(self, "components_"):
            raise NotFittedError("this OpticalTransform is not fitted; call fit or load first")

    @property
    def n_components(self) -> int:
        """K, the number of principal components kept."""
        self._check_fitted()
        return len(self.components_)

    @property
    def explained_variance_lms(self) -> float:
        """Fraction of the V_disp variance explained by W_lms (all training frames)."""
        self._check_fitted()
        return self.explained_variance_lms_

    @property
    def explained_variance_ratio_(self) -> np.ndarray:
        """(min(n_frames, D),) variance fraction of V_r along each principal axis."""
        self._check_fitted()
        ev = self.explained_variance_
        return ev / ev.sum() if ev.sum() > 0 else ev

    def n_components_for(self, fraction: float) -> int:
        """Fewest principal components explaining ``fraction`` of the residual variance."""
        if not hasattr(self, "explained_variance_"):
            raise NotFittedError("this OpticalTransform is not fitted; call fit or load first")
        _require(0 < fraction <= 1, "fraction", "in (0, 1]", fraction)
        ev = self.explained_variance_
        cum = np.cumsum(ev) / ev.sum() if ev.sum() > 0 else np.ones_like(ev)
        return int(min(np.searchsorted(cum, fraction - 1e-12) + 1, len(ev)))

    # -- applying ------------------------------------------------------------------------------

    def predict_lms(self, lsp: np.ndarray) -> np.ndarray:
        """``[lsp, 1] W_lms``: (T, P) -> (T, D)."""
        self._check_fitted()
        a = np.asarray(lsp, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] + 1 != self.w_lms_.shape[0]:
            raise ParameterError(f"lsp must have shape (T, {self.w_lms_.shape[0] - 1}); got "
                                 f"{a.shape}")
        return _with_intercept(a) @ self.w_lms_

    def transform(self, lsp: np.ndarray, vdisp: np.ndarray) -> np.ndarray:
        """``V_rpc``: (T, P), (T, D) -> (T, K), the residual (Eq. 1) on the principal axes."""
        a, v = _pairs(lsp, vdisp)
        resid = v - self.predict_lms(a)
        return (resid - self.mean_) @ self.components_.T

    def inverse(self, lsp: np.ndarray, vrpc: np.ndarray) -> np.ndarray:
        """``V_disp``: (T, P), (T, K) -> (T, D) by Eq. 2 (with the residual mean added back)."""
        self._check_fitted()
        r = np.asarray(vrpc, dtype=np.float64)
        if r.ndim != 2 or r.shape[1] != self.n_components:
            raise ParameterError(f"vrpc must have shape (T, {self.n_components}); got {r.shape}")
        lms = self.predict_lms(lsp)
        if len(lms) != len(r):
            raise ParameterError(f"lsp has {len(lms)} frames, vrpc {len(r)}")
        return lms + r @ self.components_ + self.mean_

    # -- persistence ---------------------------------------------------------------------------

    def save(self, path: str | Path) -> Path:
        """Write the fitted transform (npz + JSON header, kind ``optical-transform`` v1)."""
        self._check_fitted()
        meta = {
            "labels": None if self.labels is None else list(self.labels),
            "config": None if self.config is None else self.config.to_dict(),
            "explained_variance_lms": self.explained_variance_lms_,
            "n_lms_frames": self.n_lms_frames_,
            "n_frames": self.n_frames_,
        }
        arrays = {"w_lms": self.w_lms_, "mean": self.mean_, "components": self.components_,
                  "explained_variance": self.explained_variance_}
        return save_artifact(path, kind=TRANSFORM_KIND, version=TRANSFORM_VERSION,
                             arrays=arrays, meta=meta)

    @classmethod
    def load(cls, path: str | Path) -> OpticalTransform:
        """Read a transform written by :meth:`save`.

        Raises
        ------
        ModelFormatError
            Another kind or version, inconsistent shapes, or a modified file.
        """
        from talkface.errors import ModelFormatError

        arrays, meta = load_artifact(path, kind=TRANSFORM_KIND, versions=TRANSFORM_VERSION)
        need = {"w_lms", "mean", "components", "explained_variance"}
        if set(arrays) != need:
            raise ModelFormatError(path, f"arrays {sorted(arrays)}, expected {sorted(need)}")
        d = arrays["w_lms"].shape[1]
        if arrays["mean"].shape != (d,) or arrays["components"].shape[1:] != (d,):
            raise ModelFormatError(path, "W_lms, mean and components disagree in dimension")
        cfg = meta.get("config")
        obj = cls(labels=meta.get("labels"),
                  config=None if cfg is None else OpticalConfig(**cfg))
        obj.w_lms_ = arrays["w_lms"]
        obj.mean_ = arrays["mean"]
        obj.components_ = arrays["components"]
        obj.explained_variance_ = arrays["explained_variance"]
        obj.explained_variance_lms_ = float(meta["explained_variance_lms"])
        obj.n_lms_frames_ = int(meta["n_lms_frames"])
        obj.n_frames_ = int(meta["n_frames"])
        return obj


# --------------------------------------------------------------------------------------------
# validation against the clean truth
# --------------------------------------------------------------------------------------------


def marker_errors(
    clean: np.ndarray,
    truth: np.ndarray,
    *,
    clean_neutral: np.ndarray,
    truth_neutral: np.ndarray,
) -> np.ndarray:
    """Euclidean displacement error per marker and frame, mm: ``(T, M', 3) x 2 -> (T, M')``.

    The cleaned markers live in the head frame of the recorded neutral take, the truth in the
    head frame of the true neutral face; the two frames differ by one rigid motion R0, t0.  The
    displacements are compared::

        e[t, m] = | R0 (clean[t, m] - clean_neutral[m]) - (truth[t, m] - truth_neutral[m]) |

    where R0 is the Kabsch rotation of ``clean_neutral`` onto ``truth_neutral`` (all M' markers):
    a constant offset between the frames cancels in the differences, and R0 turns the cleaned
    displacement vectors into the truth's axes.  Both neutrals must be the same rigid face
    (true when head_size_mm is None).
    """
    c = _check_markers(clean, "clean")
    tr = _check_markers(truth, "truth")
    if c.shape != tr.shape:
        raise ParameterError(f"clean {c.shape} and truth {tr.shape} differ in shape")
    cn = np.asarray(clean_neutral, dtype=np.float64)
    tn = np.asarray(truth_neutral, dtype=np.float64)
    r0, _ = kabsch(cn, tn)
    e = (c - cn) @ r0.T - (tr - tn)
    return np.linalg.norm(e, axis=-1)


def _summary(d: np.ndarray) -> dict[str, float]:
    if d.size == 0:
        return {"rms_mm": float("nan"), "p99_mm": float("nan"), "n": 0}
    return {"rms_mm": float(np.sqrt(np.mean(d**2))), "p99_mm": float(np.percentile(d, 99)),
            "n": int(d.size)}


def truth_errors(
    clean: np.ndarray,
    truth: np.ndarray,
    gap_mask: np.ndarray,
    *,
    clean_neutral: np.ndarray,
    truth_neutral: np.ndarray,
) -> dict[str, dict[str, float]]:
    """RMS and 99th percentile of :func:`marker_errors`, overall, outside and inside gaps.

    Parameters
    ----------
    clean, truth : ndarray of shape (T, M', 3)
        Cleaned markers (``CleanResult.markers``) and the truth with the same labels.
    gap_mask : ndarray of shape (T, M') bool
        True where the recorded marker was missing (``CleanResult.filled``).
    clean_neutral, truth_neutral : ndarray of shape (M', 3)

    Returns
    -------
    dict
        ``{"overall" | "outside_gaps" | "inside_gaps": {"rms_mm", "p99_mm", "n"}}``; ``n``
        counts marker-frames; an empty set gives NaN.
    """
    d = marker_errors(clean, truth, clean_neutral=clean_neutral, truth_neutral=truth_neutral)
    g = np.asarray(gap_mask, dtype=bool)
    if g.shape != d.shape:
        raise ParameterError(f"gap_mask must have shape {d.shape}; got {g.shape}")
    return {"overall": _summary(d), "outside_gaps": _summary(d[~g]),
            "inside_gaps": _summary(d[g])}

"""Step 1: gap filling (cubic spline for short interior gaps, principal component
regression from the correlated markers for long and edge gaps)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.interpolate
import scipy.signal

from talkface.errors import DataError
from talkface.features.optical._checks import _check_labels, _check_markers, _missing, _runs
from talkface.features.optical.config import OpticalConfig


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
    """Rank with the least error predicting contiguous held-out blocks (gaps are contiguous).

    The training scores z_j of the principal axes are centred and mutually orthogonal, so the
    least-squares fit of y on [z_1 .. z_k, 1] is, for every k at once, the intercept mean(y)
    and the coefficients b_j = (z_j . y) / (z_j . z_j): the rank-k prediction is a cumulative
    sum over j (the fits of one ``lstsq`` per rank, at the cost of one product).  A direction
    without variance gets b_j = 0, as ``lstsq`` gives it.
    """
    n = len(x)
    top = max(1, min(max_rank, x.shape[1], (n * (n_folds - 1)) // n_folds - 2))
    err = np.zeros(top)
    for fold in np.array_split(np.arange(n), n_folds):
        train = np.ones(n, dtype=bool)
        train[fold] = False
        x_train, y_train = x[train], y[train]
        mu = x_train.mean(axis=0)
        x_centred = x_train - mu
        vt = _principal_axes(x_centred)
        ztr, zte = x_centred @ vt[:top].T, (x[fold] - mu) @ vt[:top].T
        ybar = y_train.mean(axis=0)
        norm = np.einsum("ij,ij->j", ztr, ztr)
        tiny = (np.finfo(float).eps * max(len(ztr), top + 1)) ** 2 * max(norm.max(), len(ztr))
        coef = ztr.T @ (y_train - ybar) / np.where(norm > tiny, norm, np.inf)[:, None]
        pred = ybar + np.cumsum(zte[:, :, None] * coef[None], axis=1)  # (n_fold, top, 3)
        err += np.sum((pred - y[fold][:, None, :]) ** 2, axis=(0, 2))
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
    for never in np.flatnonzero(miss.all(axis=0)):
        raise DataError(source, f"marker {labels[never]!r} is missing in every frame")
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
    avail = np.asarray(np.isfinite(out).all(axis=2))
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
    left = np.asarray(~np.isfinite(out).all(axis=2))
    for k in np.flatnonzero(left.any(axis=0)):
        ok = ~left[:, k]
        out[left[:, k], k] = _spline(t[ok], out[ok, k], t[left[:, k]])
    report = {labels[m]: MarkerFill(int(miss[:, m].sum()), tuple(gaps[m])) for m in range(M)}
    return out, report

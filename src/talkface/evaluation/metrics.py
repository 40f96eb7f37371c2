"""Per-utterance distances between synthesised and recorded trajectories (Sec. 2.5, Table 1).

The paper names N-M, N-E, K-L and Corr but gives no formulas; the definitions here, and why they
reproduce the paper's magnitudes, are in ``docs/metrics.md``.  Every function takes the
synthesised ``pred`` and the recorded ``true`` trajectory of ONE utterance, both ``(T, D)`` with
``D = 3 M`` marker-major columns ``(x_1, y_1, z_1, x_2, ...)``.

Public API
----------
normalised_manhattan   N-M: mean |error| / recorded range, over frames and dims
normalised_euclidean   N-E: per-frame Euclidean norm of the range-normalised error, / D
kl_distance            K-L: symmetrised KL between per-dim Gaussians, mean over dims
pearson_r              Corr: per-dim Pearson r, mean over dims
rmse                   root mean square coordinate error (input units, mm)
lip_vertex_error       LVE: max over lip markers of the 3-D error, mean over frames
utterance_metrics      all of the above in one dict
METRIC_LABELS          result key -> the paper's / literature's column label
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from talkface.errors import ParameterError

#: A recorded dim whose range is at most this fraction of the largest recorded range is
#: "constant" and left out of the normalised metrics (its normaliser would be ~0).
REL_RANGE_TOL = 1e-9

#: The synthesised variance of a dim is floored at this fraction of the recorded variance in
#: K-L, so a constant prediction gives a large finite distance instead of inf.
KL_VAR_FLOOR = 1e-6

METRIC_LABELS = {
    "nm": "N-M",
    "ne": "N-E",
    "kl": "K-L",
    "r": "Corr",
    "rmse": "RMSE (mm)",
    "lve": "LVE (mm)",
}


def _check_pair(pred: object, true: object) -> tuple[np.ndarray, np.ndarray]:
    """Validate and upcast one (pred, true) pair of ``(T, D)`` trajectories."""
    p = np.asarray(pred, dtype=np.float64)
    y = np.asarray(true, dtype=np.float64)
    if y.ndim != 2 or p.shape != y.shape:
        raise ParameterError(
            f"pred and true must both be (T, D) arrays of one shape; got {p.shape} and {y.shape}"
        )
    if y.shape[0] < 2 or y.shape[1] < 1:
        raise ParameterError(f"need T >= 2 frames and D >= 1 dims; got shape {y.shape}")
    if not (np.isfinite(p).all() and np.isfinite(y).all()):
        raise ParameterError("pred and true must be finite (no NaN or inf)")
    return p, y


def _active(true: np.ndarray, rel_tol: float) -> tuple[np.ndarray, np.ndarray]:
    """``(mask, range)`` of the recorded dims that move: range > rel_tol * largest range."""
    rng = np.ptp(true, axis=0)
    top = rng.max()
    if top <= 0:
        raise ParameterError("the recorded trajectory is constant in every dimension")
    mask = rng > rel_tol * top
    return mask, rng


def normalised_manhattan(
    pred: np.ndarray, true: np.ndarray, *, rel_tol: float = REL_RANGE_TOL
) -> float:
    r"""N-M: mean absolute error in units of each recorded dim's range.

    ``(T, D), (T, D) -> float``

    .. math:: \mathrm{NM} = \frac{1}{T D'} \sum_t \sum_{d \in A} |\hat x_{td} - x_{td}| / R_d

    with ``R_d = max_t x_td - min_t x_td`` and ``A`` the ``D'`` recorded dims that move.

    Parameters
    ----------
    pred, true : ndarray of shape (T, D)
        Synthesised and recorded trajectories of one utterance.
    rel_tol : float
        Dims with ``R_d <= rel_tol * max(R)`` are left out.

    Returns
    -------
    float
        0 for identical inputs; invariant to a per-dim affine map ``a_d x + b_d`` applied to both.
    """
    p, y = _check_pair(pred, true)
    mask, rng = _active(y, rel_tol)
    return float(np.mean(np.abs(p[:, mask] - y[:, mask]) / rng[mask]))


def normalised_euclidean(
    pred: np.ndarray, true: np.ndarray, *, rel_tol: float = REL_RANGE_TOL
) -> float:
    r"""N-E: per-frame Euclidean norm of the range-normalised error, divided by ``D'``.

    ``(T, D), (T, D) -> float``

    .. math:: \mathrm{NE} = \frac{1}{T D'} \sum_t \Big(\sum_{d \in A}
              \big((\hat x_{td} - x_{td}) / R_d\big)^2\Big)^{1/2}

    N-M is the same expression with the L1 norm, so ``NM / sqrt(D') <= NE <= NM``.  Dividing
    the L2 norm by ``D'`` (not ``sqrt(D')``) is what reproduces the paper's N-E/N-M ratio of
    about 0.17 at ``D = 57`` (see docs/metrics.md); it makes N-E shrink like ``1/sqrt(D')``, so
    compare N-E only between systems scored on the same dims.

    Parameters
    ----------
    pred, true : ndarray of shape (T, D)
    rel_tol : float
        As in :func:`normalised_manhattan`.

    Returns
    -------
    float
    """
    p, y = _check_pair(pred, true)
    mask, rng = _active(y, rel_tol)
    e = (p[:, mask] - y[:, mask]) / rng[mask]
    return float(np.mean(np.sqrt(np.sum(e**2, axis=1))) / mask.sum())


def kl_distance(
    pred: np.ndarray,
    true: np.ndarray,
    *,
    var_floor: float = KL_VAR_FLOOR,
    rel_tol: float = REL_RANGE_TOL,
) -> float:
    r"""K-L: symmetrised Kullback-Leibler divergence between per-dim Gaussians, mean over dims.

    ``(T, D), (T, D) -> float``

    Each dim of the recorded (``p``) and synthesised (``q``) trajectory is summarised by the
    Gaussian of its sample mean and (ML, ``ddof=0``) variance;

    .. math:: \mathrm{KL} = \frac{1}{D'} \sum_{d \in A} \tfrac12\big[D(p_d\|q_d) + D(q_d\|p_d)\big]
              = \frac{1}{D'} \sum_{d} \Big[\tfrac14\big(\tfrac{s_p^2}{s_q^2} +
              \tfrac{s_q^2}{s_p^2}\big) - \tfrac12 + \tfrac14 (\mu_p - \mu_q)^2
              \big(\tfrac{1}{s_p^2} + \tfrac{1}{s_q^2}\big)\Big]

    in nats.  It compares distributions, not frame-by-frame values: a time-shifted copy scores
    near 0.

    Parameters
    ----------
    pred, true : ndarray of shape (T, D)
    var_floor : float > 0
        ``s_q^2`` is raised to at least ``var_floor * s_p^2`` (a constant prediction would give
        an infinite divergence).
    rel_tol : float
        As in :func:`normalised_manhattan`.

    Returns
    -------
    float
        >= 0; 0 iff every active dim has the same mean and variance in both.
    """
    if not var_floor > 0:
        raise ParameterError(f"var_floor must be > 0; got {var_floor!r}")
    p, y = _check_pair(pred, true)
    mask, _ = _active(y, rel_tol)
    vp = y[:, mask].var(axis=0)
    vq = np.maximum(p[:, mask].var(axis=0), var_floor * vp)
    dmu2 = (y[:, mask].mean(axis=0) - p[:, mask].mean(axis=0)) ** 2
    per_dim = 0.25 * (vp / vq + vq / vp) - 0.5 + 0.25 * dmu2 * (1.0 / vp + 1.0 / vq)
    return float(np.mean(per_dim))


def pearson_r(pred: np.ndarray, true: np.ndarray, *, rel_tol: float = REL_RANGE_TOL) -> float:
    r"""Corr: Pearson correlation of each recorded dim with its synthesised dim, mean over dims.

    ``(T, D), (T, D) -> float``

    .. math:: r = \frac{1}{D'} \sum_{d \in A} \frac{\sum_t (\hat x_{td} - \bar{\hat x}_d)
              (x_{td} - \bar x_d)}{\sqrt{\sum_t (\hat x_{td} - \bar{\hat x}_d)^2
              \sum_t (x_{td} - \bar x_d)^2}}

    Dims that do not move in the recording are left out (r undefined).  A synthesised dim that
    is constant where the recording moves (range ``<= rel_tol * R_d``) counts as ``r_d = 0``:
    it predicts none of the motion, and dropping it would reward a system for freezing dims.

    Parameters
    ----------
    pred, true : ndarray of shape (T, D)
    rel_tol : float
        As in :func:`normalised_manhattan`.

    Returns
    -------
    float
        In [-1, 1]; 1 for identical inputs; invariant to a per-dim map ``a_d x + b_d`` (with
        ``a_d > 0``) applied to either input.
    """
    p, y = _check_pair(pred, true)
    mask, rng = _active(y, rel_tol)
    pc = p[:, mask] - p[:, mask].mean(axis=0)
    yc = y[:, mask] - y[:, mask].mean(axis=0)
    moving = np.ptp(p[:, mask], axis=0) > rel_tol * rng[mask]
    num = np.sum(pc * yc, axis=0)
    den = np.sqrt(np.sum(pc**2, axis=0) * np.sum(yc**2, axis=0))
    r = np.zeros(mask.sum())
    r[moving] = num[moving] / den[moving]
    return float(np.mean(np.clip(r, -1.0, 1.0)))


def rmse(pred: np.ndarray, true: np.ndarray) -> float:
    r"""Root mean square error over all frames and coordinates, in the input units (mm).

    ``(T, D), (T, D) -> float``

    .. math:: \mathrm{RMSE} = \Big(\frac{1}{T D}\sum_{t,d} (\hat x_{td} - x_{td})^2\Big)^{1/2}

    The per-coordinate convention of acoustic-to-articulatory inversion; the RMS 3-D marker
    error is ``sqrt(3)`` times this.
    """
    p, y = _check_pair(pred, true)
    return float(np.sqrt(np.mean((p - y) ** 2)))


def lip_vertex_error(
    pred: np.ndarray, true: np.ndarray, lip_idx: Sequence[int] | np.ndarray
) -> float:
    r"""LVE: per frame the largest 3-D error over the lip markers, averaged over frames.

    ``(T, M, 3), (T, M, 3) -> float``

    .. math:: \mathrm{LVE} = \frac1T \sum_t \max_{m \in \mathcal L} \|\hat p_{tm} - p_{tm}\|_2

    The lip-vertex error of recent neural talking-face work (e.g. FaceFormer), with markers in
    place of mesh vertices; in the input units (mm).

    Parameters
    ----------
    pred, true : ndarray of shape (T, M, 3)
        Marker positions or displacements (the error is the same either way).
    lip_idx : sequence of int
        Indices (into ``M``) of the lip markers; at least one, all distinct.
    """
    p = np.asarray(pred, dtype=np.float64)
    y = np.asarray(true, dtype=np.float64)
    if y.ndim != 3 or y.shape[2] != 3 or p.shape != y.shape:
        raise ParameterError(
            f"pred and true must both be (T, M, 3) of one shape; got {p.shape} and {y.shape}"
        )
    idx = np.asarray(lip_idx)
    if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
        raise ParameterError(f"lip_idx must be a non-empty sequence of ints; got {lip_idx!r}")
    if idx.min() < -y.shape[1] or idx.max() >= y.shape[1] or np.unique(idx).size != idx.size:
        raise ParameterError(f"lip_idx must be distinct indices into {y.shape[1]} markers")
    if y.shape[0] < 1 or not (np.isfinite(p).all() and np.isfinite(y).all()):
        raise ParameterError("need at least one frame of finite values")
    err = np.linalg.norm(p[:, idx] - y[:, idx], axis=2)  # (T, L)
    return float(np.mean(err.max(axis=1)))


def utterance_metrics(
    pred: np.ndarray, true: np.ndarray, *, lip_idx: Sequence[int] | None = None
) -> dict[str, float]:
    """All metrics of one utterance.

    ``(T, D), (T, D) -> dict``

    Parameters
    ----------
    pred, true : ndarray of shape (T, D)
        Synthesised and recorded displacement trajectories, ``D = 3 M`` marker-major.
    lip_idx : sequence of int, optional
        Lip marker indices (into ``M``); when given, ``"lve"`` is included.

    Returns
    -------
    dict
        ``{"nm", "ne", "kl", "r", "rmse"[, "lve"]}`` -> float (labels in :data:`METRIC_LABELS`).

    Examples
    --------
    >>> import numpy as np
    >>> x = np.array([[0., 0, 0], [1, 2, 1], [2, 1, 3]])
    >>> m = utterance_metrics(x, x, lip_idx=[0])
    >>> m["nm"], m["r"], m["lve"]
    (0.0, 1.0, 0.0)
    """
    p, y = _check_pair(pred, true)
    out = {
        "nm": normalised_manhattan(p, y),
        "ne": normalised_euclidean(p, y),
        "kl": kl_distance(p, y),
        "r": pearson_r(p, y),
        "rmse": rmse(p, y),
    }
    if lip_idx is not None:
        if y.shape[1] % 3:
            raise ParameterError(f"D must be 3 * markers to compute LVE; got D = {y.shape[1]}")
        shape = (y.shape[0], y.shape[1] // 3, 3)
        out["lve"] = lip_vertex_error(p.reshape(shape), y.reshape(shape), lip_idx)
    return out

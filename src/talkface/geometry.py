"""Rigid and similarity fits of corresponding 3-D point sets (base layer: used by the marker
cleaning, the face rig and the jaw).

One least-squares solver, batched over any leading axes, serves every fit:

    min_{s, R, t}  sum_k w_k |s R p_k + t - q_k|^2,   R a proper rotation (det R = +1)

Centre both sets on their weighted centroids, take the SVD of the weighted cross-covariance
``H = sum_k w_k (p_k - p̄)(q_k - q̄)^T = U S V^T``; then ``R = V D U^T`` with
``D = diag(1, 1, sign det(V U^T))`` (Kabsch 1976; the sign keeps a reflection out), and for a
similarity ``s = trace(S D) / sum_k w_k |p_k - p̄|^2`` (Umeyama 1991), ``t = q̄ - s R p̄``.

Public API
----------
kabsch            rigid fit (rotation + translation), weighted, batched: R (..., 3, 3), t (..., 3)
fit_similarity    similarity fit (scale, rotation, translation) of two (N, 3) sets
nearest_rotation  (..., 3, 3) -> the nearest proper rotation (SVD), e.g. after filtering
apply_rigid       R (T, 3, 3), t (T, 3) applied to points (T, M, 3)
"""

from __future__ import annotations

import numpy as np

from talkface.errors import ParameterError

__all__ = ["apply_rigid", "fit_similarity", "kabsch", "nearest_rotation"]


def _procrustes(
    source: np.ndarray, target: np.ndarray, weights: np.ndarray | None, with_scale: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The solver of the module docstring: (..., K, 3) x 2 [, (..., K)] -> s (...), R, t."""
    p = np.asarray(source, dtype=np.float64)
    q = np.asarray(target, dtype=np.float64)
    p, q = np.broadcast_arrays(p, q)
    w = np.ones(p.shape[:-1]) if weights is None else np.broadcast_to(
        np.asarray(weights, dtype=np.float64), p.shape[:-1])
    wn = w / np.sum(w, axis=-1, keepdims=True)
    pc = np.einsum("...k,...ki->...i", wn, p)
    qc = np.einsum("...k,...ki->...i", wn, q)
    h = np.einsum("...k,...ki,...kj->...ij", wn, p - pc[..., None, :], q - qc[..., None, :])
    u, sv, vt = np.linalg.svd(h)
    v = np.swapaxes(vt, -1, -2)
    ut = np.swapaxes(u, -1, -2)
    d = np.sign(np.linalg.det(v @ ut))
    d = np.where(d == 0, 1.0, d)
    v = v.copy()
    v[..., :, 2] *= d[..., None]
    r = v @ ut
    if with_scale:
        spread = np.einsum("...k,...ki,...ki->...", wn, p - pc[..., None, :], p - pc[..., None, :])
        s = (sv[..., 0] + sv[..., 1] + d * sv[..., 2]) / spread
    else:
        s = np.ones(d.shape)
    t = qc - s[..., None] * np.einsum("...ij,...j->...i", r, pc)
    return s, r, t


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
    target : ndarray of shape (..., K, 3)
        Where they should go (broadcast against ``source``), e.g. the neutral references (K, 3).
    weights : ndarray of shape (..., K), optional
        Non-negative point weights; default all 1.  At least 3 non-collinear points need a
        positive weight for the rotation to be unique.

    Returns
    -------
    R : ndarray of shape (..., 3, 3)
    t : ndarray of shape (..., 3)
        ``target ≈ source @ R.swapaxes(-1, -2) + t[..., None, :]``.
    """
    _, r, t = _procrustes(source, target, weights, with_scale=False)
    return r, t


def fit_similarity(
    src: np.ndarray, dst: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991), a proper rotation.

    Parameters
    ----------
    src, dst : ndarray of shape (N, 3)
        Corresponding points, N >= 3 and not collinear.

    Returns
    -------
    scale : float
    rotation : ndarray of shape (3, 3)
    translation : ndarray of shape (3,)
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ParameterError(f"src, dst: expected two (N>=3, 3) arrays, got {src.shape}, "
                             f"{dst.shape}")
    s, r, t = _procrustes(src, dst, None, with_scale=True)
    return float(s), r, t


def nearest_rotation(m: np.ndarray) -> np.ndarray:
    """The proper rotation nearest (Frobenius) to each matrix: ``(..., 3, 3) -> (..., 3, 3)``.

    ``U diag(1, 1, sign det(U V^T)) V^T`` from the SVD ``m = U S V^T`` (the polar factor, with
    a reflection turned into the nearest rotation).
    """
    u, _, vt = np.linalg.svd(np.asarray(m, dtype=np.float64))
    d = np.sign(np.linalg.det(u @ vt))
    u[..., :, 2] *= d[..., None]
    return u @ vt


def apply_rigid(r: np.ndarray, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """R (T, 3, 3), t (T, 3) applied to x (T, M, 3): ``R_t x_tm + t_t``."""
    return np.einsum("tij,tmj->tmi", r, x) + t[:, None, :]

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

import numba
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
    if with_scale:
        u, sv, vt = np.linalg.svd(h)
        v = np.swapaxes(vt, -1, -2)
        ut = np.swapaxes(u, -1, -2)
        d = np.sign(np.linalg.det(v @ ut))
        d = np.where(d == 0, 1.0, d)
        v = v.copy()
        v[..., :, 2] *= d[..., None]
        r = v @ ut
        spread = np.einsum("...k,...ki,...ki->...", wn, p - pc[..., None, :], p - pc[..., None, :])
        s = (sv[..., 0] + sv[..., 1] + d * sv[..., 2]) / spread
    else:
        # R = V D U^T of H = U S V^T is the rotation factor of H^T (no singular values needed)
        r = _rotation_factor(np.swapaxes(h, -1, -2))
        s = np.ones(r.shape[:-2])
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
    a reflection turned into the nearest rotation).  Computed by :func:`_rotation_factor`.
    """
    return _rotation_factor(np.asarray(m, dtype=np.float64))


def _rotation_factor(a: np.ndarray) -> np.ndarray:
    """``U diag(1, 1, sign det(U V^T)) V^T`` of every ``a = U S V^T``: (..., 3, 3) -> (..., 3, 3).

    Where det a > 0 this is the orthogonal polar factor of a, which Newton's iteration
    ``X <- (g X + X^-T / g) / 2`` (Higham 1986; g = sqrt(|X^-1|_F / |X|_F) while far from
    convergence) reaches quadratically, per matrix in compiled scalar code with closed-form
    3 x 3 inverses: about 20 times cheaper than one LAPACK SVD per matrix, and equal to the
    SVD's factor to rounding times the condition number 1 / (s_2 + s_3) of the polar factor.
    Matrices with det a <= 0 relative to their size (a reflection to turn, or a rank-deficient
    a, e.g. a Kabsch fit of 3 points) and any the iteration did not settle take the SVD.
    """
    flat = np.ascontiguousarray(a, dtype=np.float64).reshape(-1, 3, 3)
    out, ok = _polar_newton(flat)
    if not ok.all():
        bad = ~ok
        u, _, vt = np.linalg.svd(flat[bad])
        d = np.sign(np.linalg.det(u @ vt))
        d = np.where(d == 0, 1.0, d)
        u[..., :, 2] *= d[..., None]
        out[bad] = u @ vt
    return out.reshape(np.shape(a))


@numba.njit(cache=True, nogil=True)
def _polar_newton(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover
    n = a.shape[0]
    out = np.empty_like(a)
    ok = np.zeros(n, dtype=np.bool_)
    x = np.empty((3, 3))
    c = np.empty((3, 3))
    eps = np.finfo(np.float64).eps
    for k in range(n):
        size = 0.0
        for i in range(3):
            for j in range(3):
                x[i, j] = a[k, i, j]
                size = max(size, abs(a[k, i, j]))
        if not size > 0.0 or not np.isfinite(size):
            continue
        scaled = True
        for _ in range(40):
            # cofactor matrix: X^-T = C / det X (rows of C: r1 x r2, r2 x r0, r0 x r1)
            for i in range(3):
                i1, i2 = (i + 1) % 3, (i + 2) % 3
                c[i, 0] = x[i1, 1] * x[i2, 2] - x[i1, 2] * x[i2, 1]
                c[i, 1] = x[i1, 2] * x[i2, 0] - x[i1, 0] * x[i2, 2]
                c[i, 2] = x[i1, 0] * x[i2, 1] - x[i1, 1] * x[i2, 0]
            det = x[0, 0] * c[0, 0] + x[0, 1] * c[0, 1] + x[0, 2] * c[0, 2]
            nx = 0.0
            nc = 0.0
            for i in range(3):
                for j in range(3):
                    nx += x[i, j] * x[i, j]
                    nc += c[i, j] * c[i, j]
            nx = np.sqrt(nx)
            # det <= 0 (relative to the size): a reflection or (nearly) rank deficient
            if not det > 1e-10 * nx * nx * nx:
                break
            g = np.sqrt(np.sqrt(nc) / abs(det) / nx) if scaled else 1.0
            change = 0.0
            for i in range(3):
                for j in range(3):
                    new = 0.5 * (g * x[i, j] + c[i, j] / (g * det))
                    change = max(change, abs(new - x[i, j]))
                    x[i, j] = new
            if change < 1e-2:
                scaled = False
            if change <= 4.0 * eps:
                ok[k] = True
                break
        if ok[k]:
            for i in range(3):
                for j in range(3):
                    out[k, i, j] = x[i, j]
    return out, ok


def apply_rigid(r: np.ndarray, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """R (T, 3, 3), t (T, 3) applied to x (T, M, 3): ``R_t x_tm + t_t``."""
    return np.einsum("tij,tmj->tmi", r, x) + t[:, None, :]

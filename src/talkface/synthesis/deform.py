"""RBF deformation of a face mesh by M key points (Sec. 2.4, Eq. 3-5).

(V, 3) neutral mesh, (M, 3) neutral key points, (T, M, 3) key points -> (T, V, 3) mesh.

Eq. 3   p_j^k(t) = p_j^k(0) + sum_m w_m^k(t) exp(-(p_j^k(0) - v_m^k(0))^2 / (2 sigma_m^2(t)))
Eq. 4   sum_m phi_lm^k(t) w_m^k(t) = v_l^k(t) - v_l^k(0),  l = 1..M, for each dimension k
        phi_lm^k(t) = exp(-(v_l^k(0) - v_m^k(0))^2 / (2 sigma_m^2(t)))
Eq. 5   exp(-min_{l != m} ||v_l(t) - v_m(t)||^2 / (2 sigma_m^2(t))) = tau
        => sigma_m^2(t) = -min_{l != m} ||v_l(t) - v_m(t)||^2 / (2 ln tau)

``kernel="paper"`` (default) is Eq. 3 as printed: the Gaussian of dimension k sees only the
k-th coordinate difference, so the displacement along k is a 1-D function of the neutral k-th
coordinate. Key points that share a neutral coordinate (every midline marker has x = 0; the
left/right pairs share y and z) give identical rows in Eq. 4, which then has no exact solution
unless their displacements agree; ``regularization`` > 0 turns Eq. 4 into a damped least-squares
problem that fits their mean. ``kernel="euclidean"`` is the usual RBF reading: the Gaussian of
the full 3-D distance, one M x M system with three right-hand sides, local deformation, exact
interpolation with distinct key points. ``kernel="geodesic"`` is the Euclidean reading with the
distance measured along the mesh's surface (:mod:`talkface.synthesis.geodesic`): the upper and
lower lips touch in space but are far apart on the surface, so each follows its own markers
and the mouth opens; Eq. 5 then uses the surface distance between key points, stretched by
the ratio of their current to their neutral 3-D distance (which is Eq. 5 exactly where the
surface is flat).

Public API
----------
DEFAULT_TAU             the threshold tau of Eq. 5 (0.5, see :func:`rbf_sigma_squared`)
DEFAULT_REGULARIZATION  the damping of Eq. 4 per kernel (paper 1e-2, euclidean 0)
rbf_sigma_squared       Eq. 5: (T, M, 3) -> (T, M)
rbf_weights             Eq. 4: the weights w_m^k(t), (T, 3, M)
deform                  Eq. 3 for every vertex and frame: (T, V, 3)
"""

from __future__ import annotations

import logging
from typing import Literal

import numpy as np

from talkface.errors import ParameterError
from talkface.synthesis.geodesic import SurfaceDistances

log = logging.getLogger(__name__)

#: Eq. 5's threshold: the Gaussian of key point m has fallen to tau at its nearest neighbour.
#: 0.5 puts sigma_m at 0.85 times the nearest-neighbour distance: wide enough that the
#: displacement field between markers is smooth (no dimples at the markers), narrow enough that
#: the Euclidean system stays well conditioned (off-diagonals <= 0.5 at the nearest neighbour)
#: and a marker's influence has decayed to < 1e-3 three neighbour distances away.
DEFAULT_TAU = 0.5
#: Damping of Eq. 4 per kernel (see :func:`rbf_weights`); 0 solves it exactly. The paper's
#: per-dimension system is singular for any left/right-symmetric marker set and nearly so for
#: markers at similar heights or depths; on the built-in corpus 1e-4 still lets weights of
#: opposite sign blow vertices 150 mm out, 1e-2 keeps every vertex within the key points' own
#: range of motion. The Euclidean system is well conditioned for distinct key points.
DEFAULT_REGULARIZATION = {"paper": 1e-2, "euclidean": 0.0, "geodesic": 0.0}
#: With the default regularisation, frames whose exact system is ill-conditioned are solved
#: damped with this lambda instead (a notice is logged): a user cannot act on the condition
#: number of Eq. 4, so the face is never refused for it.
AUTO_REGULARIZATION = 1e-2
#: A solved system whose relative residual exceeds this is reported as ill-conditioned.
RESIDUAL_TOLERANCE = 1e-8
#: The radial kernels' (Euclidean, geodesic) exact systems must be better conditioned than
#: this: the key points' motion can be amplified by up to the condition number between them
#: (the built-in face: about 12 Euclidean, at most 75 geodesic over the corpus; a pleated
#: surface with cond 3e4 moved vertices 512 mm for a 0.2 mm shift of the key points).
CONDITION_LIMIT = 1e4
#: Frames per block in :func:`deform`: keeps the (block, V, M) kernel array in the L2 cache.
BLOCK_FRAMES = 2

Kernel = Literal["paper", "euclidean", "geodesic"]


def _check_keys(keys_neutral: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    keys_neutral = np.asarray(keys_neutral, dtype=np.float64)
    keys = np.asarray(keys, dtype=np.float64)
    if keys_neutral.ndim != 2 or keys_neutral.shape[1] != 3 or len(keys_neutral) < 2:
        raise ParameterError(
            f"keys_neutral: expected shape (M>=2, 3), got {keys_neutral.shape}")
    if keys.ndim != 3 or keys.shape[1:] != keys_neutral.shape:
        raise ParameterError(
            f"keys: expected shape (T, {len(keys_neutral)}, 3), got {keys.shape}")
    if not (np.isfinite(keys).all() and np.isfinite(keys_neutral).all()):
        raise ParameterError("keys: key points must be finite (fill marker gaps first)")
    return keys_neutral, keys


def _check_tau(tau: float) -> float:
    if not 0.0 < tau < 1.0:
        raise ParameterError(f"tau: expected a threshold in (0, 1), got {tau}")
    return float(tau)


def rbf_sigma_squared(keys: np.ndarray, tau: float = DEFAULT_TAU, *,
                      surface: np.ndarray | None = None,
                      keys_neutral: np.ndarray | None = None) -> np.ndarray:
    """Eq. 5: sigma_m^2(t) from the nearest other key point at time t.

    (T, M, 3) -> (T, M).

    Parameters
    ----------
    keys : ndarray of shape (T, M, 3)
        Key points v_m(t).
    tau : float in (0, 1)
        The kernel value at the nearest neighbour.
    surface : ndarray of shape (M, M), optional
        Surface distances g_lm between the neutral key points (the geodesic kernel). The
        distance in Eq. 5 is then g_lm ||v_l(t) - v_m(t)|| / ||v_l(0) - v_m(0)||, or g_lm
        itself for two points that touch in space (at rest or at time t).
    keys_neutral : ndarray of shape (M, 3), optional
        v_m(0); required with ``surface``.

    Returns
    -------
    ndarray of shape (T, M)
        sigma_m^2(t) = -min_{l != m} ||v_l(t) - v_m(t)||^2 / (2 ln tau).

    Raises
    ------
    ParameterError
        Two key points coincide in some frame (sigma would be 0).
    """
    tau = _check_tau(tau)
    keys = np.asarray(keys, dtype=np.float64)
    d2 = _pairwise_squared(keys)  # (T, M, M)
    m = keys.shape[1]
    if surface is not None:
        if keys_neutral is None:
            raise ParameterError("rbf_sigma_squared: surface distances need keys_neutral")
        k0 = np.asarray(keys_neutral, dtype=np.float64)
        e0 = ((k0[:, None, :] - k0[None, :, :]) ** 2).sum(-1)
        g2 = np.asarray(surface, dtype=np.float64) ** 2
        # the surface distance stretched as the chord stretches; points that touch in space,
        # at rest or now (the two lips), keep their plain surface distance
        ratio = np.where((e0[None] > 0) & (d2 > 0), d2 / np.where(e0 > 0, e0, 1.0)[None], 1.0)
        d2 = g2[None] * ratio
    d2[:, np.arange(m), np.arange(m)] = np.inf
    nearest = d2.min(axis=2)
    scale = np.sqrt(np.maximum(np.abs(keys).max(), 1.0))
    if (bad := np.argwhere(nearest <= (1e-9 * scale) ** 2)).size:
        t, i = bad[0]
        j = int(np.argmin(d2[t, i]))
        raise ParameterError(
            f"keys: key points {i} and {j} coincide in frame {t}; Eq. 5 needs distinct points")
    return nearest / (-2.0 * np.log(tau))


def _pairwise_squared(x: np.ndarray) -> np.ndarray:
    """(T, M, 3) -> (T, M, M) squared distances, coordinate by coordinate (no (T, M, M, 3)
    temporary; the same sum, in the same order, as ``((a - b) ** 2).sum(-1)``)."""
    d2 = np.zeros(x.shape[:2] + (x.shape[1],))
    for k in range(x.shape[-1]):
        dk = x[:, :, None, k] - x[:, None, :, k]
        dk *= dk
        d2 += dk
    return d2


def _solve_damped(phi: np.ndarray, rhs: np.ndarray, regularization: float) -> np.ndarray:
    pt = np.swapaxes(phi, -1, -2)
    a = pt @ phi
    a += regularization * np.eye(phi.shape[-1])
    return np.linalg.solve(a, pt @ rhs)


def _solve_auto(phi: np.ndarray, rhs: np.ndarray, kernel: str) -> np.ndarray:
    """The exact solve where it is well conditioned, damped where not (with a notice)."""
    lead = phi.shape[:-2]
    flat_phi = phi.reshape(-1, *phi.shape[-2:])
    flat_rhs = rhs.reshape(-1, *rhs.shape[-2:])
    cond = np.linalg.cond(flat_phi) if kernel != "paper" else np.zeros(len(flat_phi))
    bad = ~(cond <= CONDITION_LIMIT)
    w = np.empty(flat_rhs.shape[:-2] + (flat_phi.shape[-1], flat_rhs.shape[-1]))
    good = np.flatnonzero(~bad)
    if good.size:
        with np.errstate(all="ignore"):
            try:
                w[good] = np.linalg.solve(flat_phi[good], flat_rhs[good])
            except np.linalg.LinAlgError:
                bad[:] = True
        if not bad.all():
            resid = np.abs(flat_phi[good] @ w[good] - flat_rhs[good]).max(axis=(-2, -1))
            scale = np.abs(flat_rhs[good]).max(axis=(-2, -1)) + 1e-12
            bad[good[~(resid <= RESIDUAL_TOLERANCE * scale + 1e-12)]] = True
    if bad.any():
        idx = np.flatnonzero(bad)
        w[idx] = _solve_damped(flat_phi[idx], flat_rhs[idx], AUTO_REGULARIZATION)
        log.warning("the face deformation (Eq. 4) was ill-conditioned in %d of %d frames; "
                    "solved them regularised (lambda = %g)", idx.size, len(bad),
                    AUTO_REGULARIZATION)
    return w.reshape(*lead, *w.shape[-2:])


def _solve(phi: np.ndarray, rhs: np.ndarray, regularization: float,
           kernel: str = "paper", auto: bool = False) -> np.ndarray:
    """Batched solve of phi @ w = rhs, (..., M, M) and (..., M, R) -> (..., M, R).

    ``auto``: an exact solve (regularization 0) that falls back to ``AUTO_REGULARIZATION``
    in the frames where it is ill-conditioned instead of raising.
    """
    if regularization == 0 and auto:
        return _solve_auto(phi, rhs, kernel)
    if regularization > 0:
        # damped least squares: min ||phi w - rhs||^2 + lambda ||w||^2
        pt = np.swapaxes(phi, -1, -2)
        a = pt @ phi
        a += regularization * np.eye(phi.shape[-1])
        return np.linalg.solve(a, pt @ rhs)
    if kernel != "paper":
        # a backward-stable solve has a small residual even when the weights are wild: the
        # condition number is what says whether the key points' motion is amplified
        cond = np.linalg.cond(phi)
        if (bad := np.flatnonzero(~(cond <= CONDITION_LIMIT))).size:
            t = int(bad[0])
            why = ("the Gaussian matrix of surface distances is not positive definite in "
                   "general" if kernel == "geodesic" else "key points lie too close for tau")
            raise ParameterError(
                f"keys: the RBF system of Eq. 4 is ill-conditioned in frame {t} (condition "
                f"number {cond.reshape(-1)[t]:.3g}; {why}); lower tau for narrower kernels, "
                "or pass regularization > 0, e.g. 1e-2")
    try:
        w = np.linalg.solve(phi, rhs)
    except np.linalg.LinAlgError:
        w = None
    resid = None if w is None else np.abs(phi @ w - rhs).max(axis=(-2, -1))
    scale = np.abs(rhs).max(axis=(-2, -1)) + 1e-12
    if w is None or not np.all(resid <= RESIDUAL_TOLERANCE * scale + 1e-12):
        raise ParameterError(
            "keys: the RBF system of Eq. 4 is singular or ill-conditioned (key points share a "
            "coordinate, or lie too close for tau); pass regularization > 0, e.g. "
            "1e-2, or kernel='euclidean'")
    return w


def rbf_weights(
    keys_neutral: np.ndarray,
    keys: np.ndarray,
    *,
    tau: float = DEFAULT_TAU,
    kernel: Kernel = "paper",
    regularization: float | None = None,
    distances: SurfaceDistances | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 4: the key-point weights, per dimension and frame.

    Parameters
    ----------
    keys_neutral : ndarray of shape (M, 3)
        v_m(0).
    keys : ndarray of shape (T, M, 3)
        v_m(t).
    tau : float
        Eq. 5's threshold.
    kernel : {"paper", "euclidean", "geodesic"}
        Per-dimension Gaussians (Eq. 3 as printed), Gaussians of the 3-D distance, or of the
        distance along the mesh's surface.
    regularization : float >= 0, optional
        Defaults to ``DEFAULT_REGULARIZATION[kernel]``; with the default, frames whose exact
        system is ill-conditioned are solved with ``AUTO_REGULARIZATION`` (logged). An
        explicit 0 solves Eq. 4 exactly and raises on a singular system; lambda > 0 solves
        ``(Phi^T Phi + lambda I) w = Phi^T d`` (Phi has a unit diagonal, so lambda is relative):
        a key point's displacement is then matched to within about lambda times the weights,
        and key points whose rows coincide share the mean of their displacements.
    distances : SurfaceDistances, optional
        Required for ``kernel="geodesic"``: from
        :func:`talkface.synthesis.geodesic.surface_distances` for these key points.

    Returns
    -------
    weights : ndarray of shape (T, 3, M)
        w_m^k(t).
    inv_two_sigma2 : ndarray of shape (T, M)
        1 / (2 sigma_m^2(t)), the kernels' precision used by Eq. 3.
    """
    keys_neutral, keys = _check_keys(keys_neutral, keys)
    if kernel not in DEFAULT_REGULARIZATION:
        raise ParameterError(f"kernel: expected 'paper', 'euclidean' or 'geodesic', got "
                             f"{kernel!r}")
    surface = _surface(kernel, distances, len(keys_neutral))
    auto = regularization is None
    if regularization is None:
        regularization = DEFAULT_REGULARIZATION[kernel]
    if regularization < 0:
        raise ParameterError(f"regularization: expected >= 0, got {regularization}")
    s = 0.5 / rbf_sigma_squared(keys, tau, surface=surface, keys_neutral=keys_neutral)  # (T, M)
    rhs = keys - keys_neutral  # (T, M, 3)
    diff = keys_neutral[:, None, :] - keys_neutral[None, :, :]  # (M, M, 3), l - m
    if kernel == "paper":
        d2 = np.moveaxis(diff**2, -1, 0)  # (3, M, M)
        # column m of Phi^k carries sigma_m(t)
        phi = np.exp(-d2[None] * s[:, None, None, :])  # (T, 3, M, M)
        w = _solve(phi, np.swapaxes(rhs, 1, 2)[..., None], regularization, kernel,
                   auto)[..., 0]
    else:
        d2 = (diff**2).sum(-1) if surface is None else surface**2  # (M, M)
        phi = np.exp(-d2[None] * s[:, None, :])  # (T, M, M)
        w = np.swapaxes(_solve(phi, rhs, regularization, kernel, auto), 1, 2)
    return w, s


def _surface(kernel: str, distances: SurfaceDistances | None, m: int) -> np.ndarray | None:
    """The key points' surface distances (M, M) for the geodesic kernel, else None."""
    if kernel != "geodesic":
        return None
    if distances is None:
        raise ParameterError("kernel='geodesic' needs distances=surface_distances(...)")
    if distances.key_key.shape != (m, m):
        raise ParameterError(f"distances: computed for {len(distances.key_key)} key points, "
                             f"got {m}")
    if not np.isfinite(distances.key_key).all():
        raise ParameterError("distances: some key points are not connected on the mesh's "
                             "surface")
    return distances.key_key


def deform(
    vertices: np.ndarray,
    keys_neutral: np.ndarray,
    keys: np.ndarray,
    *,
    tau: float = DEFAULT_TAU,
    kernel: Kernel = "paper",
    regularization: float | None = None,
    distances: SurfaceDistances | None = None,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Deform a neutral mesh so that it follows the key points (Eq. 3-5).

    (V, 3), (M, 3), (T, M, 3) -> (T, V, 3).

    Parameters
    ----------
    vertices : ndarray of shape (V, 3)
        Neutral mesh p_j(0), mm.
    keys_neutral : ndarray of shape (M, 3)
        Neutral key points v_m(0) in the mesh frame (any M >= 2; typically the markers'
        correspondence points on the mesh, see
        :func:`talkface.synthesis.mesh.markers_to_keypoints`).
    keys : ndarray of shape (T, M, 3)
        Key points v_m(t).
    tau, kernel, regularization, distances
        See :func:`rbf_weights`; with the geodesic kernel, ``distances.vertex_key`` must
        have a row per vertex (``inf`` rows, e.g. parts not joined to the skin, stay put).
    out : ndarray of shape (T, V, 3), float64, optional
        Where to write the result (may be a view, e.g. the skin rows of a whole-face array),
        saving the copy.

    Returns
    -------
    ndarray of shape (T, V, 3), float64
        p_j(t). float32 input is accepted and upcast.

    Notes
    -----
    A rigid translation of every key point by c does not translate the mesh by c: Eq. 3 is a
    sum of Gaussians centred at the key points, so the displacement equals c at the key
    points and decays to 0 far from them (the paper's RBF has no polynomial term).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ParameterError(f"vertices: expected shape (V, 3), got {vertices.shape}")
    w, s = rbf_weights(keys_neutral, keys, tau=tau, kernel=kernel,
                       regularization=regularization, distances=distances)
    keys_neutral = np.asarray(keys_neutral, dtype=np.float64)
    shape = (len(w),) + vertices.shape
    if out is None:
        out = np.empty(shape)
    elif out.shape != shape or out.dtype != np.float64:
        raise ParameterError(f"out: expected a float64 array of shape {shape}, got "
                             f"{out.dtype} {out.shape}")
    if kernel == "paper":
        _apply_paper(vertices, keys_neutral, w, s, out)
        return out
    if kernel == "euclidean":
        e = -((vertices[:, None, :] - keys_neutral[None, :, :]) ** 2).sum(-1)  # (V, M)
    else:
        if distances.vertex_key.shape != (len(vertices), len(keys_neutral)):
            raise ParameterError(f"distances: expected vertex_key of shape "
                                 f"{(len(vertices), len(keys_neutral))}, got "
                                 f"{distances.vertex_key.shape}")
        e = -(distances.vertex_key**2)
    _apply_radial(vertices, e, w, s, out)
    return out


def _apply_paper(p0: np.ndarray, c: np.ndarray, w: np.ndarray, s: np.ndarray,
                 out: np.ndarray) -> None:
    """Eq. 3 with per-dimension Gaussians into ``out`` (T, V, 3).

    The displacement along k depends on p_j^k(0) only, so it is evaluated once per distinct
    coordinate value (the mirror-symmetric mesh shares y and z between its halves: about a
    third fewer exponentials) and scattered back.
    """
    uniq, inv, sq = [], [], []
    for k in range(3):
        u, i = np.unique(p0[:, k], return_inverse=True)
        uniq.append(u)
        inv.append(i)
        sq.append((u[:, None] - c[None, :, k]) ** 2)
    e = -np.concatenate(sq)  # (U, M), all three dimensions stacked
    bounds = np.cumsum([0] + [len(u) for u in uniq])
    for start in range(0, len(w), BLOCK_FRAMES):
        stop = min(start + BLOCK_FRAMES, len(w))
        g = e[None] * s[start:stop, None, :]  # (b, U, M)
        np.exp(g, out=g)
        for k in range(3):
            gk = g[:, bounds[k]:bounds[k + 1], :]
            disp = gk @ w[start:stop, k, :, None]  # (b, U_k, 1)
            out[start:stop, :, k] = disp[:, inv[k], 0] + p0[:, k]


def _apply_radial(p0: np.ndarray, e: np.ndarray, w: np.ndarray, s: np.ndarray,
                  out: np.ndarray) -> None:
    """Eq. 3 with Gaussians of a distance into ``out`` (T, V, 3); ``e`` is -d^2, (V, M).

    Per block of frames: the (b, V, M) kernel values exp(-d_jm^2 / (2 sigma_m^2(t))), then one
    (V, M) x (M, 3) product per frame.  The kernel buffer is allocated once and reused (a
    fresh megabyte per block cost more in page faults than the exponentials), and the product
    is written straight into ``out``.
    """
    wt = np.ascontiguousarray(np.swapaxes(w, 1, 2))  # (T, M, 3)
    g = np.empty((min(BLOCK_FRAMES, len(w)),) + e.shape)
    for start in range(0, len(w), BLOCK_FRAMES):
        stop = min(start + BLOCK_FRAMES, len(w))
        gb = g[: stop - start]
        np.multiply(e[None], s[start:stop, None, :], out=gb)
        np.exp(gb, out=gb)
        block = out[start:stop]
        np.matmul(gb, wt[start:stop], out=block)
        block += p0

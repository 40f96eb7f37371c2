r"""The ARKit-52 blendshape face and the solver from marker displacements to its weights.

The built-in face carries Apple ARKit's 52 blendshapes (``data/face/blendshapes.npz``, made by
``tools/face_mesh/blendshapes.py`` from the CC0 "Face Units" targets in the ``anny`` wheel, on
the same MakeHuman base mesh the face was cut from; ``data/face/NOTICE``). A pose is

.. math::  p(w) = p(0) + \sum_{k=1}^{52} w_k \Delta_k,  \qquad 0 \le w_k \le 1,

with ``p(0)`` the neutral mesh (V, 3) and ``\Delta_k`` the k-th target's vertex offsets. The
lower teeth and the tongue carry their own offsets in ``jawOpen``, ``jawForward``,
``jawLeft`` and ``jawRight`` (a rigid jaw motion in the asset: ``jawOpen`` turns the lower teeth
by 20.7 degrees with 0.67 mm off rigid), and ``tongueOut`` moves the tongue only, so the jaw
parts follow the jaw by the asset's own targets; the upper teeth and the eyes stay put.

The solver (:func:`solve_weights`)
----------------------------------
A marker point on the mesh is a barycentric combination of vertices, so its displacement is
linear in the weights: ``u_m(w) = \sum_k w_k b_{km}`` with ``b_{km}`` the marker point's offset
under target k (:meth:`BlendshapeFace.marker_basis`, (K, M, 3)). Given the registered marker
displacements ``d_t`` (T, M, 3) (the same registration as the RBF face,
:func:`talkface.synthesis.mesh.markers_to_keypoints`: ``d_t = v_m(t) - v_m(0)``), frame t's
weights are

.. math::  w_t = \arg\min_{w \in C} \lVert A w - d_t \rVert^2 + \mu \lVert w \rVert^2
           + \sigma \sum_k w_k + \lambda \sum_k s_k^2 (w_k - w_{t-1,k})^2

(A = the basis as a (3M, K) matrix, mm per unit weight; ``s_k`` = the norm of column k, so the
smoothness term penalises how far each shape moves the markers between frames, in mm^2,
uniformly over the shapes; the first frame has no smoothness term, as no frame comes before
it). The set ``C``: ``0 <= w <= 1``;
``mouthClose <= jawOpen``; at most one of each pair in ``EXCLUSIVE_PAIRS`` (mouthLeft /
mouthRight, jawLeft / jawRight) non-zero. The lasso term ``sigma`` (mm^2 per unit weight)
and the exclusive pairs keep the solver from explaining motion the rig cannot make (the
corpus's lip protrusion and retraction) by stacking antagonists: without them it drove
mouthLeft and mouthRight both to 1 (the corners pulled back, the alae dragged 2.5 mm each) and
folded the upper lip's vermilion with mouthFunnel + mouthPucker + mouthRollUpper (flipped
triangles in 181 of the first 3,182 truth frames); with them, none (``bench/face_truth.py``).
The lasso term also keeps noseSneerLeft + noseSneerRight at 0 at rest: each moves only the UL
marker, 0.5 mm sideways in opposite directions, so together they are an almost free nudge of
UL that the ridge alone let marker jitter and the silence's offset drive to 1 (docs/face.md).

Each frame is an exact bounded least-squares problem (a primal active-set method, Nocedal &
Wright Alg. 16.3, in numba), warm started from the previous frame's solution and active set,
so most frames take one or two small solves; shapes that move no marker (the eyes,
``tongueOut``: ``LIVE_MM``) stay 0. ``mouthClose <= jawOpen`` is ARKit's convention
(mouthClose closes the lips *against* an open jaw; alone it drives this rig's lower lip 27 mm
up through the upper one); it is a bound after the change of variables ``c = mouthClose``,
``e = jawOpen - mouthClose >= 0`` (the column of c is mouthClose's plus jawOpen's; the ridge,
lasso and smoothness terms are rewritten in c, e, so the objective above is the one
minimised), with jawOpen = c + e capped at 1: the bound c + e <= 1 is not imposed, so a frame
asking for jawOpen = 1 with mouthClose > 0 is not exact (never reached in speech: jawOpen at
most 0.58 over 2,618 recorded frames). An exclusive pair is enforced
greedily: when both come out non-zero the weaker is pinned at 0 for that frame and the
active-set steps go on (exact for the pins chosen, not a search over all of them).

Why frame by frame with a warm start, not all frames at once: it is exact per frame (checked
against ``scipy.optimize.lsq_linear``), streams (a live source can be solved as it arrives),
and runs at 10,000-30,000 frames/s on one core; an all-frames ADMM with the banded smoothness
system solved by a DCT took 100-700 iterations (1,000-2,600 frames/s here). The price is a
causal smoothness: the previous frame pulls with weight ``lambda / (1 + lambda)`` of a shape's
own term at most, 0.2 at the default ``lambda`` = 0.25, i.e. a lag of at most a quarter frame
(2 ms at 120 Hz) for a shape the markers pin down; it damps the jitter of nearly redundant
shape combinations, and along those the lag is longer. So the first frame gets no smoothness
term: pulled towards the neutral face, it took about 8 frames to settle (docs/face.md).

Public API
----------
ARKIT_NAMES            the 52 names in ARKit's order (ARFaceAnchor.BlendShapeLocation, the
                       order of Live Link Face's CSV columns)
BlendshapeFace         the rig: ``names``, ``deltas`` (52, V, 3) mm, ``mesh``;
                       ``vertices(weights (T, 52)) -> (T, V, 3)``, ``marker_basis(rig)``
load_blendshape_face   read ``data/face/blendshapes.npz`` (checked against the face mesh)
solve_weights          registered marker displacements (T, M, 3) -> weights (T, 52)
fit_residual           the solved face's marker points against the targets, (T, M) mm
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

from talkface.errors import DataError, ParameterError
from talkface.io import load_artifact

ARKIT_NAMES = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft",
    "eyeSquintLeft", "eyeWideLeft",
    "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight",
    "eyeSquintRight", "eyeWideRight",
    "jawForward", "jawLeft", "jawRight", "jawOpen",
    "mouthClose", "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight",
    "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight",
    "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight",
    "mouthUpperUpLeft", "mouthUpperUpRight",
    "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight",
    "noseSneerLeft", "noseSneerRight", "tongueOut",
)
BLENDSHAPE_KIND = "face-blendshapes"
BLENDSHAPE_VERSION = 1
#: defaults of :func:`solve_weights` (mm^2; see the module docstring)
DEFAULT_SMOOTHNESS = 0.25
DEFAULT_RIDGE = 0.1
DEFAULT_SPARSITY = 2.0
MAX_ITERATIONS = 500
#: opposite directions of one motion: never both in one frame (together they are no expression:
#: mouthLeft + mouthRight pulls both corners back and drags the alae of the nose)
EXCLUSIVE_PAIRS = (("mouthLeft", "mouthRight"), ("jawLeft", "jawRight"))
#: a shape whose marker points move less than this (mm at weight 1) is left at 0
LIVE_MM = 1e-6


@dataclass(frozen=True)
class BlendshapeFace:
    """The built-in face with its 52 ARKit blendshapes.

    Attributes
    ----------
    mesh : talkface.synthesis.mesh.FaceMesh
        The neutral face (``mesh.vertices`` is p(0), (V, 3) mm).
    names : tuple of str
        The 52 ARKit names in ARKit's order (``ARKIT_NAMES``).
    deltas : ndarray of shape (52, V, 3), float64
        Vertex offsets of each target at weight 1, mm, in the mesh's frame (X the face's left,
        Y up, Z anterior; "Left" in a name is the face's own left, +X).

    Use
    ---
    ``face.vertices(w)`` with ``w`` (T, 52) (or (52,)) gives the posed meshes (T, V, 3)
    (or (V, 3)); ``face.index("jawOpen")`` the column of a name; ``face.marker_basis(rig)``
    the offsets (52, M, 3) of a :class:`~talkface.synthesis.mesh.FaceRig`'s marker points,
    the matrix :func:`solve_weights` fits. Triangles are ``mesh.faces``; ``mesh.part`` says
    which vertices are skin, teeth, tongue and eyes.
    """

    mesh: object
    names: tuple[str, ...]
    deltas: np.ndarray

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise ParameterError(f"no blendshape {name!r}; the rig has {', '.join(self.names)}"
                                 ) from None

    def vertices(self, weights: np.ndarray) -> np.ndarray:
        """Posed meshes: p(0) + sum_k w_k Delta_k. (T, 52) -> (T, V, 3), or (52,) -> (V, 3)."""
        w = np.asarray(weights, dtype=np.float64)
        k, v = len(self.names), len(self.mesh.vertices)
        if w.shape[-1:] != (k,) or w.ndim > 2:
            raise ParameterError(f"weights: expected shape (T, {k}) or ({k},), got {w.shape}")
        flat = w.reshape(-1, k) @ self.deltas.reshape(k, 3 * v)
        return (flat.reshape(w.shape[:-1] + (v, 3)) + self.mesh.vertices)

    def marker_basis(self, rig) -> np.ndarray:
        """Offsets of the rig's marker points under each target: (52, M, 3) mm."""
        return rig.keypoints(self.deltas)


def load_blendshape_face(path: str | Path | None = None, mesh=None) -> BlendshapeFace:
    """Read ``blendshapes.npz`` (the built-in one by default) for ``mesh`` (the built-in face).

    Raises
    ------
    ModelFormatError
        Missing, corrupted or another format version.
    DataError
        Made for another mesh (the file records the face mesh's sha256 and vertex count).
    """
    from talkface.synthesis.mesh import FACE_DIR, load_face_mesh

    path = Path(path) if path is not None else FACE_DIR / "blendshapes.npz"
    arrays, meta = load_artifact(path, kind=BLENDSHAPE_KIND, versions=BLENDSHAPE_VERSION)
    deltas = arrays["deltas"].astype(np.float64)
    names = tuple(meta.get("names", ()))
    if names != ARKIT_NAMES or deltas.shape[0] != len(ARKIT_NAMES):
        raise DataError(path, "the blendshapes are not the 52 ARKit names in ARKit's order")
    if mesh is None:
        mesh_path = path.parent / meta.get("mesh", "face_mesh.npz")
        sha = meta.get("mesh_sha256")
        if sha and mesh_path.is_file() and \
                hashlib.sha256(mesh_path.read_bytes()).hexdigest() != sha:
            raise DataError(path, f"made for another version of {mesh_path.name}; regenerate it "
                                  "with tools/face_mesh/blendshapes.py")
        mesh = load_face_mesh(mesh_path)
    if deltas.shape[1:] != mesh.vertices.shape:
        raise DataError(path, f"offsets for {deltas.shape[1]} vertices, the face mesh has "
                              f"{len(mesh.vertices)}")
    return BlendshapeFace(mesh, names, deltas)


@njit(cache=True, nogil=True, error_model="numpy")
def _box_qp_frames(hess, lin, pull, upper, exclusive, max_iter):
    """Frame by frame: w_t = argmin 1/2 w'Hw - (lin_t + pull w_{t-1})'w, 0 <= w <= upper.

    ``hess`` (K, K) SPD, ``lin`` (T, K), ``pull`` (K, K) the smoothness term's matrix (which
    ``hess`` already contains; the first frame has no previous one and is solved with
    ``hess - pull``, no smoothness term), ``upper`` (K,), ``exclusive`` (P, 2) pairs of
    shapes of which at most one may be non-zero in a frame. A primal active-set method (Nocedal &
    Wright, Algorithm 16.3, with bounds as the constraints), warm started from the previous
    frame's solution and active set; when both shapes of an exclusive pair come out non-zero,
    the smaller is pinned at 0 for that frame and the active-set steps continue. Returns the
    weights (T, K) and the number of frames that hit ``max_iter`` (0 when all are exact).
    """
    n_t, k = lin.shape
    out = np.empty((n_t, k))
    x = np.zeros(k)
    state = np.full(k, -1, np.int8)  # -1 at 0, +1 at its upper bound, 0 free
    failed = 0
    g = np.empty(k)
    ub = np.empty(k)
    pinned = np.zeros(k, np.bool_)
    first = hess - pull
    for t in range(n_t):
        h = first if t == 0 else hess
        for i in range(k):
            g[i] = lin[t, i]
            for j in range(k):
                g[i] += pull[i, j] * x[j]
            ub[i] = upper[i]
            pinned[i] = False
        scale = 1.0
        for i in range(k):
            scale = max(scale, abs(g[i]))
        done = False
        for _ in range(max_iter):
            free = np.flatnonzero(state == 0)
            nf = free.size
            y = x.copy()
            if nf > 0:
                sub = np.empty((nf, nf))
                rhs = np.empty(nf)
                for a in range(nf):
                    ia = free[a]
                    r = g[ia]
                    for j in range(k):
                        if state[j] != 0:
                            r -= h[ia, j] * x[j]
                    rhs[a] = r
                    for b in range(nf):
                        sub[a, b] = h[ia, free[b]]
                sol = np.linalg.solve(sub, rhs)
                for a in range(nf):
                    y[free[a]] = sol[a]
            # the longest step towards y that stays feasible
            step, block, side = 1.0, -1, 0
            for a in range(nf):
                i = free[a]
                p = y[i] - x[i]
                if y[i] < 0.0 and p < 0.0:
                    s = -x[i] / p
                    if s < step:
                        step, block, side = s, i, -1
                elif y[i] > ub[i] and p > 0.0:
                    s = (ub[i] - x[i]) / p
                    if s < step:
                        step, block, side = s, i, 1
            for a in range(nf):
                i = free[a]
                x[i] += step * (y[i] - x[i])
            if block >= 0:
                x[block] = 0.0 if side < 0 else ub[block]
                state[block] = side
                continue
            # at the subproblem's minimum: release the bound with the most wrong multiplier
            worst, release = 1e-10 * scale, -1
            for i in range(k):
                if state[i] != 0 and not pinned[i]:
                    grad = -g[i]
                    for j in range(k):
                        grad += h[i, j] * x[j]
                    wrong = -grad if state[i] < 0 else grad
                    if wrong > worst:
                        worst, release = wrong, i
            if release >= 0:
                state[release] = 0
                continue
            # optimal for the current pins; pin the weaker shape of a pair that is both on
            pin = -1
            for q in range(exclusive.shape[0]):
                i, j = exclusive[q, 0], exclusive[q, 1]
                if x[i] > 0.0 and x[j] > 0.0:
                    pin = i if x[i] < x[j] else j
                    break
            if pin < 0:
                done = True
                break
            pinned[pin] = True
            ub[pin] = 0.0
            x[pin] = 0.0
            state[pin] = -1
        if not done:
            failed += 1
        for i in range(k):  # the pins hold for this frame only
            if pinned[i]:
                state[i] = -1
        out[t] = x
    return out, failed


def solve_weights(
    basis: np.ndarray,
    displacements: np.ndarray,
    *,
    smoothness: float = DEFAULT_SMOOTHNESS,
    ridge: float = DEFAULT_RIDGE,
    sparsity: float = DEFAULT_SPARSITY,
    names: tuple[str, ...] | None = ARKIT_NAMES,
    close_le_open: bool = True,
    exclusive: bool = True,
    max_iterations: int = MAX_ITERATIONS,
) -> np.ndarray:
    """Blendshape weights whose marker points follow the given displacements (module docstring).

    Parameters
    ----------
    basis : ndarray of shape (K, M, 3)
        Marker-point offsets per shape at weight 1, mm (:meth:`BlendshapeFace.marker_basis`).
    displacements : ndarray of shape (T, M, 3)
        Registered marker displacements ``v_m(t) - v_m(0)`` in mesh mm; must be finite.
    smoothness : float
        lambda >= 0 (dimensionless; 0: frames independent).
    ridge : float
        mu > 0, mm^2 per squared unit weight.
    sparsity : float
        sigma >= 0, mm^2 per unit weight (a lasso term: sigma * sum_k w_k).
    names : tuple of str, optional
        The shapes' names (to find mouthClose and jawOpen); ``None`` for an anonymous basis.
    close_le_open : bool
        Impose ``mouthClose <= jawOpen`` (when both are in ``names``).
    exclusive : bool
        At most one shape of each pair in ``EXCLUSIVE_PAIRS`` is non-zero per frame.

    Returns
    -------
    weights : ndarray of shape (T, K), in [0, 1]
        Shapes that move no marker (``LIVE_MM``) are 0.
    """
    basis = np.asarray(basis, dtype=np.float64)
    d = np.asarray(displacements, dtype=np.float64)
    if basis.ndim != 3 or basis.shape[2] != 3:
        raise ParameterError(f"basis: expected shape (K, M, 3), got {basis.shape}")
    k, m = basis.shape[:2]
    if d.ndim != 3 or d.shape[1:] != (m, 3):
        raise ParameterError(f"displacements: expected shape (T, {m}, 3), got {d.shape}")
    if not np.isfinite(d).all():
        raise ParameterError("displacements: must be finite (fill marker gaps first)")
    if not (smoothness >= 0 and ridge > 0 and sparsity >= 0):
        raise ParameterError(f"smoothness >= 0, ridge > 0 and sparsity >= 0 are required, got "
                             f"{smoothness}, {ridge}, {sparsity}")
    a = basis.reshape(k, 3 * m).T.copy()                # (3M, K) columns = shapes
    live = np.flatnonzero(np.linalg.norm(a, axis=0) > LIVE_MM)
    pair = None
    if close_le_open and names is not None and "mouthClose" in names and "jawOpen" in names:
        c, j = names.index("mouthClose"), names.index("jawOpen")
        if c in live and j in live:
            pair = (int(np.flatnonzero(live == c)[0]), int(np.flatnonzero(live == j)[0]))
    x = a[:, live]
    col = (x**2).sum(axis=0)                            # s_k^2, mm^2 per unit weight
    # Solved for z, w = to_w z: with the pair, z = (c = mouthClose, e = jawOpen - mouthClose),
    # both >= 0. The ridge, lasso and smoothness stay on w (the stated objective), so they
    # become to_w' (.) to_w in z (on z itself they would weigh jawOpen - mouthClose instead of
    # jawOpen).
    to_w = np.eye(len(live))
    if pair is not None:
        to_w[pair[1], pair[0]] = 1.0                    # jawOpen = c + e
    pull = smoothness * to_w.T @ (col[:, None] * to_w)
    xz = x @ to_w
    hess = xz.T @ xz + ridge * to_w.T @ to_w + pull
    # the lasso term sigma * sum(w) = sigma * 1' to_w z, halved like the rest of the objective
    cost = 0.5 * sparsity * to_w.sum(axis=0)
    lin = d.reshape(len(d), 3 * m) @ xz - cost
    pos = {int(c): n for n, c in enumerate(live)}
    excl = np.array([(pos[names.index(p)], pos[names.index(q)]) for p, q in EXCLUSIVE_PAIRS
                     if names is not None and p in names and q in names
                     and names.index(p) in pos and names.index(q) in pos],
                    dtype=np.int64).reshape(-1, 2) if exclusive else np.zeros((0, 2), np.int64)
    sol, failed = _box_qp_frames(hess, np.ascontiguousarray(lin), pull,
                                 np.ones(len(live)), excl, max_iterations)
    if failed:
        raise ParameterError(f"blendshape solve: {failed} frames did not converge in "
                             f"{max_iterations} active-set steps")
    if pair is not None:  # back to ARKit's weights; jawOpen = c + e capped at 1
        sol[:, pair[1]] = np.minimum(sol[:, pair[1]] + sol[:, pair[0]], 1.0)
    out = np.zeros((len(d), k))
    out[:, live] = sol
    return out


def fit_residual(basis: np.ndarray, displacements: np.ndarray, weights: np.ndarray
                 ) -> np.ndarray:
    """Distance of each solved marker point from its target, (T, M) mm."""
    fitted = np.einsum("tk,kmd->tmd", weights, basis)
    return np.linalg.norm(fitted - np.asarray(displacements), axis=-1)

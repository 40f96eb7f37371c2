"""The ARKit-52 blendshape face (data/face/blendshapes.npz) and the marker -> weights solver."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear, minimize

from talkface.errors import DataError, ModelFormatError, ParameterError
from talkface.io import load_artifact, save_artifact
from talkface.synthesis.blendshapes import (
    ARKIT_NAMES,
    BLENDSHAPE_KIND,
    EXCLUSIVE_PAIRS,
    LIVE_MM,
    fit_residual,
    load_blendshape_face,
    solve_weights,
)
from talkface.synthesis.mesh import (
    EYES,
    FACE_DIR,
    LOWER_TEETH,
    TONGUE,
    UPPER_TEETH,
    load_face_rig,
    rigid_fits,
)


@pytest.fixture(scope="module")
def face():
    return load_blendshape_face()


@pytest.fixture(scope="module")
def basis(face):
    return face.marker_basis(load_face_rig())


def test_rig_has_the_52_arkit_shapes_on_the_face_mesh(face):
    assert face.names == ARKIT_NAMES and len(set(face.names)) == 52
    assert face.deltas.shape == (52,) + face.mesh.vertices.shape
    # every shape moves something; only the eye shapes move the eyelids' skin near the eyes
    assert (np.abs(face.deltas).reshape(52, -1).max(1) > 1.0).all()


def test_left_is_the_faces_left_and_the_jaw_opens_downwards(face):
    rig = load_face_rig()
    b = face.marker_basis(rig)
    m = {n: i for i, n in enumerate(rig.names)}
    smile_l, smile_r = b[face.index("mouthSmileLeft")], b[face.index("mouthSmileRight")]
    # the left corner (LCL, +X) goes out and up under mouthSmileLeft, the right one stays
    assert smile_l[m["LCL"], 0] > 5 and smile_l[m["LCL"], 1] > 5
    assert np.linalg.norm(smile_l[m["LCR"]]) < 0.5 and smile_r[m["LCR"], 0] < -5
    jaw = b[face.index("jawOpen")]
    assert jaw[m["CH"], 1] < -20 and abs(jaw[m["UL"], 1]) < 3  # chin down, upper lip stays


def test_jaw_parts_follow_the_jaw_rigidly_and_the_skull_parts_stay(face):
    mesh = face.mesh
    lower = np.flatnonzero(mesh.part == LOWER_TEETH)
    tongue = np.flatnonzero(mesh.part == TONGUE)
    skull = np.flatnonzero(np.isin(mesh.part, (UPPER_TEETH, EYES)))
    for name in ("jawOpen", "jawForward", "jawLeft", "jawRight"):
        d = face.deltas[face.index(name)]
        src = mesh.vertices[lower]
        rot, shift = rigid_fits(src, (src + d[lower])[None])
        off_rigid = np.linalg.norm(src @ rot[0].T + shift[0] - src - d[lower], axis=1).max()
        assert np.linalg.norm(d[lower], axis=1).min() > 3.0, name  # they do move
        assert off_rigid < 1.0, name
        assert np.linalg.norm(d[tongue], axis=1).max() > 3.0, name
    # only the eye shapes turn the eyeballs; no other shape moves the skull's parts by more
    # than a tenth of a millimetre (mouthFunnel touches the upper teeth by that much)
    eyes = [k for k, n in enumerate(face.names) if n.startswith("eye")]
    others = np.setdiff1d(np.arange(52), eyes)
    assert np.abs(face.deltas[others][:, skull]).max() <= 0.1 + 1e-9
    assert np.abs(face.deltas[face.index("eyeLookUpLeft")][mesh.part == EYES]).max() > 1.0


def test_vertices_is_the_linear_blend(face):
    rng = np.random.default_rng(3)
    w = rng.uniform(0, 1, (4, 52)) * (rng.uniform(size=(4, 52)) < 0.2)
    v = face.vertices(w)
    assert v.shape == (4,) + face.mesh.vertices.shape
    for t in range(4):  # an independent loop over the shapes
        ref = face.mesh.vertices.copy()
        for k in np.flatnonzero(w[t]):
            ref = ref + w[t, k] * face.deltas[k]
        np.testing.assert_allclose(v[t], ref, atol=1e-9)
    np.testing.assert_array_equal(face.vertices(np.zeros(52)), face.mesh.vertices)
    with pytest.raises(ParameterError):
        face.vertices(np.zeros((3, 51)))


def test_the_file_is_checked_against_the_mesh_and_its_checksum(tmp_path):
    arrays, meta = load_artifact(FACE_DIR / "blendshapes.npz", kind=BLENDSHAPE_KIND, versions=1)
    (tmp_path / "face_mesh.npz").write_bytes((FACE_DIR / "face_mesh.npz").read_bytes())
    save_artifact(tmp_path / "blendshapes.npz", kind=BLENDSHAPE_KIND, version=1,
                  arrays=arrays, meta=meta | {"mesh_sha256": "0" * 64})
    with pytest.raises(DataError, match="another version"):
        load_blendshape_face(tmp_path / "blendshapes.npz")
    raw = bytearray((FACE_DIR / "blendshapes.npz").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (tmp_path / "bad.npz").write_bytes(bytes(raw))
    with pytest.raises(ModelFormatError):
        load_blendshape_face(tmp_path / "bad.npz")


def _ref_frame(a, d_t, w_prev, mu, lam, sigma=0.0):
    """scipy's bounded least squares on the stacked rows [A; sqrt(mu) I; sqrt(lam) S]; the
    lasso term sigma * sum(w) folded into the right-hand side (b - c with A'c = sigma / 2)."""
    s = np.linalg.norm(a, axis=0)
    k = a.shape[1]
    big = np.vstack([a, np.sqrt(mu) * np.eye(k), np.sqrt(lam) * np.diag(s)])
    rhs = np.concatenate([d_t, np.zeros(k), np.sqrt(lam) * s * w_prev])
    rhs = rhs - big @ np.linalg.solve(big.T @ big, np.full(k, 0.5 * sigma))
    return lsq_linear(big, rhs, bounds=(0, 1), method="bvls", tol=1e-13).x


@pytest.mark.slow
@pytest.mark.parametrize("lam, sigma", [(0.0, 0.0), (0.25, 2.0), (3.0, 10.0)])
def test_each_frame_is_scipys_bounded_least_squares(basis, lam, sigma):
    rng = np.random.default_rng(7)
    live = np.flatnonzero(np.linalg.norm(basis.reshape(52, -1), axis=1) > LIVE_MM)
    # displacements a face can roughly make, plus noise it cannot: bounds become active
    w_true = rng.uniform(-0.3, 0.8, (40, 52)) * (rng.uniform(size=(40, 52)) < 0.3)
    d = np.einsum("tk,kmd->tmd", w_true, basis) + rng.normal(0, 1.0, (40,) + basis.shape[1:])
    w = solve_weights(basis, d, smoothness=lam, ridge=0.1, sparsity=sigma, close_le_open=False,
                      exclusive=False)
    a = basis.reshape(52, -1).T[:, live]
    prev = np.zeros(len(live))
    n_bound = 0
    for t in range(len(d)):
        # the first frame has no frame before it: no smoothness term
        ref = _ref_frame(a, d[t].ravel(), prev, 0.1, lam if t else 0.0, sigma)
        np.testing.assert_allclose(w[t, live], ref, atol=1e-8)
        n_bound += int(((ref < 1e-9) | (ref > 1 - 1e-9)).sum())
        prev = w[t, live]
    assert n_bound > 100  # the bounds did matter
    dead = np.setdiff1d(np.arange(52), live)
    assert dead.size and (w[:, dead] == 0).all()


def test_a_held_face_is_solved_from_its_first_frame(basis):
    """A face held still is its own best weights in every frame, the first included: the
    smoothness term pulls towards the previous frame, and before the first there is none (it
    had pulled frame 0 towards the neutral face, 0.36 of a held jawOpen 0.5, and the face
    settled over 5-8 frames). Reference: each frame alone with no smoothness (the fixed point
    of a held input), which is scipy's bounded least squares (test above)."""
    rng = np.random.default_rng(5)
    w_true = rng.uniform(0, 0.6, 52) * (rng.uniform(size=52) < 0.3)
    d = np.einsum("k,kmd->md", w_true, basis) + rng.normal(0, 0.3, basis.shape[1:])
    held = np.repeat(d[None], 12, axis=0)
    alone = solve_weights(basis, held[:1], smoothness=0.0)[0]
    assert alone.max() > 0.2
    for lam in (0.25, 3.0):
        w = solve_weights(basis, held, smoothness=lam)
        np.testing.assert_allclose(w, np.broadcast_to(alone, w.shape), atol=1e-9)


def test_known_weights_are_recovered(basis):
    rng = np.random.default_rng(11)
    live = np.linalg.norm(basis.reshape(52, -1), axis=1) > LIVE_MM
    w_true = rng.uniform(0, 0.7, (60, 52)) * (rng.uniform(size=(60, 52)) < 0.4) * live
    jaw, close = ARKIT_NAMES.index("jawOpen"), ARKIT_NAMES.index("mouthClose")
    w_true[:, close] = np.minimum(w_true[:, close], w_true[:, jaw])
    for p, q in EXCLUSIVE_PAIRS:  # a face makes one of two opposite motions at a time
        i, j = ARKIT_NAMES.index(p), ARKIT_NAMES.index(q)
        w_true[rng.uniform(size=60) < 0.5, i] = 0.0
        w_true[w_true[:, i] > 0, j] = 0.0
    d = np.einsum("tk,kmd->tmd", w_true, basis)
    w = solve_weights(basis, d, smoothness=0.0, ridge=1e-9, sparsity=0.0)
    np.testing.assert_allclose(w, w_true, atol=1e-5)
    assert fit_residual(basis, d, w).max() < 1e-5


def test_mouth_close_never_exceeds_jaw_open_and_matches_a_constrained_reference(basis):
    jaw, close = ARKIT_NAMES.index("jawOpen"), ARKIT_NAMES.index("mouthClose")
    # mouthClose alone: the unconstrained fit takes it, the constrained one must not
    d = np.stack([s * basis[close] for s in (0.1, 0.3, 0.5)])
    free = solve_weights(basis, d, smoothness=0.0, sparsity=0.0, close_le_open=False,
                         exclusive=False)
    assert (free[:, close] > free[:, jaw] + 0.05).all()
    w = solve_weights(basis, d, smoothness=0.0, sparsity=0.0, exclusive=False)
    assert (w[:, close] <= w[:, jaw] + 1e-12).all()
    live = np.flatnonzero(np.linalg.norm(basis.reshape(52, -1), axis=1) > LIVE_MM)
    a = basis.reshape(52, -1).T[:, live]
    ci, ji = int(np.flatnonzero(live == close)[0]), int(np.flatnonzero(live == jaw)[0])
    unit = np.eye(len(live))
    for t in range(len(d)):  # SLSQP on the original variables with the linear constraint
        def cost(x, t=t):
            r = a @ x - d[t].ravel()
            return r @ r + 0.1 * x @ x

        def grad(x, t=t):
            return 2 * a.T @ (a @ x - d[t].ravel()) + 0.2 * x

        res = minimize(cost, np.full(len(live), 0.1), jac=grad, method="SLSQP",
                       bounds=[(0, 1)] * len(live), options={"ftol": 1e-14, "maxiter": 2000},
                       constraints=[{"type": "ineq", "fun": lambda x: x[ji] - x[ci],
                                     "jac": lambda x: unit[ji] - unit[ci]}])
        assert cost(w[t, live]) <= res.fun + 1e-6
        np.testing.assert_allclose(w[t, live], res.x, atol=1e-4)


def test_opposite_shapes_are_never_on_together(basis):
    rng = np.random.default_rng(5)
    pairs = [(ARKIT_NAMES.index(p), ARKIT_NAMES.index(q)) for p, q in EXCLUSIVE_PAIRS]
    # both directions at once plus noise: the unconstrained fit turns both on
    d = np.stack([s * (basis[i] + basis[j]) for (i, j) in pairs for s in (0.3, 0.6)])
    d = d + rng.normal(0, 0.3, d.shape)
    free = solve_weights(basis, d, smoothness=0.0, sparsity=0.0, exclusive=False)
    assert all(((free[:, i] > 0) & (free[:, j] > 0)).any() for i, j in pairs)
    w = solve_weights(basis, d, smoothness=0.0, sparsity=0.0, close_le_open=False)
    live = np.flatnonzero(np.linalg.norm(basis.reshape(52, -1), axis=1) > LIVE_MM)
    for t in range(len(d)):
        for i, j in pairs:
            assert w[t, i] == 0.0 or w[t, j] == 0.0
        # exact for the shapes left: lsq_linear without the pairs' shapes at 0 (pinned, or at
        # their bound anyway, which leaves the optimum where it is)
        pinned = [k for pair in pairs for k in pair if w[t, k] == 0.0]
        keep = np.array([k for k in live if k not in pinned])
        a = basis.reshape(52, -1).T[:, keep]
        ref = _ref_frame(a, d[t].ravel(), np.zeros(len(keep)), 0.1, 0.0)
        np.testing.assert_allclose(w[t, keep], ref, atol=1e-7)


def test_solver_refuses_bad_input(basis):
    with pytest.raises(ParameterError, match="finite"):
        solve_weights(basis, np.full((2,) + basis.shape[1:], np.nan))
    with pytest.raises(ParameterError, match="expected shape"):
        solve_weights(basis, np.zeros((2, 3, 3)))
    with pytest.raises(ParameterError, match="ridge"):
        solve_weights(basis, np.zeros((2,) + basis.shape[1:]), ridge=0.0)
    assert solve_weights(basis, np.zeros((0,) + basis.shape[1:])).shape == (0, 52)

"""solve_weights minimises the objective its docstring states, with mouthClose <= jawOpen active.

Reference (no code shared with the solver): scipy's bounded least squares (bvls) on the stacked
rows ``[A; sqrt(mu) I; sqrt(lam) diag(s)]`` in the ARKit weights themselves; where its answer
has mouthClose > jawOpen, the constraint is active at the optimum (a convex problem with one
more linear constraint), so mouthClose = jawOpen = u is substituted and bvls solved again.
The ridge and the smoothness act on the ARKit weights (mouthClose, jawOpen), not on the
solver's internal variables (mouthClose, jawOpen - mouthClose).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from talkface.synthesis.blendshapes import (
    ARKIT_NAMES,
    LIVE_MM,
    load_blendshape_face,
    solve_weights,
)
from talkface.synthesis.mesh import load_face_rig


@pytest.fixture(scope="module")
def basis():
    return load_blendshape_face().marker_basis(load_face_rig())


def _reference(a, s, d, w_prev, mu, lam, ci, ji):
    n = a.shape[1]
    big = np.vstack([a, np.sqrt(mu) * np.eye(n), np.sqrt(lam) * np.diag(s)])
    rhs = np.concatenate([d, np.zeros(n), np.sqrt(lam) * s * w_prev])
    w = lsq_linear(big, rhs, bounds=(0, 1), method="bvls", tol=1e-14).x
    if w[ci] <= w[ji]:
        return w
    merge = np.delete(np.eye(n), ji, axis=1)  # w = merge @ z: jawOpen's column dropped and
    merge[ji, ci - int(ci > ji)] = 1.0         # jawOpen = mouthClose = z[mouthClose's column]
    return merge @ lsq_linear(big @ merge, rhs, bounds=(0, 1), method="bvls", tol=1e-14).x


@pytest.mark.parametrize("lam", [0.25, 3.0])
def test_the_documented_objective_with_mouth_close_at_most_jaw_open(basis, lam):
    rng = np.random.default_rng(3)
    k = basis.shape[0]
    jaw, close = ARKIT_NAMES.index("jawOpen"), ARKIT_NAMES.index("mouthClose")
    w_true = rng.uniform(-0.2, 0.8, (40, k)) * (rng.uniform(size=(40, k)) < 0.3)
    w_true[:, jaw] = rng.uniform(0.0, 0.6, 40)
    w_true[:, close] = rng.uniform(0.0, 0.5, 40)  # often above jawOpen: the constraint binds
    d = np.einsum("tk,kmd->tmd", w_true, basis) + rng.normal(0, 0.5, (40,) + basis.shape[1:])
    # the lasso term and the exclusive pairs are off: this reference has neither (they are
    # tested against their own references in test_blendshapes.py)
    w = solve_weights(basis, d, smoothness=lam, ridge=0.1, sparsity=0.0, exclusive=False)
    a_full = basis.reshape(k, -1).T
    live = np.flatnonzero(np.linalg.norm(a_full, axis=0) > LIVE_MM)
    a = a_full[:, live]
    s = np.linalg.norm(a, axis=0)
    ci, ji = int(np.flatnonzero(live == close)[0]), int(np.flatnonzero(live == jaw)[0])
    prev = np.zeros(len(live))
    active = 0
    for t in range(len(d)):
        ref = _reference(a, s, d[t].ravel(), prev, 0.1, lam if t else 0.0, ci, ji)
        np.testing.assert_allclose(w[t, live], ref, atol=1e-7, err_msg=f"frame {t}")
        active += int(abs(ref[ci] - ref[ji]) < 1e-12 and ref[ci] > 1e-6)
        prev = w[t, live]  # the solver is causal: frame t is pulled towards its own t - 1
    assert active >= 1  # the constraint did bind (lam 0.25: 5 frames, 3.0: 2)

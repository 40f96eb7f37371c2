"""The C-HMM row M-step at extreme count scales, against a reference that shares no optimiser.

The floored four-arc row is solved numerically (SLSQP) in ``chmm_row_mstep``.  The reference
here is a grid over the two logits, zoomed in around the best feasible point: no gradient, no
line search, no tolerance on the objective's scale.  The maximum-likelihood row does not change
when every count is multiplied by the same positive number, so rows visited 1e6 times (a
silence phone of a large corpus) or 1e-12 times (a barely reached state in embedded EM) must
come out as the same row.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import expit

from talkface.dbn.models import chmm_row_mstep

FOUR = np.array([0, 1, 2, 3])  # step codes 2 d_a + d_v: stay, visual, audio, both


def _rows(x: np.ndarray, y: np.ndarray, codes: np.ndarray) -> np.ndarray:
    """Arc probabilities f_a f_v / Z at logits (x, y); shape (len(codes),) + x.shape."""
    pa, pv = expit(x), expit(y)
    raw = np.stack([np.where(c >> 1, pa, 1 - pa) * np.where(c & 1, pv, 1 - pv) for c in codes])
    return raw / raw.sum(axis=0)


def _nll(counts: np.ndarray, q: np.ndarray) -> np.ndarray:
    c = counts.reshape((-1,) + (1,) * (q.ndim - 1))
    with np.errstate(divide="ignore"):
        return -(np.where(c > 0, c * np.log(q), 0.0)).sum(axis=0)


def grid_optimum(codes: np.ndarray, counts: np.ndarray, floor: float) -> float:
    """Smallest NLL over feasible rows (every arc >= floor) on a zoomed logit grid."""
    cx, cy, half, best = 0.0, 0.0, 25.0, np.inf
    for _ in range(14):
        g = np.linspace(-half, half, 81)
        X, Y = np.meshgrid(cx + g, cy + g, indexing="ij")
        Q = _rows(X, Y, codes)
        L = np.where(Q.min(axis=0) >= floor, _nll(counts, Q), np.inf)
        i = np.unravel_index(np.argmin(L), L.shape)
        best = min(best, float(L[i]))
        cx, cy, half = X[i], Y[i], half / 4
    return best


# One arc dominating, the others nearly empty: the floor binds on the four-arc row.
DOMINANT = [np.array([5.4e-4, 2.4e-4, 1.0, 7.6e-4]), np.array([7.8e-4, 1.0, 4.2e-4, 4.6e-4]),
            np.array([1.0, 8.0e-5, 1.4e-4, 2.7e-4]), np.array([0.81, 0.005, 0.06, 0.125])]


@pytest.mark.parametrize("shape", range(len(DOMINANT)))
def test_floored_four_arc_row_does_not_depend_on_the_count_scale(shape):
    floor = 1e-5
    base, _, _ = chmm_row_mstep(FOUR, DOMINANT[shape], floor)
    ref = grid_optimum(FOUR, DOMINANT[shape], floor)
    assert _nll(DOMINANT[shape], base) <= ref + 1e-9 * max(abs(ref), 1.0)
    for scale in (1e-12, 1e-9, 1e3, 1e6, 1e9):
        q, _, _ = chmm_row_mstep(FOUR, DOMINANT[shape] * scale, floor)
        assert q.min() >= floor * (1 - 1e-9)
        np.testing.assert_allclose(q, base, atol=1e-6, err_msg=f"scale {scale:g}")


def test_floored_four_arc_rows_against_the_grid_at_large_counts():
    rng = np.random.default_rng(5)
    for floor in (1e-5, 0.03):
        for _ in range(6):
            counts = rng.dirichlet(np.full(4, 0.3)) * 10.0 ** rng.uniform(6, 9)
            q, _, _ = chmm_row_mstep(FOUR, counts, floor)
            ref = grid_optimum(FOUR, counts, floor)
            assert q.min() >= floor * (1 - 1e-9)
            assert _nll(counts, q) <= ref + 1e-9 * abs(ref), (counts, q)

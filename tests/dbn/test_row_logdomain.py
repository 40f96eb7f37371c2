"""The C-HMM row's log-probabilities stay finite wherever an optimiser may step."""

import numpy as np
import pytest
from scipy.special import log_expit, logsumexp

from talkface.dbn import models


@pytest.mark.parametrize("codes", [[0, 1, 2, 3], [0, 1, 3], [0, 2, 3], [0, 3], [0, 1]])
def test_log_arcs_equal_the_normalised_product(codes):
    codes = np.array(codes)
    rng = np.random.default_rng(3)
    for theta in rng.normal(scale=4.0, size=(50, 2)):
        # the factored form log f_a(d_a) + log f_v(d_v) - log Z, from scipy's log-sigmoid
        da, dv = codes >> 1, codes & 1
        raw = (np.where(da == 1, log_expit(theta[0]), log_expit(-theta[0]))
               + np.where(dv == 1, log_expit(theta[1]), log_expit(-theta[1])))
        want = raw - logsumexp(raw)
        np.testing.assert_allclose(models._log_arcs(codes, theta), want, rtol=0, atol=1e-12)
        pa, pv = 1 / (1 + np.exp(-theta))
        probs = models.loglinear_row_probs(codes, float(pa), float(pv))
        np.testing.assert_allclose(np.exp(models._log_arcs(codes, theta)), probs, rtol=1e-9)


def test_log_arcs_are_finite_far_out():
    """A trial step at |theta| = 800 (arc probabilities below 1e-308) gives finite logs, no
    divide-by-zero warning (pytest turns warnings into errors), and the exact log-linear value."""
    codes = np.array([0, 1, 2, 3])
    for theta in ([800.0, -800.0], [-800.0, -800.0], [800.0, 800.0]):
        th = np.array(theta)
        got = models._log_arcs(codes, th)
        assert np.all(np.isfinite(got))
        z = (codes >> 1) * th[0] + (codes & 1) * th[1]
        np.testing.assert_allclose(got, z - z.max(), atol=1e-12)  # the others vanish in Z
        counts = np.array([1.0, 2.0, 3.0, 4.0])
        assert np.isfinite(models._row_loglik(counts, got))

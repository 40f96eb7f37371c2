"""Paired t-tests with Bonferroni correction over per-utterance scores (Sec. 4.3).

The paper compares methods by paired t-tests on the per-utterance correlation vectors
(``df = n - 1 = 319``) with a Bonferroni correction for the number of comparisons.

Public API
----------
paired_t        one paired, two-sided t-test -> (mean_diff, t, df, p)
paired_tests    every pair (or the given pairs) of named score vectors, Bonferroni-corrected
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence

import numpy as np
from scipy import stats as _sps

from talkface.errors import ParameterError


def _check_scores(name: str, x: object) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1 or a.size < 2:
        raise ParameterError(f"scores[{name!r}] must be a 1-D vector of >= 2 values; got {a.shape}")
    if not np.isfinite(a).all():
        raise ParameterError(f"scores[{name!r}] contains NaN or inf")
    return a


def paired_t(a: np.ndarray, b: np.ndarray) -> tuple[float, float, int, float]:
    r"""Paired two-sided t-test of ``mean(a - b) = 0``.

    ``(n,), (n,) -> (mean_diff, t, df, p)``

    .. math:: d_i = a_i - b_i,\quad t = \bar d \big/ \big(s_d / \sqrt n\big),\quad
              \mathrm{df} = n - 1,\quad p = 2\,P(T_{\mathrm{df}} > |t|)

    with ``s_d`` the sample standard deviation (``ddof=1``).  If every ``d_i`` is equal
    (``s_d = 0``) the test is degenerate: ``t = 0, p = 1`` when they are all 0, else
    ``t = ±inf, p = 0`` (scipy would return NaN).
    """
    a, b = _check_scores("a", a), _check_scores("b", b)
    if a.size != b.size:
        raise ParameterError(f"a and b must have the same length; got {a.size} and {b.size}")
    d = a - b
    n = d.size
    mean = float(d.mean())
    sd = float(d.std(ddof=1))
    # An exactly constant difference has no sampling variance: decide it outright.
    if sd == 0.0 or sd <= 1e-15 * abs(mean):
        if mean == 0.0:
            return 0.0, 0.0, n - 1, 1.0
        return mean, float(np.copysign(np.inf, mean)), n - 1, 0.0
    t = mean / (sd / np.sqrt(n))
    p = float(2.0 * _sps.t.sf(abs(t), df=n - 1))
    return mean, float(t), n - 1, p


def paired_tests(
    scores: Mapping[str, Sequence[float] | np.ndarray],
    alpha: float = 0.05,
    *,
    pairs: Sequence[tuple[str, str]] | None = None,
) -> list[dict[str, object]]:
    """Paired t-tests between methods, Bonferroni-corrected over the pairs compared.

    ``{name: (n,)} -> list of dict``

    Parameters
    ----------
    scores : mapping of str to ndarray of shape (n,)
        Per-utterance scores of each method, the same utterances in the same order.
    alpha : float in (0, 1)
        Family-wise significance level.
    pairs : sequence of (str, str), optional
        The comparisons to make; default every unordered pair in the mapping's order
        (``itertools.combinations``).  The Bonferroni factor is ``len(pairs)``.

    Returns
    -------
    list of dict
        One per pair, keys ``a, b, mean_diff`` (mean of ``a - b``), ``t, df, p`` (two-sided),
        ``p_bonferroni = min(1, m p)`` and ``significant = p_bonferroni < alpha``.

    Raises
    ------
    ParameterError
        Fewer than two methods, unequal lengths, unknown names in ``pairs``, or a bad ``alpha``.
    """
    if not 0.0 < alpha < 1.0:
        raise ParameterError(f"alpha must be in (0, 1); got {alpha!r}")
    vecs = {str(k): _check_scores(str(k), v) for k, v in scores.items()}
    if pairs is None:
        if len(vecs) < 2:
            raise ParameterError(f"need at least two methods to compare; got {list(vecs)}")
        pairs = list(itertools.combinations(vecs, 2))
    pairs = [(str(a), str(b)) for a, b in pairs]
    if not pairs:
        raise ParameterError("pairs is empty")
    for a, b in pairs:
        for name in (a, b):
            if name not in vecs:
                raise ParameterError(f"pairs names {name!r}, which is not in scores")
        if a == b:
            raise ParameterError(f"cannot compare {a!r} with itself")
        if vecs[a].size != vecs[b].size:
            raise ParameterError(
                f"{a!r} has {vecs[a].size} scores and {b!r} {vecs[b].size}; a paired test"
                " needs the same utterances"
            )
    m = len(pairs)
    out = []
    for a, b in pairs:
        mean, t, df, p = paired_t(vecs[a], vecs[b])
        p_b = min(1.0, p * m)
        out.append({"a": a, "b": b, "mean_diff": mean, "t": t, "df": df, "p": p,
                    "p_bonferroni": p_b, "significant": bool(p_b < alpha)})
    return out

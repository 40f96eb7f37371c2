"""Paired t-tests and Bonferroni correction against scipy.stats.ttest_rel."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from talkface.errors import ParameterError
from talkface.evaluation.stats import paired_t, paired_tests


def test_paired_t_by_hand():
    # d = 1, 2, 3: mean 2, sd 1, t = 2 / (1 / sqrt 3) = 2 sqrt 3, df 2.
    mean, t, df, p = paired_t(np.array([2.0, 4.0, 6.0]), np.array([1.0, 2.0, 3.0]))
    assert (mean, df) == (2.0, 2)
    assert t == pytest.approx(2 * np.sqrt(3))
    assert p == pytest.approx(2 * stats.t.sf(2 * np.sqrt(3), 2))


def test_against_scipy_ttest_rel(rng):
    n = 320
    base = rng.normal(0.2, 0.1, n)
    scores = {
        "Baseline": base,
        "I-HMM": base + rng.normal(0.25, 0.1, n),
        "C-HMM": base + rng.normal(0.36, 0.1, n),
        "P-HMM": base + rng.normal(0.37, 0.1, n),
    }
    res = paired_tests(scores)
    assert len(res) == 6
    assert [(r["a"], r["b"]) for r in res][:3] == [
        ("Baseline", "I-HMM"), ("Baseline", "C-HMM"), ("Baseline", "P-HMM")]
    for r in res:
        ref = stats.ttest_rel(scores[r["a"]], scores[r["b"]])
        assert r["t"] == pytest.approx(ref.statistic, rel=1e-10)
        assert r["p"] == pytest.approx(ref.pvalue, rel=1e-8)
        assert r["df"] == n - 1 == 319
        assert r["mean_diff"] == pytest.approx(np.mean(scores[r["a"]] - scores[r["b"]]))
        assert r["p_bonferroni"] == pytest.approx(min(1.0, 6 * ref.pvalue), rel=1e-8)
        assert r["significant"] == (r["p_bonferroni"] < 0.05)


def test_bonferroni_multiplies_and_caps():
    a = np.array([0.1, 0.4, 0.35, 0.8, 0.55, 0.2])
    b = np.array([0.2, 0.3, 0.45, 0.6, 0.5, 0.25])
    c = np.array([0.5, 0.1, 0.9, 0.3, 0.3, 0.7])
    vecs = {"a": a, "b": b, "c": c}
    res = paired_tests(vecs)
    for r in res:
        p = stats.ttest_rel(vecs[r["a"]], vecs[r["b"]]).pvalue
        assert r["p_bonferroni"] == pytest.approx(min(1.0, 3 * p))
    # a vs b is far from significant, so 3 p > 1 and the correction is capped
    ab = res[0]
    assert ab["p"] > 1 / 3 and ab["p_bonferroni"] == 1.0


def test_explicit_pairs_set_the_factor(rng):
    x, y, z = rng.normal(size=(3, 30))
    y = x + 0.3 + 0.5 * y
    res = paired_tests({"x": x, "y": y, "z": z}, pairs=[("x", "y")], alpha=0.01)
    p = stats.ttest_rel(x, y).pvalue
    assert len(res) == 1 and res[0]["p_bonferroni"] == pytest.approx(p)
    assert res[0]["significant"] == (p < 0.01)


def test_decision_at_the_threshold():
    # one decisive and one null comparison: Bonferroni over 2 pairs
    a = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    b = a + np.array([0.5, 0.6, 0.4, 0.55, 0.45])
    res = paired_tests({"a": a, "b": b}, pairs=[("a", "b"), ("b", "a")])
    assert all(r["significant"] for r in res)
    assert res[0]["t"] == pytest.approx(-res[1]["t"])


def test_degenerate_constant_difference():
    a = np.array([1.0, 2.0, 3.0])
    assert paired_t(a, a) == (0.0, 0.0, 2, 1.0)
    mean, t, df, p = paired_t(a + 1, a)
    assert (mean, t, p) == (1.0, np.inf, 0.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"scores": {"a": [1.0, 2.0]}}, "at least two"),
        ({"scores": {"a": [1.0, 2.0], "b": [1.0, 2.0, 3.0]}}, "same utterances"),
        ({"scores": {"a": [1.0], "b": [2.0]}}, ">= 2 values"),
        ({"scores": {"a": [1.0, np.nan], "b": [2.0, 1.0]}}, "NaN"),
        ({"scores": {"a": [1.0, 2.0], "b": [2.0, 1.0]}, "alpha": 1.5}, "alpha"),
        ({"scores": {"a": [1.0, 2.0], "b": [2.0, 1.0]}, "pairs": [("a", "c")]}, "not in scores"),
        ({"scores": {"a": [1.0, 2.0], "b": [2.0, 1.0]}, "pairs": [("a", "a")]}, "itself"),
        ({"scores": {"a": [1.0, 2.0], "b": [2.0, 1.0]}, "pairs": []}, "empty"),
    ],
)
def test_bad_input(kwargs, match):
    with pytest.raises(ParameterError, match=match):
        paired_tests(**kwargs)

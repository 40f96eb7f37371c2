"""Test-time fMLLR (talkface.dbn.adaptation) against independent references.

References: the auxiliary function summed frame by frame with scipy.stats.norm; each row update
against scipy.optimize on the same row objective; data made by a known affine transform of
samples from known Gaussians with known alignments (the estimate must be its inverse); the
prior's closed-form optimum (the identity) and value (the negative entropy); the decode's
log-likelihood recomputed from the transformed features and the Jacobian.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import optimize, stats

from talkface.dbn import adaptation as fm
from talkface.errors import ParameterError


def _gaussians(rng, J=6, D=4):
    means = rng.normal(0.0, 2.0, (J, D))
    variances = rng.uniform(0.3, 1.5, (J, D))
    return means, variances


def _soft_problem(rng, T=300, J=6, D=4):
    means, variances = _gaussians(rng, J, D)
    X = rng.normal(0.0, 1.5, (T, D)) @ rng.normal(0, 1, (D, D)) + rng.normal(0, 1, D)
    gamma = rng.dirichlet(np.full(J, 0.3), T)
    return X, gamma, means, variances


def _direct_auxiliary(X, gamma, means, variances, W):
    """beta log|det A| + sum_tj gamma_tj log N(A x_t + b; mu_j, sigma2_j), frame by frame."""
    Y = X @ W[:, :-1].T + W[:, -1]
    total = gamma.sum() * np.log(abs(np.linalg.det(W[:, :-1])))
    for j in range(means.shape[0]):
        logpdf = stats.norm.logpdf(Y, means[j], np.sqrt(variances[j])).sum(axis=1)
        total += gamma[:, j] @ logpdf
    return total


def _random_transform(rng, D, scale=0.3):
    return fm.identity_transform(D) + scale * rng.normal(size=(D, D + 1))


def test_auxiliary_from_the_statistics_is_the_frame_sum(rng):
    X, gamma, means, variances = _soft_problem(rng)
    st = fm.fmllr_stats(X, gamma, means, variances)
    for _ in range(5):
        W = _random_transform(rng, X.shape[1])
        assert fm.auxiliary(st, W) == pytest.approx(
            _direct_auxiliary(X, gamma, means, variances, W), rel=1e-10)


@pytest.mark.parametrize("mode", ["full", "diag", "bias"])
def test_each_row_update_is_the_row_maximiser(rng, mode):
    """scipy.optimize on the row objective, started on both sides of p . w = 0, finds nothing
    better than the closed-form update, and the two agree."""
    X, gamma, means, variances = _soft_problem(rng)
    D = X.shape[1]
    st = fm.fmllr_stats(X, gamma, means, variances)
    W = fm.estimate_fmllr(st, mode=mode, n_iter=1)[0] if mode != "full" else \
        _random_transform(rng, D)
    for i in range(D):
        free = fm._free(mode, i, D)
        w_ours = fm._update_row(st, W, i, mode)
        f_ours = fm.row_objective(st, W, i, w_ours)
        base = W[i].copy() if mode != "bias" else fm.identity_transform(D)[i]

        def neg(u, i=i, free=free, base=base, W=W):
            w = base.copy()
            w[free] = u
            v = fm.row_objective(st, W, i, w)
            return 1e300 if not np.isfinite(v) else -v

        # f is concave on each side of the hyperplane p . w = 0: one start on each side
        p = fm._cofactor_row(W[:, :-1], i)[free]
        starts = ([base[free]] if not p.any() else
                  [sign * p / (p @ p) + 0.01 * rng.normal(size=free.size) for sign in (1, -1)])
        best = None
        for u0 in starts:
            r = optimize.minimize(neg, u0, method="Nelder-Mead",
                                  options={"xatol": 1e-10, "fatol": 1e-12, "maxiter": 40000,
                                           "maxfev": 40000})
            r = optimize.minimize(neg, r.x, method="BFGS", options={"gtol": 1e-9})
            if best is None or r.fun < best.fun:
                best = r
        assert f_ours >= -best.fun - 1e-7 * abs(best.fun)
        np.testing.assert_allclose(w_ours[free], best.x, atol=1e-4)
        W = W.copy()
        W[i] = w_ours


@pytest.mark.parametrize("mode", ["full", "diag", "bias"])
def test_auxiliary_increases_monotonically_over_row_iterations(rng, mode):
    X, gamma, means, variances = _soft_problem(rng, T=200, J=5, D=5)
    st = fm.fmllr_stats(X, gamma, means, variances)
    W, hist = fm.estimate_fmllr(st, mode=mode, n_iter=15)
    diffs = np.diff(hist)
    assert np.all(diffs >= -1e-9 * np.abs(hist[1:])), diffs.min()
    assert hist[-1] > hist[0] + 1.0  # it does move
    assert hist[-1] == pytest.approx(fm.auxiliary(st, W), rel=1e-12)
    A = W[:, :-1]
    if mode == "diag":
        assert np.count_nonzero(A - np.diag(np.diag(A))) == 0
    if mode == "bias":
        np.testing.assert_array_equal(A, np.eye(5))


def test_the_estimate_recovers_the_inverse_of_a_known_transform(rng):
    """x_t ~ N(mu_j(t), sigma2_j(t)) with a known alignment, y_t = M x_t + c: the fMLLR of y
    against the same Gaussians is [M^-1, -M^-1 c] (within the sampling error)."""
    J, D, T = 8, 5, 40000
    means, variances = _gaussians(rng, J, D)
    align = rng.integers(0, J, T)
    X = means[align] + rng.normal(size=(T, D)) * np.sqrt(variances[align])
    M = np.eye(D) + 0.25 * rng.normal(size=(D, D))
    c = rng.normal(0.0, 1.0, D)
    Y = X @ M.T + c
    gamma = np.eye(J)[align]
    st = fm.fmllr_stats(Y, gamma, means, variances)
    W, _ = fm.estimate_fmllr(st, mode="full", n_iter=100, tol=1e-12)
    Minv = np.linalg.inv(M)
    np.testing.assert_allclose(W[:, :-1], Minv, atol=0.03)
    np.testing.assert_allclose(W[:, -1], -Minv @ c, atol=0.03)
    # and the transformed data are the samples again
    assert np.abs(fm.apply_transform(Y, W) - X).mean() < 0.05


def test_the_estimate_beats_the_identity_and_random_perturbations(rng):
    X, gamma, means, variances = _soft_problem(rng)
    D = X.shape[1]
    st = fm.fmllr_stats(X, gamma, means, variances)
    W, _ = fm.estimate_fmllr(st, mode="full", n_iter=200, tol=1e-14)
    q = fm.auxiliary(st, W)
    assert q >= fm.auxiliary(st, fm.identity_transform(D))
    for scale in (1e-4, 1e-2, 0.3):
        for _ in range(30):
            assert q >= fm.auxiliary(st, W + scale * rng.normal(size=W.shape))


def test_the_prior_is_maximised_by_the_identity(rng):
    """The model's own statistics: Q is largest at [I 0], where it is the negative entropy."""
    means, variances = _gaussians(rng, 6, 4)
    weights = rng.uniform(0.1, 1.0, 6)
    tau = 37.0
    pri = fm.prior_stats(weights, means, variances, tau)
    W, _ = fm.estimate_fmllr(pri, mode="full", W0=_random_transform(rng, 4, 0.2),
                             n_iter=300, tol=1e-15)
    np.testing.assert_allclose(W, fm.identity_transform(4), atol=1e-5)
    w = tau * weights / weights.sum()
    neg_entropy = -0.5 * (w @ (np.log(2 * np.pi * variances) + 1.0).sum(axis=1))
    assert fm.auxiliary(pri, fm.identity_transform(4)) == pytest.approx(neg_entropy, rel=1e-12)
    # and it matches a Monte-Carlo estimate of the expected statistics
    n = 200000
    j = rng.choice(6, n, p=weights / weights.sum())
    Xs = means[j] + rng.normal(size=(n, 4)) * np.sqrt(variances[j])
    mc = fm.fmllr_stats(Xs, np.eye(6)[j] * (tau / n), means, variances)
    np.testing.assert_allclose(mc.G, pri.G, rtol=0.03, atol=0.03 * np.abs(pri.G).max())


def test_singular_data_still_give_a_finite_transform(rng):
    """Constant features (digital silence after CMVN) make every data G_i singular; the prior
    keeps the estimate finite and the auxiliary finite."""
    means, variances = _gaussians(rng, 4, 3)
    X = np.zeros((500, 3))
    gamma = np.full((500, 4), 0.25)
    st = fm.fmllr_stats(X, gamma, means, variances) + fm.prior_stats(
        np.ones(4), means, variances, 50.0)
    for mode in ("full", "diag", "bias"):
        W, hist = fm.estimate_fmllr(st, mode=mode)
        assert np.all(np.isfinite(W)) and np.isfinite(hist[-1])


def test_the_family_follows_the_occupancy():
    cfg = fm.FmllrConfig()
    assert [cfg.mode_for(t) for t in (5, 8, 31, 32, 159, 160, 5000)] == [
        "none", "bias", "bias", "diag", "diag", "full", "full"]
    with pytest.raises(ParameterError):
        fm.FmllrConfig(min_frames_full=10, min_frames_diag=20)
    with pytest.raises(ParameterError):
        fm.FmllrConfig(prior_frames=0)


# -- on a phone DBN set: decode -> estimate -> decode ------------------------------------------


@pytest.fixture(scope="module")
def shipped():
    from corpus_helpers import REPO

    from talkface.model import TalkingFaceModel

    path = REPO / "data" / "models" / "chmm-3x3-a1"
    if not (path / "model.json").is_file():
        pytest.skip("the shipped model is not present")
    return TalkingFaceModel.load(path).dbn


def _sample_sentence(dbn, rng, phones, frames_per_state=6):
    """Audio frames drawn from the DBN's audio Gaussians along a left-to-right alignment."""
    ids = dbn.phone_ids(phones)
    Na = dbn.topology.n_audio
    rows = []
    for p in ids:
        for i in range(Na):
            n = int(rng.integers(frames_per_state - 2, frames_per_state + 3))
            mu, var = dbn.means_a[p, i], dbn.vars_a[p, i]
            rows.append(mu + rng.normal(size=(n, mu.size)) * np.sqrt(var))
    return np.vstack(rows)


def test_passes_raise_the_decode_likelihood(shipped, rng):
    dbn = shipped
    phones = [dbn.phones[k % len(dbn.phones)] for k in range(3, 3 + 14)]
    X = _sample_sentence(dbn, rng, phones)
    D = X.shape[1]
    M = np.eye(D) * 1.3 + 0.1 * rng.normal(size=(D, D))
    Y = X @ M.T + 0.4
    res = fm.adapt_features(dbn, Y, phones, fm.FmllrConfig(passes=3))
    assert res.mode == "full" and len(res.log_likelihoods) == 4
    objs = np.array(res.objectives)
    assert np.all(np.diff(objs) >= -1e-9 * np.abs(objs[1:]))
    assert min(res.log_likelihoods[1:]) >= res.log_likelihoods[0]
    # the reported likelihood is log p(A y + b | model) + T log|det A|, recomputed here
    ll = dbn.log_likelihood(fm.apply_transform(Y, res.transform), phones) + len(Y) * np.log(
        abs(np.linalg.det(res.transform[:, :-1])))
    assert res.log_likelihoods[-1] == pytest.approx(ll, rel=1e-9)
    np.testing.assert_allclose(res.features, fm.apply_transform(Y, res.transform))
    # the distortion is (largely) undone: the adapted features are nearer the samples
    assert np.abs(res.features - X).mean() < 0.5 * np.abs(Y - X).mean()
    # deterministic
    again = fm.adapt_features(dbn, Y, phones, fm.FmllrConfig(passes=3))
    np.testing.assert_array_equal(again.transform, res.transform)


@pytest.mark.parametrize("T, mode", [(5, "none"), (20, "bias"), (60, "diag")])
def test_short_utterances_get_the_smaller_families(shipped, rng, T, mode):
    dbn = shipped
    phones = [dbn.phones[1]]
    X = rng.normal(size=(T, dbn.dims[0]))
    res = fm.adapt_features(dbn, X, phones)
    assert res.mode == mode
    assert np.all(np.isfinite(res.features))
    if mode == "none":
        assert res.reason and res.features is X
    else:
        assert res.log_likelihoods[-1] >= res.log_likelihoods[0]


def test_silence_and_noise_give_finite_features(shipped, rng):
    dbn = shipped
    phones = [dbn.phones[0], dbn.phones[5], dbn.phones[0]]
    D = dbn.dims[0]
    for X in (np.zeros((1200, D)), np.full((40, D), 3.0), 50.0 * rng.normal(size=(400, D))):
        res = fm.adapt_features(dbn, X, phones)
        assert np.all(np.isfinite(res.features)) and np.all(np.isfinite(res.transform))


def test_passes_on_real_revoiced_speech(shipped):
    """A held-out sentence of the built-in corpus re-voiced (formants x 0.85): the penalised
    objective never falls over passes and every pass's likelihood is above the unadapted one,
    recomputed from the transformed features and the Jacobian."""
    from corpus_helpers import REPO

    from talkface.audio import load_audio
    from talkface.corpus import load_corpus
    from talkface.corpus.formats import read_labels
    from talkface.features.acoustic import acoustic_features, default_n_frames
    from talkface.features.normalise import cmvn
    from talkface.features.perturb import revoice
    from talkface.features.pipeline import frame_segments

    corpus = load_corpus(REPO / "data" / "vtl-de")
    utt = corpus.utterances[-1]  # held out of the shipped model (its last 8)
    y, sr = load_audio(utt.audio)
    z = revoice(y, sr, formant_ratio=0.85, f0_hz=150.0, random_state=3)
    T = default_n_frames(len(z), sr)
    X = cmvn(acoustic_features(z, sr, n_frames=T)["lpcc"])
    phones = [p for p, _, _ in frame_segments(read_labels(utt.labels), T)]
    res = fm.adapt_features(shipped, X, phones, fm.FmllrConfig(passes=3))
    assert res.mode == "full" and len(res.objectives) >= 2
    objs = np.array(res.objectives)
    assert np.all(np.diff(objs) >= -1e-9 * np.abs(objs[1:]))
    assert min(res.log_likelihoods[1:]) > res.log_likelihoods[0]
    A = res.transform[:, :-1]
    ll = shipped.log_likelihood(fm.apply_transform(X, res.transform), phones) + T * np.log(
        abs(np.linalg.det(A)))
    assert res.log_likelihoods[-1] == pytest.approx(ll, rel=1e-9)

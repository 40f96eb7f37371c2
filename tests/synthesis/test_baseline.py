"""The per-phone regression baseline."""

from __future__ import annotations

import numpy as np
import pytest

from talkface.errors import ModelFormatError, NotFittedError
from talkface.synthesis.baseline import PhoneRegression


def _data(rng, n_utt=4, T=80):
    W = {"a": rng.normal(size=(18, 6)), "b": rng.normal(size=(18, 6))}
    lsps, ys, segs = [], [], []
    for _ in range(n_utt):
        x = rng.normal(size=(T, 17))
        s = [("a", 0, 30), ("b", 30, T)]
        y = np.empty((T, 6))
        for p, a, b in s:
            y[a:b] = np.hstack([x[a:b], np.ones((b - a, 1))]) @ W[p]
        lsps.append(x)
        ys.append(y)
        segs.append(s)
    return W, lsps, ys, segs


def test_recovers_per_phone_maps_without_ridge(rng):
    W, lsps, ys, segs = _data(rng)
    reg = PhoneRegression(ridge=0.0).fit(lsps, ys, segs)
    for p in W:
        np.testing.assert_allclose(reg.coef_[p], W[p], atol=1e-8)
    x = rng.normal(size=(50, 17))
    pred = reg.predict(x, [("a", 0, 20), ("b", 20, 50)])
    np.testing.assert_allclose(pred[:20], np.hstack([x[:20], np.ones((20, 1))]) @ W["a"],
                               atol=1e-8)


def test_ridge_pulls_rare_phones_to_the_global_map(rng):
    W, lsps, ys, segs = _data(rng)
    segs[0] = [("a", 0, 30), ("rare", 30, 33), ("b", 33, 80)]
    reg = PhoneRegression(ridge=1e6).fit(lsps, ys, segs)
    np.testing.assert_allclose(reg.coef_["rare"], reg.global_, atol=1e-3)
    # unknown phones at prediction use the global map
    x = rng.normal(size=(10, 17))
    np.testing.assert_allclose(reg.predict(x, [("zz", 0, 10)]),
                               np.hstack([x, np.ones((10, 1))]) @ reg.global_)


def test_global_map_is_least_squares(rng):
    _, lsps, ys, segs = _data(rng)
    reg = PhoneRegression().fit(lsps, ys, segs)
    X = np.hstack([np.vstack(lsps), np.ones((sum(len(x) for x in lsps), 1))])
    np.testing.assert_allclose(reg.global_, np.linalg.lstsq(X, np.vstack(ys), rcond=None)[0])


def test_save_load_and_errors(rng, tmp_path):
    _, lsps, ys, segs = _data(rng)
    with pytest.raises(NotFittedError):
        PhoneRegression().predict(lsps[0], segs[0])
    reg = PhoneRegression().fit(lsps, ys, segs)
    reg.save(tmp_path / "b.npz")
    back = PhoneRegression.load(tmp_path / "b.npz")
    np.testing.assert_array_equal(back.predict(lsps[0], segs[0]), reg.predict(lsps[0], segs[0]))
    raw = bytearray((tmp_path / "b.npz").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (tmp_path / "c.npz").write_bytes(bytes(raw))
    with pytest.raises(ModelFormatError):
        PhoneRegression.load(tmp_path / "c.npz")

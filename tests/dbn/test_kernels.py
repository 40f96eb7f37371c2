"""The scaled forward pass's vectorised exp against the C library's (``math.exp``)."""

from __future__ import annotations

import math

import numpy as np

from talkface.dbn import kernels

ULP = np.finfo(np.float64).eps  # 2.2e-16, the spacing of doubles in [1, 2)


def _reference(x: np.ndarray) -> np.ndarray:
    return np.array([math.exp(v) if v == v else math.nan for v in x])


def test_exp_is_within_two_ulp_of_the_c_library_over_its_range(rng):
    # Uniform over the whole range the forward pass feeds it (values shifted by their maxima),
    # dense near 0 (most of a frame's states) and around the multiples of ln 2 / 2 where the
    # range reduction changes k.
    half_ln2 = math.log(2.0) / 2
    x = np.concatenate([
        -rng.uniform(0.0, 708.0, 200_000),
        -rng.exponential(1.0, 100_000),
        -(np.arange(1, 2000) * half_ln2)[:, None] + rng.uniform(-1e-9, 1e-9, (1999, 20)),
    ], axis=None)
    x = x[x > -708.0]
    got = kernels.exp_nonpositive(x)
    ref = _reference(x)
    rel = np.abs(got - ref) / ref
    assert rel.max() <= 2 * ULP, (x[np.argmax(rel)], rel.max() / ULP)


def test_exp_edges():
    x = np.array([0.0, -0.0, -5e-324, -1e-300, -1e-17, -707.999, -708.0, -708.5, -745.2, -1e6,
                  -np.inf, np.nan])
    got = kernels.exp_nonpositive(x)
    assert got[0] == 1.0 and got[1] == 1.0 and got[2] == 1.0 and got[3] == 1.0
    assert got[4] == math.exp(-1e-17)
    assert abs(got[5] / math.exp(-707.999) - 1.0) <= 2 * ULP
    # At and below -708 e^x is (nearly) not a normal double: exactly 0, never a denormal
    # (the scaled pass records such a state as a drop event from its log value).
    assert np.all(got[6:11] == 0.0)
    assert math.isnan(got[11])


def test_the_forward_pass_stores_every_window_states_shifted_joint_emission(rng):
    """``B[t, s] = exp(la[t, acol[s]] + lv[t, vcol[s]] - shift[t])`` for every joint state of
    every frame's window, kept or dropped (the check bounds what the dropped ones carried from
    these values): the forward exponentiates the window's range of chain positions once per
    frame, and a range too short would leave stale values behind."""
    from oracles import random_model  # tests/oracles.py

    from talkface.dbn import decoding

    for kind, n, k in (("chmm", (3, 3), 2), ("chmm", (3, 3), 1), ("phmm", (3, 3), 2),
                       ("chmm", (2, 4), 2)):
        model = random_model(kind, ("a", "b", "c"), n, k, rng=rng)
        phones = list(rng.choice(model.phones, size=10))
        sa = model.sentence_arrays(phones)
        sen = sa.sentence
        T, S = 80, sa.n_states
        # Flat tables with a mild spread: the forward mass spreads over wide windows whose
        # top states (mid-phone, not all visual positions below them) still carry mass.
        la = rng.normal(0.0, 0.5, size=(T, sen.audio_states.size))
        lv = rng.normal(0.0, 0.5, size=(T, sen.visual_states.size))
        ws = decoding.Workspace()
        status, _ = decoding.run_scaled(sa, ws, la, lv, check=True, backward=False)
        assert status == kernels.OK
        B = ws.get("B", (T, S))
        lo, hi = ws.get("lo", (T,), dtype=np.int64), ws.get("hi", (T,), dtype=np.int64)
        shift = ws.get("shift", (T,))
        dmax = int(sen.offsets[-1])
        checked = 0
        for t in range(1, T):
            s = np.arange(lo[t - 1], min(S - 1, hi[t - 1] + dmax) + 1)
            want = np.exp(np.minimum(la[t, sen.audio_col[s]] + lv[t, sen.visual_col[s]]
                                     - shift[t], 700.0))
            np.testing.assert_allclose(B[t, s], want, rtol=1e-12, atol=0)
            checked += s.size
        assert checked > 10 * T


def test_a_logged_drop_share_survives_its_record():
    """Drop events keep a share as the share (> 0) or as its log (<= 0); a share above 1 known
    by its log must come back as that log (or inf), never as the log of a number below 1."""
    for lx in (-1e6, -700.5, -1e-12, 0.0):
        assert kernels.event_log_of_record(lx) == lx
    for lx in (1e-9, 0.7, 42.0, 700.0):
        assert abs(kernels.event_log_of_record(lx) - lx) <= 1e-12 * max(1.0, lx)
    for lx in (709.0, 1e4, np.inf):
        assert kernels.event_log_of_record(lx) == np.inf

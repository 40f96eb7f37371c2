"""The training E-step's fused kernel against the log-domain forward-backward.

``estep_chunk`` runs the safe scaled kernel with the Gaussian moments accumulated inside the
backward pass over the active windows; the reference here is independent of that: the
log-domain kernel (``force_log``) gives the chain-state posteriors as (T, S) tables, and the
moments are their matrix products with ``[x*x, x]``.
"""

from __future__ import annotations

import numpy as np
import pytest
from oracles import put_outlier_frame, random_model, sample_utterance

from talkface.dbn import decoding
from talkface.dbn.emissions import augment
from talkface.dbn.training import estep_chunk


def _payload(model, weights):
    topo = model.topology
    return {"n_audio": topo.n_audio, "n_visual": topo.n_visual, "max_async": topo.max_async,
            "weights": weights, "means_a": model.means_a, "vars_a": model.vars_a,
            "means_v": model.means_v, "vars_v": model.vars_v, "arc_p": model.arc_p}


def _reference(model, utts, weights):
    """Sums over utterances of the log-domain E-step statistics (moments by matrix products)."""
    P, Na, Nv = len(model.phones), model.topology.n_audio, model.topology.n_visual
    Da, Dv = model.dims
    ref = {"log_prob": 0.0, "arcs": np.zeros(model.arc_p.size),
           "occ_a": np.zeros(P * Na), "mom_a": np.zeros((P * Na, 2 * Da)),
           "occ_v": np.zeros(P * Nv), "mom_v": np.zeros((P * Nv, 2 * Dv))}
    for audio, visual, phones in utts:
        sen = model.sentence(phones)
        sa = model.sentence_arrays(phones)
        la, lv = model.emission_tables(sen, audio, visual)  # the model's weights are 1
        la, lv = la * weights[0], lv * weights[1]
        res = decoding.forward_backward(sa, la, lv, n_flat_arcs=model.arc_p.size,
                                        store_gamma=False, accumulate=True, force_log=True)
        ref["log_prob"] += res.log_prob
        ref["arcs"] += res.arc_counts
        for key, occ, x, states in (("a", res.occ_a, audio, sen.audio_states),
                                    ("v", res.occ_v, visual, sen.visual_states)):
            np.add.at(ref["occ_" + key], states, occ.sum(axis=0))
            np.add.at(ref["mom_" + key], states, occ.T @ augment(x))
    return ref


def _utterances(model, rng, n, outlier=False):
    utts = []
    for i in range(n):
        phones = list(rng.choice(model.phones, size=12 if outlier and i == 0 else
                                 int(rng.integers(3, 9))))
        audio, visual, path, _ = sample_utterance(model, phones, rng)
        if outlier and i == 0:
            put_outlier_frame(model, phones, audio, visual, path)
        utts.append((audio, visual, phones))
    return utts


@pytest.mark.parametrize(("kind", "weights", "outlier"), [
    ("chmm", (1.0, 1.0), False),
    ("phmm", (0.7, 1.3), False),
    ("chmm", (1.0, 0.0), False),
    ("chmm", (1.0, 1.0), True),
])
def test_estep_statistics_equal_the_log_domain_ones(kind, weights, outlier):
    rng = np.random.default_rng(8 if outlier else 31)  # 8: test_stability's outlier case
    sharp = {"spread": 1.0, "var_range": (0.01, 0.02)} if outlier else {}
    model = random_model(kind, ("a", "b", "c", "d"), (3, 3), 2 if not outlier else 1,
                         dims=(15, 20) if outlier else (4, 5), rng=rng, **sharp)
    utts = _utterances(model, rng, 6, outlier)
    ids = {p: i for i, p in enumerate(model.phones)}
    items = [(i, a, v, np.array([ids[p] for p in ph])) for i, (a, v, ph) in enumerate(utts)]
    if outlier:  # the case this parametrisation is for: the scaled answer fails its checks
        sen, sa = model.sentence(utts[0][2]), model.sentence_arrays(utts[0][2])
        la, lv = model.emission_tables(sen, utts[0][0], utts[0][1])
        assert decoding.forward_backward(sa, la, lv).log_domain
    st = estep_chunk(_payload(model, weights), items, "bw")
    ref = _reference(model, utts, weights)
    assert st.n_items == len(utts) and not st.failed
    assert st.log_prob == pytest.approx(ref["log_prob"], rel=1e-11)
    np.testing.assert_allclose(st.arcs, ref["arcs"], rtol=1e-9, atol=1e-9)
    Da, Dv = model.dims
    streams = [("a", Da)] + ([("v", Dv)] if weights[1] else [])
    for key, D in streams:
        occ = getattr(st, "occ_" + key)
        np.testing.assert_allclose(occ, ref["occ_" + key], rtol=1e-9, atol=1e-9)
        mom = ref["mom_" + key]
        scale = np.abs(mom).max()
        np.testing.assert_allclose(getattr(st, "sxx_" + key), mom[:, :D], rtol=1e-9,
                                   atol=1e-11 * scale)
        np.testing.assert_allclose(getattr(st, "sx_" + key), mom[:, D:], rtol=1e-9,
                                   atol=1e-11 * scale)
    if not weights[1]:  # a stream with weight 0 contributes no moments at all
        assert not st.occ_v.any() and not st.sx_v.any() and not st.sxx_v.any()

"""Properties of the committed built-in corpus (data/vtl-de) that the generator promises."""

from __future__ import annotations

import json

import numpy as np
import pytest
from corpus_helpers import builtin_or_skip

from talkface.corpus import load_corpus


@pytest.fixture(scope="module")
def sample():
    root = builtin_or_skip()
    corpus = load_corpus(root)
    utts = corpus.utterances[::16]  # 20 utterances spread over the corpus
    out = []
    for u in utts:
        info = json.loads((root / "truth" / f"{u.id}.json").read_text())
        out.append((u, info, u.truth_markers(), u.markers()))
    return corpus, out


def test_lip_opening_follows_vtl_lip_distance(sample):
    corpus, items = sample
    labels = corpus.spec.markers
    ul, ll = labels.index("UL"), labels.index("LL")
    for _, info, truth, _ in items:
        height = np.linalg.norm(truth.points[:, ul] - truth.points[:, ll], axis=1)
        ld = np.array(info["ld_cm"]) * 10.0
        assert len(ld) == truth.n_frames
        assert np.corrcoef(height, ld)[0, 1] > 0.97


def test_bilabial_closures_fall_at_p_b_m(sample):
    """Inside /p b m/ labels the lips (nearly) close; mid-way through open vowels they do not
    (at a vowel's edges the lips may already be closing for a neighbouring bilabial)."""
    _, items = sample
    closed, vowel_open = [], []
    for _, info, _, _ in items:
        ld = np.array(info["ld_cm"]) * 10.0
        b = np.array(info["label_bounds_s"])
        for i, p in enumerate(info["phones"]):
            k0, k1 = int(np.ceil(b[i] * 120)), int(np.floor(b[i + 1] * 120)) + 1
            if k1 <= k0:
                continue
            if p in ("p", "b", "m"):
                closed.append(ld[k0:k1].min() <= 1.0)
            elif p in ("a", "a:"):  # open vowels: the lips are open in the middle of the vowel
                vowel_open.append(ld[(k0 + k1 - 1) // 2] > 1.0)
    assert len(closed) > 20
    assert np.mean(closed) > 0.85
    assert np.mean(vowel_open) > 0.95


def test_clean_truth_is_stored_beside_the_recording(sample):
    corpus, items = sample
    refs = [corpus.spec.markers.index(m) for m in corpus.spec.roles["head_reference"]]
    for _, info, truth, rec in items:
        assert truth.labels == rec.labels and truth.n_frames == rec.n_frames
        assert not np.isnan(truth.points).any()
        n_gap = sum(g["frames"] for g in info["recording"]["gaps"])
        assert np.isnan(rec.points).any(axis=2).sum() == n_gap
        # recorded = rigid head motion of the truth + jitter: on a frame without gaps the best
        # rigid fit of truth to recording leaves only the jitter (0.1-0.3 mm per coordinate)
        ok = np.flatnonzero(~np.isnan(rec.points).any(axis=(1, 2)))
        k = ok[len(ok) // 2]
        a, b = truth.points[k], rec.points[k]
        ca, cb = a.mean(0), b.mean(0)
        u_, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
        d = np.sign(np.linalg.det(vt.T @ u_.T))
        r = vt.T @ np.diag([1, 1, d]) @ u_.T
        resid = b - (cb + (a - ca) @ r.T)
        assert np.sqrt(np.mean(resid ** 2)) < 0.45
        assert np.abs(b - a).max() > 5.0  # the head really is somewhere else in the lab
        assert len(refs) >= 3


def test_lip_lead_varies(sample):
    _, items = sample
    leads = np.concatenate([info["bilabial_leads_s"] for _, info, _, _ in items])
    assert len(leads) > 20
    spread = np.percentile(leads, 90) - np.percentile(leads, 10)
    assert spread >= 0.025

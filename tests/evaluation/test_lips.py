"""Figure 4's lip measures (talkface.evaluation.lips), against distances computed by hand."""

from __future__ import annotations

import numpy as np
from matplotlib.image import imread

from talkface.evaluation.lips import lip_curves, plot_lip_curves

LABELS = ["UL", "LL", "LCL", "LCR", "CH"]
ROLES = {"lip_width_pair": ["LCL", "LCR"], "lip_height_pair": ["UL", "LL"]}


def test_lip_curves_are_the_pair_distances(rng):
    x = rng.normal(0.0, 10.0, (7, 5, 3))
    w, h = lip_curves(x, LABELS, ROLES)
    for t in range(7):
        assert w[t] == np.sqrt(np.sum((x[t, 2] - x[t, 3]) ** 2))
        assert h[t] == np.sqrt(np.sum((x[t, 0] - x[t, 1]) ** 2))
    # the order of the marker axis follows the labels, not the roles
    perm = [4, 3, 2, 1, 0]
    w2, h2 = lip_curves(x[:, perm], [LABELS[i] for i in perm], ROLES)
    np.testing.assert_array_equal(w2, w)
    np.testing.assert_array_equal(h2, h)


def test_lip_curves_without_the_pairs_is_none(rng):
    x = rng.normal(size=(3, 5, 3))
    assert lip_curves(x, LABELS, {"lip_width_pair": ["LCL", "LCR"]}) is None
    assert lip_curves(x[:, :3], LABELS[:3], ROLES) is None  # LCR not in this marker set


def test_plot_lip_curves_writes_a_png(tmp_path, rng):
    t = np.arange(240) / 120.0
    rec = (40 + np.sin(2 * np.pi * t), 5 + 3 * np.abs(np.sin(2 * np.pi * 2 * t)))
    syn = {"synthesised": (rec[0] + 0.5, rec[1] * 0.8)}
    path = plot_lip_curves(tmp_path / "fig4.png", rec, syn, title="test")
    image = imread(path)
    assert image.shape[0] > 300 and image.shape[1] > 600
    assert image[..., :3].std() > 0.05  # not a blank canvas
    assert [p.name for p in tmp_path.iterdir()] == ["fig4.png"]  # no temporary left

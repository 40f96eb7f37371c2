"""Tests of the corpus generator's own pieces (GPL-3.0 side; run by talkface's test command)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

vtl = pytest.importorskip("vocaltractlab_cython")
sys.path.insert(0, str(Path(__file__).resolve().parent))

from face import (  # noqa: E402
    LOWER_LIP,
    MARKERS,
    UPPER_LIP,
    jaw_transform,
    markers_from_state,
    standard_state,
)
from phonology import INVENTORY, SentenceMaker, to_vtl_segments  # noqa: E402
from score import TimingConfig, _boundaries, adjust_labels, closures, edit_score  # noqa: E402

LOWER_TEETH = 1


@pytest.mark.parametrize("ja,jx", [(-2.0, 0.0), (-6.0, -0.3), (-4.5, -0.1), (0.0, -0.4)])
def test_jaw_transform_is_vtls(ja, jx):
    """Jaw-carried markers move exactly as VTL's own lower-teeth surface."""
    s = standard_state()
    s[3], s[2] = 0.0, 0.0
    rest = vtl.get_surface_vertices(s, LOWER_TEETH).reshape(-1, 3)
    s[3], s[2] = ja, jx
    moved = vtl.get_surface_vertices(s, LOWER_TEETH).reshape(-1, 3)
    np.testing.assert_allclose(jaw_transform(rest, ja, jx), moved, atol=1e-9)


def test_lip_markers_are_vtl_vertices():
    s = standard_state()
    m = markers_from_state(s)
    up, lo = vtl.get_surface_vertices(s, UPPER_LIP), vtl.get_surface_vertices(s, LOWER_LIP)
    np.testing.assert_allclose(m[MARKERS.index("UL")], up[8, 6])
    np.testing.assert_allclose(m[MARKERS.index("LL")], lo[8, 6])
    # lip height follows VTL's lip distance LD (point 4 is the lip edge): one to one over the
    # speech range, monotonic beyond it (VTL bends the lips at wide openings)
    heights = []
    for ld in (0.0, 0.3, 0.8, 1.2, 1.5, 2.0):
        s[5] = ld
        up, lo = vtl.get_surface_vertices(s, UPPER_LIP), vtl.get_surface_vertices(s, LOWER_LIP)
        heights.append(up[8, 4, 1] - lo[8, 4, 1])
    np.testing.assert_allclose(heights[:3], [0.0, 0.3, 0.8], atol=1e-3)
    assert np.all(np.diff(heights) > 0)


def _plain_score(tmp_path, seed=0):
    segs = SentenceMaker(np.random.default_rng(seed)).sentence(2.0)
    (tmp_path / "s.seg").write_text(to_vtl_segments(segs))
    vtl.phoneme_file_to_gesture_file(str(tmp_path / "s.seg"), str(tmp_path / "p.ges"))
    return (tmp_path / "p.ges").read_text(), segs


def test_edit_score_keeps_tier_lengths_and_synthesises(tmp_path):
    import xml.etree.ElementTree as ET

    plain, _ = _plain_score(tmp_path)
    edited, record = edit_score(plain, np.random.default_rng(3), TimingConfig())
    assert record["lip_shift_s"] != 0.0
    for a, b in zip(ET.fromstring(plain).findall("gesture_sequence"),
                    ET.fromstring(edited).findall("gesture_sequence"), strict=True):
        if len(a.findall("gesture")):
            ba, bb = _boundaries(a), _boundaries(b)
            assert bb[-1] == pytest.approx(ba[-1], abs=1e-5)
            assert np.all(np.diff(bb) > 0)
    (tmp_path / "e.ges").write_text(edited)
    vtl.gesture_file_to_motor_file(str(tmp_path / "e.ges"), str(tmp_path / "e.tract"))
    unchanged, _ = edit_score(plain, np.random.default_rng(3), TimingConfig(enabled=False))
    assert unchanged == plain


def test_closures_and_label_adjustment():
    rate = 100.0
    ld = np.ones(100)
    ld[40:50] = -0.1
    assert closures(ld, rate) == [(0.40, 0.50)]
    ld2 = np.ones(100)
    ld2[37:49] = -0.1  # the edited closure starts 30 ms earlier and ends 10 ms earlier
    phones = ["a", "b", "a"]
    bounds = np.array([0.0, 0.39, 0.55, 1.0])
    new = adjust_labels(phones, bounds, ld, ld2, rate, [], [])
    np.testing.assert_allclose(new, [0.0, 0.36, 0.54, 1.0])


def test_inventory_is_accepted_by_vtl(tmp_path):
    """Every phone of the inventory yields gestures (VTL drops unknown symbols silently)."""
    for p in INVENTORY:
        (tmp_path / "s.seg").write_text(f"name = ; duration_s = 0.1;\nname = {p}; "
                                        "duration_s = 0.12;\nname = ; duration_s = 0.1;\n")
        vtl.phoneme_file_to_gesture_file(str(tmp_path / "s.seg"), str(tmp_path / "p.ges"))
        xml = (tmp_path / "p.ges").read_text()
        assert 'neutral="0"' in xml.split("f0-gestures")[0], p


@pytest.mark.parametrize("kind", ["white", "pink", "babble"])
def test_noise_is_mixed_at_the_requested_snr(tmp_path, kind):
    import soundfile as sf

    from generate import SR, add_noise

    rng = np.random.default_rng(0)
    ids = [f"utt{k:04d}" for k in range(1, 6)]
    (tmp_path / "truth").mkdir()
    clean = {}
    for uid in ids:
        t = np.arange(SR // 2) / SR
        y = 0.3 * np.sin(2 * np.pi * rng.uniform(100, 300) * t) * np.hanning(len(t))
        sf.write(str(tmp_path / f"{uid}.flac"), y, SR, subtype="PCM_16")
        clean[uid] = sf.read(str(tmp_path / f"{uid}.flac"))[0]
    add_noise(tmp_path, ids, kind, 10.0, seed=1)
    for uid in ids:
        mixed = sf.read(str(tmp_path / f"{uid}.flac"))[0]
        np.testing.assert_array_equal(sf.read(str(tmp_path / "truth" / f"{uid}.flac"))[0],
                                      clean[uid])
        noise = mixed - clean[uid]
        snr = 10 * np.log10(np.mean(clean[uid] ** 2) / np.mean(noise ** 2))
        assert abs(snr - 10.0) < 0.3, (kind, snr)

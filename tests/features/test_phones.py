"""English phones (pocketsphinx) and the ARPAbet / IPA maps, against independent references:
the CMU dictionary's own phone set, the built-in corpus's inventory, hand-placed boundaries of
real recordings (CMU ARCTIC fixture, ../shared/realdata)."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from talkface.audio import load_audio
from talkface.corpus.formats import Segment, read_labels
from talkface.errors import DataError
from talkface.evaluation.phones import boundary_errors, matched_pairs, phone_error_rate
from talkface.features.phones import (
    PhoneMap,
    align_english,
    map_segments,
    recognize_english,
    transcript_words,
)

REPO = Path(__file__).resolve().parents[2]
INVENTORY = tomllib.loads((REPO / "data" / "vtl-de" / "corpus.toml").read_text())["phones"][
    "inventory"]
ARCTIC = REPO / "tests" / "fixtures" / "arctic"
ARCTIC_TEXT = "He turned sharply, and faced Gregson across the table."
# MFA's english_mfa (IPA) phone set, v2 (as listed in its model card)
MFA_ENGLISH_IPA = (
    "aj aw b bʲ c cʰ cʷ d dʒ dʲ d̪ ej f fʲ fʷ h i iː j k kʰ kʷ l m mʲ m̩ n n̩ ow p pʰ pʲ pʷ s t tʃ "
    "tʰ tʲ tʷ t̪ v vʲ vʷ w z æ ç ð ŋ ɐ ɑ ɑː ɒ ɒː ɔj ə əw ɚ ɛ ɛː ɜ ɜː ɝ ɟ ɟʷ ɡ ɪ ɫ ɫ̩ ɱ ɲ ɹ ɾ "
    "ɾʲ ʃ ʉ ʉː ʊ ʎ ʒ ʔ θ").split()


def cmudict_phones() -> set[str]:
    """Every phone the CMU dictionary shipped in the pocketsphinx wheel uses."""
    from pocketsphinx import get_model_path

    phones = set()
    with open(Path(get_model_path()) / "en-us" / "cmudict-en-us.dict", encoding="utf-8") as f:
        for line in f:
            phones.update(line.split()[1:])
    return phones


def test_arpabet_map_covers_every_cmu_dictionary_phone():
    arpabet = PhoneMap.arpabet()
    phones = cmudict_phones()
    assert len(phones) == 39  # the dictionary's own count, no stress marks in this copy
    assert all(arpabet.lookup(p) in INVENTORY for p in phones)
    for p in phones:  # the stressed forms of the vowels, and ARCTIC's lower case
        for form in (p, p.lower(), p + "1", p.lower() + "0"):
            assert arpabet.lookup(form) in INVENTORY, form
    # what makes ARPAbet unlike SAMPA: ARPAbet S is s, SH is the model's S
    assert arpabet.lookup("S") == "s" and arpabet.lookup("SH") == "S"
    assert arpabet.lookup("AH0") == "@" and arpabet.lookup("AH1") == "a"


def test_ipa_map_covers_mfa_english_and_every_model_phone():
    ipa = PhoneMap.ipa()
    assert {v for v in ipa.table.values()} <= set(INVENTORY)
    unmapped = [p for p in MFA_ENGLISH_IPA if ipa.lookup(p) is None]
    assert unmapped == []
    # the model's own phones written in IPA reach every one of them
    assert ipa.targets() == set(INVENTORY) - {"sil"}
    # diacritics and ties of other transcribers
    for label, phone in (("t͡ʃ", "S"), ("tʰ", "t"), ("ɡ", "g"), ("aɪ̯", "aI"), ("ˈa", "a"),
                         ("iː", "i:"), ("i", "i:"), ("ɪ", "I"), ("ʁ", "R"), ("ɔʏ", "OY")):
        assert ipa.lookup(label) == phone, label


def test_labels_pick_the_map_that_covers_them():
    segs = [Segment(lab, i * 0.1, (i + 1) * 0.1) for i, lab in enumerate(
        ["", "HH", "AH0", "L", "OW1", "sp"])]
    out, used = map_segments(segs, INVENTORY)
    assert used == "ARPAbet" and [s.label for s in out] == ["sil", "h", "@", "l", "o:", "sil"]
    assert [(s.start, s.end) for s in out] == [(s.start, s.end) for s in segs]
    ipa = [Segment(lab, i * 0.1, (i + 1) * 0.1) for i, lab in enumerate(["h", "ə", "ɫ", "oʊ"])]
    assert [s.label for s in map_segments(ipa, INVENTORY)[0]] == ["h", "@", "l", "o:"]
    # labels already in the model's set are kept, and a user's map wins over the shipped ones
    same = [Segment("S", 0, 1), Segment("a:", 1, 2)]
    assert map_segments(same, INVENTORY) == (same, "")
    out, used = map_segments(segs, INVENTORY, user_map={"OW1": "O"})
    assert [s.label for s in out][4] == "O" and used == "ARPAbet"


def test_uncovered_labels_are_each_named():
    segs = [Segment(lab, i, i + 1.0) for i, lab in enumerate(["B", "AA1", "PT", "QQ"])]
    with pytest.raises(DataError) as e:
        map_segments(segs, INVENTORY, source="x.TextGrid")
    msg = str(e.value)
    assert "x.TextGrid" in msg and "PT QQ" in msg and "ARPAbet" in msg and "AA1" not in msg
    # a model whose phones are not the maps' targets gets no silent mapping
    with pytest.raises(DataError):
        map_segments(segs[:2], ["b", "aa", "sil"])


def test_mfa_style_and_hand_labelled_textgrids_map(realdata_dir):
    for name in ("mary.TextGrid", "mary_longfile.TextGrid"):
        out, used = map_segments(read_labels(realdata_dir / "speech" / name), INVENTORY)
        assert used == "IPA"
        assert [s.label for s in out if s.label != "sil"] == \
            "m @ R i: R o: l d s @ b 9 R l".split()


def test_transcript_words():
    assert transcript_words("He turned — sharply, and faced Gregson's “table”.") == \
        ["he", "turned", "sharply", "and", "faced", "gregson's", "table"]


def arctic():
    y, sr = load_audio(ARCTIC / "arctic_a0009.wav")
    ref = map_segments(read_labels(ARCTIC / "arctic_a0009_phone.lab"), INVENTORY)[0]
    return y, sr, ref


def test_alignment_meets_the_hand_placed_arctic_boundaries():
    y, sr, ref = arctic()
    got = align_english(y, sr, ARCTIC_TEXT)
    assert got[0].start == 0 and abs(got[-1].end - len(y) / sr) < 1e-9
    assert all(a.end == b.start for a, b in zip(got, got[1:], strict=False))
    mapped = map_segments(got, INVENTORY, maps=[PhoneMap.arpabet()])[0]
    errors, n = phone_error_rate(ref, mapped)
    assert errors <= 0.05 * n  # the dictionary's pronunciations are the labeller's (0 here)
    dt = boundary_errors(ref, mapped)
    assert len(dt) >= 0.9 * n
    # tolerance: 20 ms, the usual agreement of two human labellers on phone boundaries;
    # measured 10 ms median, 74 % within 20 ms
    assert np.median(dt) <= 0.020 and np.mean(dt <= 0.020) >= 0.6


def test_alignment_meets_the_hand_placed_bobby_boundaries(realdata_dir):
    ref = map_segments(read_labels(realdata_dir / "speech" / "bobby_phones.TextGrid"), INVENTORY,
                       user_map={"PT": "t"})[0]
    for wav in ("bobby.wav", "bobby_32bit_48khz.wav"):
        y, sr = load_audio(realdata_dir / "speech" / wav)
        got = map_segments(align_english(y, sr, "Bobby ripped the ledger"), INVENTORY)[0]
        dt = boundary_errors(ref, got)
        assert len(dt) >= 12 and np.median(dt) <= 0.020  # measured 10.8 ms


def test_allphone_recognition_of_an_unseen_english_voice():
    y, sr, ref = arctic()
    got = recognize_english(y, sr)
    assert got[0].start == 0 and abs(got[-1].end - len(y) / sr) < 1e-9
    assert all(PhoneMap.arpabet().lookup(s.label) is not None or s.label == "sil" for s in got)
    errors, n = phone_error_rate(ref, map_segments(got, INVENTORY)[0])
    assert errors <= 0.5 * n  # measured 15 / 38; the model's phone loop gets 36 / 38 wrong


def test_alignment_rejects_words_outside_the_dictionary_and_empty_text():
    y, sr, _ = arctic()
    with pytest.raises(DataError, match="not in the CMU pronouncing dictionary: qzxv"):
        align_english(y, sr, "he turned qzxv", source="t.txt")
    with pytest.raises(DataError, match="no words"):
        align_english(y, sr, " ... ")


def test_matched_pairs_against_brute_force(rng):
    from itertools import combinations

    from talkface.dbn.recognition import edit_distance

    for _ in range(40):
        ref = list(rng.choice(list("abc"), size=rng.integers(0, 6)))
        hyp = list(rng.choice(list("abc"), size=rng.integers(0, 6)))
        pairs = matched_pairs(ref, hyp)
        assert all(ref[i] == hyp[j] for i, j in pairs)
        assert all(a[0] < b[0] and a[1] < b[1] for a, b in zip(pairs, pairs[1:], strict=False))
        # cost of the alignment implied by the pairs (matches free, the rest substituted or
        # inserted/deleted) equals the Levenshtein distance: it is a minimum-edit alignment
        cost, pi, pj = 0, 0, 0
        for i, j in [*pairs, (len(ref), len(hyp))]:
            gap_r, gap_h = i - pi, j - pj
            cost += max(gap_r, gap_h)
            pi, pj = i + 1, j + 1
        assert cost == edit_distance(ref, hyp)
        # and no common subsequence of the same gaps is longer (brute force on tiny inputs)
        if len(ref) <= 4 and len(hyp) <= 4:
            for k in range(len(pairs) + 1, min(len(ref), len(hyp)) + 1):
                for ci in combinations(range(len(ref)), k):
                    for cj in combinations(range(len(hyp)), k):
                        if all(ref[a] == hyp[b] for a, b in zip(ci, cj, strict=True)):
                            c, qi, qj = 0, 0, 0
                            for a, b in [*zip(ci, cj, strict=True), (len(ref), len(hyp))]:
                                c += max(a - qi, b - qj)
                                qi, qj = a + 1, b + 1
                            assert c >= cost

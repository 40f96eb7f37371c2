"""German-like sentences as SAMPA phone sequences with a duration model.

Sentences are phonotactically plausible German: syllables built from German onsets, nuclei and
codas (final devoicing, x after back vowels and C after front ones, r-vocalisation of final /R/
as [6]), words of one to three syllables with initial stress and reduced later syllables, and
pauses between some words. Phone choice mixes German-like frequencies with a uniform share so
that every phone of the inventory gets enough tokens to train a model.

Durations: an intrinsic duration per phone class, scaled by stress, phrase-final lengthening,
a per-utterance speaking rate and per-token jitter (all log-normal, all seeded).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SILENCE = "sil"

LONG_VOWELS = ["a:", "e:", "i:", "o:", "u:", "y:", "2:"]
SHORT_VOWELS = ["a", "E", "I", "O", "U", "Y", "9"]
DIPHTHONGS = ["aI", "aU", "OY"]
REDUCED = ["@", "6"]
VOWELS = LONG_VOWELS + SHORT_VOWELS + DIPHTHONGS + REDUCED
BACK = {"a", "a:", "o:", "O", "u:", "U", "aU"}

PLOSIVES = ["p", "b", "t", "d", "k", "g"]
FRICATIVES = ["f", "v", "s", "z", "S", "C", "x", "h"]
NASALS = ["m", "n", "N"]
LIQUIDS = ["l", "R", "j"]
AFFRICATES = ["ts", "pf"]
CONSONANTS = PLOSIVES + FRICATIVES + NASALS + LIQUIDS + AFFRICATES
INVENTORY = VOWELS + CONSONANTS  # 19 vowels + 21 consonants; silence is separate

ONSETS = (
    [[c] for c in ["p", "b", "t", "d", "k", "g", "f", "v", "s", "z", "S", "h", "m", "n", "l",
                   "R", "j", "ts", "pf", "C"]]
    + [["S", "t"], ["S", "p"], ["S", "t", "R"], ["S", "p", "R"], ["b", "R"], ["d", "R"],
       ["g", "R"], ["p", "R"], ["t", "R"], ["k", "R"], ["f", "R"], ["b", "l"], ["g", "l"],
       ["p", "l"], ["k", "l"], ["f", "l"], ["k", "n"], ["g", "n"], ["S", "m"], ["S", "n"],
       ["S", "l"], ["S", "v"], ["ts", "v"], ["k", "v"], ["pf", "l"]]
)
CODAS = (
    [[c] for c in ["n", "m", "N", "l", "s", "t", "f", "k", "p", "S", "ts", "x"]]
    + [["n", "t"], ["n", "s"], ["l", "t"], ["s", "t"], ["x", "t"], ["N", "k"], ["m", "p"],
       ["n", "ts"], ["l", "f"], ["f", "t"], ["k", "s"], ["p", "f"], ["l", "m"]]
)

# Intrinsic durations in seconds (German read speech, roughly after Kohler's and Klatt's values).
_INTRINSIC = {
    **{v: 0.125 for v in LONG_VOWELS}, **{v: 0.075 for v in SHORT_VOWELS},
    **{v: 0.140 for v in DIPHTHONGS}, "@": 0.050, "6": 0.065,
    "p": 0.085, "t": 0.080, "k": 0.085, "b": 0.070, "d": 0.065, "g": 0.070,
    "f": 0.090, "s": 0.095, "S": 0.095, "C": 0.085, "x": 0.085, "v": 0.065, "z": 0.070,
    "h": 0.055, "m": 0.065, "n": 0.060, "N": 0.070, "l": 0.060, "R": 0.055, "j": 0.055,
    "ts": 0.105, "pf": 0.105,
}


@dataclass(frozen=True)
class Segment:
    phone: str
    duration_s: float
    start_of_word: bool = False
    stressed: bool = False


def _pick(rng: np.random.Generator, items: list, weights: np.ndarray, uniform_share: float):
    w = (1 - uniform_share) * weights / weights.sum() + uniform_share / len(items)
    return items[int(rng.choice(len(items), p=w / w.sum()))]


def _zipf(n: int) -> np.ndarray:
    return 1.0 / np.arange(1, n + 1) ** 0.7


class SentenceMaker:
    """Draws German-like words and sentences; one instance per corpus, seeded."""

    def __init__(self, rng: np.random.Generator, uniform_share: float = 0.45) -> None:
        self.rng = rng
        self.u = uniform_share
        self._onset_w = _zipf(len(ONSETS))
        self._coda_w = _zipf(len(CODAS))
        self._full = LONG_VOWELS + SHORT_VOWELS + DIPHTHONGS
        self._full_w = _zipf(len(self._full))

    def syllable(self, stressed: bool, final: bool) -> list[str]:
        rng = self.rng
        onset = _pick(rng, ONSETS, self._onset_w, self.u) if rng.random() < 0.85 else []
        if stressed or rng.random() < 0.35:
            nucleus = _pick(rng, self._full, self._full_w, self.u)
        else:
            nucleus = "@" if rng.random() < 0.7 else "6"
        coda: list[str] = []
        if nucleus != "6" and rng.random() < (0.55 if nucleus in SHORT_VOWELS else 0.3):
            coda = list(_pick(rng, CODAS, self._coda_w, self.u))
            # x after back vowels, C after front ones (German ich/ach alternation).
            coda = [("x" if nucleus in BACK else "C") if c == "x" else c for c in coda]
        if final and nucleus == "@" and not coda and rng.random() < 0.4:
            coda = ["n"]
        return list(onset) + [nucleus] + coda

    def word(self) -> list[list[str]]:
        n_syll = int(self.rng.choice([1, 2, 3], p=[0.35, 0.45, 0.2]))
        return [self.syllable(stressed=(i == 0), final=(i == n_syll - 1)) for i in range(n_syll)]

    def sentence(self, target_s: float) -> list[Segment]:
        """Words until the expected duration reaches ``target_s``, with pauses and durations."""
        rng = self.rng
        rate = float(np.exp(rng.normal(0.0, 0.10)))  # per-utterance speaking rate
        segs: list[Segment] = [Segment(SILENCE, float(rng.uniform(0.15, 0.30)))]
        total = segs[0].duration_s + 0.2
        words: list[list[list[str]]] = []
        while total < target_s:
            w = self.word()
            words.append(w)
            total += sum(_INTRINSIC[p] for syl in w for p in syl) / rate
        for wi, w in enumerate(words):
            last_word = wi == len(words) - 1
            for si, syl in enumerate(w):
                phrase_final = last_word and si == len(w) - 1
                for pi, p in enumerate(syl):
                    d = _INTRINSIC[p] / rate
                    d *= 1.2 if si == 0 else 1.0
                    d *= 1.35 if phrase_final else 1.0
                    d *= float(np.exp(rng.normal(0.0, 0.15)))
                    segs.append(Segment(p, max(0.03, d), start_of_word=(si == 0 and pi == 0),
                                        stressed=(si == 0)))
            if not last_word and rng.random() < 0.12:
                segs.append(Segment(SILENCE, float(rng.uniform(0.08, 0.25))))
        segs.append(Segment(SILENCE, float(rng.uniform(0.15, 0.30))))
        return segs


def to_vtl_segments(segs: list[Segment]) -> str:
    """The VocalTractLab segment-sequence text (silence is an empty name)."""
    # Word and accent fields are left out: with them this VTL build writes scores whose velic
    # and glottal gestures it then rejects as out of range.
    lines = []
    for s in segs:
        name = "" if s.phone == SILENCE else s.phone
        lines.append(f"name = {name}; duration_s = {s.duration_s:.6f};")
    return "\n".join(lines) + "\n"

"""Phones of speech: English recognition and forced alignment, and phone-label maps.

The DBNs decode over a phone sequence (Sec. 2.3), in the model's own phone set (the built-in
corpus: German SAMPA, ``data/vtl-de/corpus.toml``). This module gives that sequence for speech
the model never heard:

* :func:`recognize_english` — speaker-independent phone recognition with pocketsphinx (BSD; the
  wheel ships the CMU en-US continuous acoustic model, an English phone trigram and the CMU
  dictionary): "allphone" search, a phone loop weighted by the phone language model.
* :func:`align_english` — forced alignment of a known word sequence: each word's pronunciations
  from the CMU dictionary, optional silence between words, one Viterbi pass for the words and a
  second for their phones (pocketsphinx's alignment search).
* :class:`PhoneMap` — label alphabets onto the model's phones: the shipped ARPAbet and IPA
  maps (``data/phones/*.map``, one documented line per label) and the user's own map file.

Both recognisers return ``[Segment(phone, start_s, end_s)]`` in ARPAbet (pocketsphinx's units,
no stress digits), like the label readers of :mod:`talkface.corpus.formats`; map them with
``PhoneMap.arpabet()``. Nothing is downloaded: the models are the wheel's own files.

Public API
----------
PhoneMap, read_phone_map, map_segments, is_silence, SILENCE_LABELS,
recognize_english, align_english, read_transcript, transcript_words, PHONE_MAP_DIR
"""

from __future__ import annotations

import re
import unicodedata
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from talkface.corpus.formats import Segment, read_pairs
from talkface.errors import DataError, ParameterError

PHONE_MAP_DIR = Path(__file__).resolve().parents[3] / "data" / "phones"

#: Labels that mean "no speech" in the tools users have (Praat's empty interval, HTK/ARCTIC
#: sil/pau/sp, MFA's spn "spoken noise", TIMIT h#/epi, pocketsphinx's SIL and noise units).
SILENCE_LABELS = ("", "sil", "sp", "spn", "pau", "<p:>", "#", "h#", "epi", "silence",
                  "<sil>", "<s>", "</s>", "+nsn+", "+spn+", "[noise]", "[speech]")

#: pocketsphinx works on 16 kHz 16-bit audio at 100 frames per second.
SPHINX_RATE = 16000
SPHINX_FPS = 100
#: The allphone settings of CMU's phoneme-recognition tutorial (language weight 2, wide beams);
#: not tuned on the recordings the benchmark measures.
ALLPHONE_LW = 2.0
ALLPHONE_BEAM = 1e-20

_IPA_DROP = "ˈˌ͜͡‿ʰʷʲ̪̩̯̥̃̊ˑ"


def is_silence(label: str) -> bool:
    return label.strip().lower() in SILENCE_LABELS


def read_phone_map(path: str | Path) -> dict[str, str]:
    """A phone map file: one ``label phone`` pair per line (``#`` starts a comment)."""
    return {unicodedata.normalize("NFC", label): phone
            for _, label, phone in read_pairs(path, "phone map", "'label phone'")}


@dataclass(frozen=True)
class PhoneMap:
    """Labels of one alphabet -> model phones.

    ``lookup`` normalises a label the way the alphabet needs (ARPAbet: case and stress digit;
    IPA: diacritics and length) and returns the model phone, or None if the map has no entry.
    """

    name: str
    table: dict[str, str]
    source: str = ""

    @classmethod
    def arpabet(cls) -> PhoneMap:
        path = PHONE_MAP_DIR / "arpabet.map"
        return cls("ARPAbet", {k.upper(): v for k, v in read_phone_map(path).items()},
                   str(path))

    @classmethod
    def ipa(cls) -> PhoneMap:
        path = PHONE_MAP_DIR / "ipa.map"
        return cls("IPA", read_phone_map(path), str(path))

    @classmethod
    def shipped(cls) -> tuple[PhoneMap, ...]:
        return cls.arpabet(), cls.ipa()

    def lookup(self, label: str) -> str | None:
        for key in self._keys(label):
            if key in self.table:
                return self.table[key]
        return None

    def _keys(self, label: str) -> Iterable[str]:
        label = unicodedata.normalize("NFC", label.strip())
        if self.name == "ARPAbet":
            up = label.upper()
            yield up
            if up[-1:].isdigit():
                yield up[:-1]
            return
        yield label
        bare = "".join(ch for ch in unicodedata.normalize("NFD", label)
                       if ch not in _IPA_DROP and not unicodedata.combining(ch))
        bare = unicodedata.normalize("NFC", bare).replace("ɡ", "g")
        yield bare
        yield bare.replace("ː", "")

    def targets(self) -> set[str]:
        return set(self.table.values())


def map_segments(segments: Sequence[Segment], model_phones: Iterable[str], *,
                 user_map: dict[str, str] | None = None,
                 maps: Sequence[PhoneMap] | None = None,
                 source: str | Path = "labels") -> tuple[list[Segment], str]:
    """Map labelled segments onto the model's phone set.

    Silence labels become the model's silence phone. If every other label is a model phone
    (after ``user_map``), the labels are kept; else the first of ``maps`` (default: the shipped
    ARPAbet, then IPA) under which every label is known (``user_map`` first, then the map) is
    applied to all of them. Returns the mapped segments and the name of the map used ("" for
    none). Labels no map covers are a :class:`DataError` naming each of them.
    """
    phones = set(model_phones)
    silence = next((s for s in ("sil", "sp", "pau") if s in phones), None)
    user = dict(user_map or {})
    maps = PhoneMap.shipped() if maps is None else tuple(maps)

    def one(label: str, m: PhoneMap | None) -> str | None:
        """The model phone for ``label`` under map ``m`` (None: as written), or None."""
        if label in user:
            lab = user[label]
        elif is_silence(label):
            lab = label if silence is None else silence
        elif m is None:
            lab = label
        else:
            found = m.lookup(label)
            if found is None:
                return None
            lab = found
        if is_silence(lab) and lab not in phones and silence is not None:
            lab = silence
        return lab if lab in phones else None

    def under(m: PhoneMap | None) -> tuple[list[str], list[str]]:
        mapped = [one(s.label, m) for s in segments]
        unknown = [s.label for s, lab in zip(segments, mapped, strict=True) if lab is None]
        return [lab or "" for lab in mapped], unknown

    labels, unknown = under(None)
    if not unknown:
        used = ""
    else:
        best = (unknown, "")
        for m in maps:
            if not m.targets() <= phones:
                continue  # a map onto another phone set than this model's
            labels, unknown = under(m)
            if not unknown:
                break
            if len(set(unknown)) < len(set(best[0])):
                best = (unknown, m.name)
        else:
            missing, name = sorted(set(best[0])), best[1]
            what = f" (the {name} map covers the other labels)" if name else ""
            raise DataError(source, f"phone labels not in the model's phone set: "
                                    f"{' '.join(missing)}{what}; the model knows: "
                                    f"{' '.join(sorted(phones))}; map them with --phone-map "
                                    "FILE (lines 'label phone')")
        used = m.name
    return [Segment(lab, s.start, s.end) for lab, s in zip(labels, segments, strict=True)], used


# ------------------------------------------------------------------------------------------
# pocketsphinx


def _sphinx_pcm(y: np.ndarray, sr: int) -> bytes:
    """Mono float audio -> 16 kHz 16-bit little-endian PCM bytes."""
    import soxr

    y = np.asarray(y, dtype=np.float64)
    if y.ndim != 1 or len(y) == 0:
        raise ParameterError(f"audio: expected a non-empty mono signal, got shape {y.shape}")
    if sr != SPHINX_RATE:
        y = soxr.resample(y, sr, SPHINX_RATE)
    return (np.clip(y, -1.0, 1.0 - 2 ** -15) * 32768).astype("<i2").tobytes()


def _model_path(*parts: str) -> str:
    from pocketsphinx import get_model_path

    return str(Path(get_model_path()).joinpath(*parts))


def _segments(pairs: Iterable[tuple[str, int, int]], duration: float) -> list[Segment]:
    """(unit, first frame, last frame inclusive) at 100 fps -> contiguous segments covering
    0..duration, gaps filled with silence and noise units turned into silence."""
    out: list[Segment] = []
    cursor = 0.0
    for unit, first, last in pairs:
        start, end = first / SPHINX_FPS, min((last + 1) / SPHINX_FPS, duration)
        if end <= start:
            continue
        label = "sil" if is_silence(unit) else re.sub(r"\(\d+\)$", "", unit)
        if start > cursor + 1e-9:
            out.append(Segment("sil", cursor, start))
        if out and out[-1].label == "sil" and label == "sil":
            out[-1] = Segment("sil", out[-1].start, end)
        else:
            out.append(Segment(label, start, end))
        cursor = end
    if duration > cursor + 1e-9:
        if out and out[-1].label == "sil":
            out[-1] = Segment("sil", out[-1].start, duration)
        else:
            out.append(Segment("sil", cursor, duration))
    return out


def recognize_english(y: np.ndarray, sr: int) -> list[Segment]:
    """ARPAbet phones of English speech (speaker-independent), with times in seconds.

    pocketsphinx's allphone search over its en-US acoustic model, phone transitions weighted
    by the wheel's English phone trigram (language weight :data:`ALLPHONE_LW`). Silence and
    noise units come back as ``sil``; the segments cover the whole signal.
    """
    from pocketsphinx import Decoder

    pcm = _sphinx_pcm(y, sr)
    dec = Decoder(allphone=_model_path("en-us", "en-us-phone.lm.bin"), lw=ALLPHONE_LW,
                  beam=ALLPHONE_BEAM, pbeam=ALLPHONE_BEAM, loglevel="FATAL")
    dec.start_utt()
    dec.process_raw(pcm, full_utt=True)
    dec.end_utt()
    return _segments(((s.word, s.start_frame, s.end_frame) for s in dec.seg()),
                     len(y) / sr)


_WORD = re.compile(r"[a-z0-9]+(?:'[a-z]+)*")


def transcript_words(text: str) -> list[str]:
    """Lower-case words of a transcript (punctuation dropped, apostrophes inside words kept)."""
    return _WORD.findall(unicodedata.normalize("NFKC", text).lower().replace("’", "'"))


def read_transcript(path: str | Path) -> str:
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataError(path, "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(path, f"unreadable transcript ({exc})") from None


def align_english(y: np.ndarray, sr: int, text: str, *,
                  source: str | Path = "--text") -> list[Segment]:
    """Force-align an English transcript: ARPAbet phones with times in seconds.

    Words are looked up in the CMU dictionary (the wheel's ``cmudict-en-us.dict``; alternative
    pronunciations compete in the first pass); optional silence may fall between words. Words
    the dictionary lacks are a :class:`DataError` listing each of them.
    """
    from pocketsphinx import Decoder

    words = transcript_words(text)
    if not words:
        raise DataError(source, "the transcript holds no words")
    pcm = _sphinx_pcm(y, sr)
    dec = Decoder(lm=None, loglevel="FATAL")
    missing = sorted({w for w in words if dec.lookup_word(w) is None})
    if missing:
        raise DataError(source, f"words not in the CMU pronouncing dictionary: "
                                f"{' '.join(missing)} (spell them as words it knows, e.g. "
                                "numbers in letters)")
    try:
        dec.set_align_text(" ".join(words))
        for second_pass in (False, True):
            if second_pass:
                dec.set_alignment()
            dec.start_utt()
            dec.process_raw(pcm, full_utt=True)
            dec.end_utt()
        alignment = dec.get_alignment()
    except RuntimeError as exc:
        raise DataError(source, f"the words could not be aligned to the audio (pocketsphinx: "
                                f"{str(exc).strip() or 'no alignment'}; is it the right text, and "
                                "is the speech long enough for it?)") from None
    if alignment is None:
        raise DataError(source, "the words could not be aligned to the audio (no path through "
                                "them reaches the end of the speech; is it the right text?)")
    pairs = [(p.name, p.start, p.start + p.duration - 1) for w in alignment for p in w]
    if not pairs:
        raise DataError(source, "the words could not be aligned to the audio")
    return _segments(pairs, len(y) / sr)

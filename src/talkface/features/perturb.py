"""Other voices and non-speech from a recording: re-voicing, noise, a room, probe signals.

Used to measure how the model copes with voices it never heard (``bench/voices.py``), to test
the plausibility bound on inputs that are not speech at all, and for voice-perturbed training.
Every transform keeps the timing (same length, same sample rate), so the face recorded with
the original speech stays the truth.

``revoice``     Praat's "Change gender" (PSOLA resynthesis with a formant shift and a new
                median pitch; duration factor 1), through praat-parselmouth (extra ``voices``);
``add_noise``   white Gaussian noise at a given SNR (dB, over the whole signal), seeded;
``reverberate`` convolution with a seeded synthetic room impulse response: exponentially
                decaying Gaussian noise with the given RT60 (the energy falls 60 dB in RT60
                seconds) after a unit direct path, level-matched to the input;
``probe_signals`` white noise, a tone sweep, silence, a clipped shout and a whisper-like
                signal: inputs a speech model was never meant for;
``perturbed_features`` voice-perturbed copies of training utterances (the built-in corpus
                re-voiced on :data:`TRAINING_GRID`, noise and rooms), the face truth unchanged.

Public API
----------
revoice, add_noise, reverberate, room_impulse_response, probe_signals, draw_voice,
apply_voice, perturbed_features, TRAINING_GRID
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from talkface._random import RandomState, check_random_state
from talkface.errors import ParameterError


def revoice(y: np.ndarray, sr: int, *, formant_ratio: float = 1.0, f0_hz: float | None = None,
            pitch_floor: float = 60.0, pitch_ceiling: float = 400.0,
            random_state: int = 0) -> np.ndarray:
    """Another voice saying the same thing in the same time: ``(N,) -> (N,)``.

    Parameters
    ----------
    formant_ratio : float
        Formant frequencies are multiplied by this (> 1: a shorter vocal tract).
    f0_hz : float, optional
        New median pitch in Hz (None keeps the original's).
    pitch_floor, pitch_ceiling : float
        The pitch analysis range of the original (Hz).
    random_state : int
        Seeds Praat's random generator (its PSOLA draws the periods of unvoiced stretches at
        random), so the same call gives the same samples; Praat is re-seeded unpredictably
        afterwards.
    """
    try:
        import parselmouth
        from parselmouth.praat import call
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ParameterError("re-voicing needs praat-parselmouth (pip install "
                             "'talkface[voices]')") from exc
    if not 0.5 <= formant_ratio <= 2.0:
        raise ParameterError(f"formant_ratio: expected in [0.5, 2], got {formant_ratio}")
    y = np.asarray(y, dtype=np.float64)
    snd = parselmouth.Sound(y, sampling_frequency=float(sr))
    parselmouth.praat.run(
        f"random_initializeWithSeedUnsafelyButPredictably ({int(random_state) % 2**31})")
    try:
        out = call(snd, "Change gender", pitch_floor, pitch_ceiling, float(formant_ratio),
                   0.0 if f0_hz is None else float(f0_hz), 1.0, 1.0)
    finally:
        parselmouth.praat.run("random_initializeSafelyAndUnpredictably ()")
    z = np.asarray(out.values, dtype=np.float64).reshape(-1)
    if len(z) >= len(y):
        z = z[: len(y)]
    else:
        z = np.pad(z, (0, len(y) - len(z)))
    return np.nan_to_num(z)


def add_noise(y: np.ndarray, snr_db: float, random_state: RandomState = 0) -> np.ndarray:
    """White Gaussian noise at ``snr_db`` dB below the signal's mean power: ``(N,) -> (N,)``."""
    rng = check_random_state(random_state)
    y = np.asarray(y, dtype=np.float64)
    power = float(np.mean(y**2))
    if power <= 0:
        raise ParameterError("add_noise: the signal is silent (no SNR can be defined)")
    noise = rng.normal(size=len(y)) * np.sqrt(power / 10 ** (snr_db / 10))
    return y + noise


def room_impulse_response(sr: int, rt60: float, random_state: RandomState = 0,
                          *, pre_delay_s: float = 0.003) -> np.ndarray:
    """A synthetic room: unit direct path then Gaussian noise decaying 60 dB in ``rt60`` s.

    ``-> (L,)`` with L = (pre_delay + 1.2 rt60) sr samples. The late part's energy relative to
    the direct path is set so that the direct-to-reverberant ratio is about 0 dB, as in a
    medium room a metre or two from the talker.
    """
    rng = check_random_state(random_state)
    if rt60 <= 0:
        raise ParameterError(f"rt60: expected > 0 s, got {rt60}")
    n = int(round((pre_delay_s + 1.2 * rt60) * sr))
    t = np.arange(n) / sr
    h = rng.normal(size=n) * np.exp(-6.907755 * t / rt60)  # ln(1000) = 60 dB in amplitude
    start = int(round(pre_delay_s * sr))
    h[:start] = 0.0
    h *= 1.0 / np.sqrt(np.sum(h**2))  # reverberant energy = direct energy
    h[0] = 1.0
    return h


def reverberate(y: np.ndarray, sr: int, rt60: float = 0.5,
                random_state: RandomState = 0) -> np.ndarray:
    """The speech in a seeded synthetic room (:func:`room_impulse_response`): ``(N,) -> (N,)``.

    The output is cut to the input's length (the tail after the last sample is dropped, so the
    timing is the original's) and scaled to the input's RMS.
    """
    from scipy.signal import fftconvolve

    y = np.asarray(y, dtype=np.float64)
    z = fftconvolve(y, room_impulse_response(sr, rt60, random_state))[: len(y)]
    rms_in, rms_out = np.sqrt(np.mean(y**2)), np.sqrt(np.mean(z**2))
    return z * (rms_in / rms_out) if rms_out > 0 else z


def probe_signals(sr: int = 16000, random_state: RandomState = 0) -> dict[str, np.ndarray]:
    """Non-speech inputs: name -> (N,) float64 signal in full-scale units.

    ``white-noise`` 4 s at -12 dBFS RMS; ``tone-sweep`` 4 s logarithmic 50 Hz - 7 kHz at
    0.5 amplitude; ``silence`` 10 s of digital zeros; ``clipped-shout`` 3 s of a 180 Hz
    pulse train through a loud vowel-like resonator, amplified x20 and clipped at full scale;
    ``whisper`` 3 s of noise through the same resonators (no voicing) with a syllabic
    amplitude envelope at 4 Hz.
    """
    from scipy.signal import chirp, lfilter

    rng = check_random_state(random_state)

    def t(seconds: float) -> np.ndarray:
        return np.arange(int(seconds * sr)) / sr

    def formants(x: np.ndarray, freqs=(700.0, 1200.0, 2600.0), bw=100.0) -> np.ndarray:
        for f in freqs:
            r = np.exp(-np.pi * bw / sr)
            a = [1.0, -2 * r * np.cos(2 * np.pi * f / sr), r * r]
            x = lfilter([1.0 - r], a, x)
        return x

    noise = np.clip(rng.normal(size=len(t(4))) * 10 ** (-12 / 20), -1.0, 1.0)
    sweep = 0.5 * chirp(t(4), f0=50.0, t1=4.0, f1=7000.0, method="logarithmic")
    pulses = np.zeros(len(t(3)))
    pulses[:: int(sr / 180)] = 1.0
    shout = formants(pulses)
    shout = np.clip(20 * shout / np.abs(shout).max(), -1.0, 1.0)
    env = 0.5 * (1 - np.cos(2 * np.pi * 4.0 * t(3)))
    whisper = formants(rng.normal(size=len(t(3)))) * env
    whisper *= 0.1 / np.abs(whisper).max()
    return {"white-noise": noise, "tone-sweep": sweep, "silence": np.zeros(len(t(10))),
            "clipped-shout": shout, "whisper": whisper}


#: The training grid of :func:`perturbed_features` (drawn, not enumerated, so a test grid is
#: never exactly a training condition): log-uniform formant ratio and median F0, additive
#: white noise with this probability at a uniform SNR, a room with this probability.
TRAINING_GRID: dict[str, Any] = {
    "formant_ratio": (0.8, 1.25), "f0_hz": (75.0, 280.0),
    "noise_p": 0.5, "snr_db": (5.0, 30.0), "room_p": 0.3, "rt60_s": (0.2, 0.8)}


def draw_voice(rng: np.random.Generator) -> dict[str, float]:
    """One perturbation from :data:`TRAINING_GRID` (keys: formant_ratio, f0_hz, snr_db, rt60)."""
    g = TRAINING_GRID
    out = {"formant_ratio": float(np.exp(rng.uniform(*np.log(g["formant_ratio"])))),
           "f0_hz": float(np.exp(rng.uniform(*np.log(g["f0_hz"])))), "snr_db": 0.0,
           "rt60": 0.0}
    if rng.random() < g["noise_p"]:
        out["snr_db"] = float(rng.uniform(*g["snr_db"]))
    if rng.random() < g["room_p"]:
        out["rt60"] = float(rng.uniform(*g["rt60_s"]))
    return out


def apply_voice(y: np.ndarray, sr: int, voice: dict[str, float], seed: int) -> np.ndarray:
    """Re-voice, then the room, then the noise (:func:`draw_voice`'s dict): ``(N,) -> (N,)``."""
    z = revoice(y, sr, formant_ratio=voice["formant_ratio"], f0_hz=voice["f0_hz"],
                random_state=seed)
    if voice.get("rt60", 0.0) > 0:
        z = reverberate(z, sr, voice["rt60"], seed)
    if voice.get("snr_db", 0.0) > 0 and np.any(z):
        z = add_noise(z, voice["snr_db"], seed + 1)
    return z


PERTURBED_KIND = "perturbed-features"


def _perturbed_job(args: tuple[str, str, int, int, dict[str, float], str | None]
                   ) -> tuple[str, np.ndarray, np.ndarray]:
    """Features of one perturbed copy, from the cache where it holds them."""
    from pathlib import Path

    from talkface.audio import load_audio
    from talkface.errors import ModelFormatError
    from talkface.features.acoustic import acoustic_features
    from talkface.features.pipeline import FEATURES_VERSION, _hash_files, feature_code_digest
    from talkface.io import load_artifact, save_artifact

    key, audio, n_frames, seed, voice, cache = args
    path = None
    if cache is not None:
        digest = _hash_files([Path(audio)], {"voice": voice, "seed": seed, "n": n_frames,
                                              "version": FEATURES_VERSION,
                                              "code": feature_code_digest()})
        path = Path(cache) / f"{key}-{digest[:20]}.npz"
        if path.is_file():
            try:
                arrays, meta = load_artifact(path, kind=PERTURBED_KIND, versions=1)
                if meta.get("digest") == digest:
                    return key, arrays["lpcc"], arrays["lsp"]
            except ModelFormatError:
                pass
    y, sr = load_audio(audio)
    ac = acoustic_features(apply_voice(y, sr, voice, seed), sr, n_frames=n_frames)
    if path is not None:
        save_artifact(path, kind=PERTURBED_KIND, version=1,
                      arrays={"lpcc": ac["lpcc"], "lsp": ac["lsp"]},
                      meta={"digest": digest, "voice": voice})
    return key, ac["lpcc"], ac["lsp"]


def perturbed_features(features: Sequence[Any], copies: int, random_state: int = 0, *,
                       n_jobs: int = 1, cache_dir: str | None = "default",
                       audio: dict[str, Any] | None = None) -> list[Any]:
    """Voice-perturbed copies of training utterances, the face truth unchanged.

    Each of ``copies`` copies of each utterance is its audio (``audio[f.id]``, else
    ``f.audio_path``) through one
    :func:`draw_voice` perturbation (seeded by ``random_state``, the utterance's position and
    the copy), its LPCC/LSP recomputed on the same frames; markers, displacements and phone
    segments are the original's (the timing is unchanged). Ids are ``<id>~v<k>``. The
    features are cached (``cache_dir``, by default the feature cache's ``perturbed/``), keyed
    by the audio file's bytes, the perturbation and its seed.
    """
    from talkface.features.pipeline import default_cache_dir

    cache = (str(default_cache_dir() / "perturbed") if cache_dir == "default" else cache_dir)
    from concurrent.futures import ProcessPoolExecutor
    from dataclasses import replace

    if copies < 0:
        raise ParameterError(f"copies: expected >= 0, got {copies}")
    jobs, by_key = [], {}
    for i, f in enumerate(features):
        path = (audio or {}).get(f.id) or f.audio_path
        if not path:
            raise ParameterError(f"{f.id}: no audio path to re-voice")
        for k in range(copies):
            rng = np.random.default_rng([int(random_state), i, k])
            key = f"{f.id}~v{k}"
            seed = int(rng.integers(2**31))
            jobs.append((key, str(path), f.n_frames, seed, draw_voice(rng), cache))
            by_key[key] = f
    if n_jobs > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(min(n_jobs, len(jobs))) as ex:
            done = list(ex.map(_perturbed_job, jobs, chunksize=4))
    else:
        done = [_perturbed_job(j) for j in jobs]
    return [replace(by_key[key], id=key, lpcc=lpcc, lsp=lsp) for key, lpcc, lsp in done]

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
                signal: inputs a speech model was never meant for.

Public API
----------
revoice, add_noise, reverberate, probe_signals
"""

from __future__ import annotations

import numpy as np

from talkface._random import RandomState, check_random_state
from talkface.errors import ParameterError


def revoice(y: np.ndarray, sr: int, *, formant_ratio: float = 1.0, f0_hz: float | None = None,
            pitch_floor: float = 60.0, pitch_ceiling: float = 400.0) -> np.ndarray:
    """Another voice saying the same thing in the same time: ``(N,) -> (N,)``.

    Parameters
    ----------
    formant_ratio : float
        Formant frequencies are multiplied by this (> 1: a shorter vocal tract).
    f0_hz : float, optional
        New median pitch in Hz (None keeps the original's).
    pitch_floor, pitch_ceiling : float
        The pitch analysis range of the original (Hz).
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
    out = call(snd, "Change gender", pitch_floor, pitch_ceiling, float(formant_ratio),
               0.0 if f0_hz is None else float(f0_hz), 1.0, 1.0)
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

    noise = rng.normal(size=len(t(4))) * 10 ** (-12 / 20)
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

"""The common frame clock and the zero-phase low-pass (base layer).

Every stream talkface computes or reads (LPCC and LSP features, markers, V_rpc, synthesised
displacements) is sampled at one frame rate, the paper's 120 Hz (Sec. 2 and 4.1), and two
stages smooth such streams along time: the marker cleaning (noise removal and the head pose,
``talkface.features.optical``) and the optional post-filter of the synthesised displacements
(``talkface.model.synthesize(smooth_hz=...)``). Both use :func:`lowpass`.

Public API
----------
FRAME_RATE   120.0 frames per second
lowpass      (T, ...) -> (T, ...) zero-phase Butterworth low-pass along time
"""

from __future__ import annotations

import functools

import numpy as np
import scipy.signal

from talkface.errors import ParameterError
from talkface.validation import is_int, require

__all__ = ["FRAME_RATE", "lowpass"]

#: frames per second of features and markers (the paper's rate)
FRAME_RATE = 120.0


def lowpass(
    x: np.ndarray, cutoff_hz: float, frame_rate: float = FRAME_RATE, order: int = 4
) -> np.ndarray:
    """Zero-phase Butterworth low-pass along the first (time) axis.

    ``(T, ...) -> (T, ...)`` float64.  ``sosfiltfilt`` runs the order-``order`` filter forwards
    and backwards: no delay (lip events stay aligned with the audio), magnitude |H|^2, i.e.
    -6 dB at ``cutoff_hz`` and an effective order 2 * ``order``.  Fewer than 2 frames are
    returned as they are (there is nothing to smooth).

    Edge policy: the ends are odd-extended (``x[0] - (x[k] - x[0])``, which carries a linear
    trend through the edge) by ``max(3 * (2 * sections + 1), ceil(3 * frame_rate / cutoff_hz))``
    samples, at most T - 1.  The filter's start-up transient lasts about
    ``frame_rate / cutoff_hz`` samples; scipy's default extension (3 * (2 * sections + 1) = 15
    samples for order 4) is meant for high cut-offs and is shorter than that below
    ``frame_rate / 5``, so a low cut-off left a transient in the first and last frames of an
    utterance.  The longer extension lets it die out in the padding: on a 3 s ramp plus a
    1 Hz sine (``tests/test_signal.py::test_the_long_extension_keeps_the_edges``) the largest
    error in the first and last 12 frames is, as a fraction of the signal's range, 0.0005
    instead of 0.0038 at 4 Hz (the head-pose cut-off) and 0.0027 instead of 0.056 at 2 Hz; at
    12 Hz and above both are about 1e-4.  This was the marker cleaning's policy; the
    synthesis post-filter had scipy's default and now shares it.

    Raises
    ------
    ParameterError
        ``cutoff_hz`` not in (0, frame_rate / 2) (the Nyquist rate), or ``order`` < 1.
    """
    if not 0 < cutoff_hz < frame_rate / 2:
        raise ParameterError(f"cutoff_hz must be in (0, {frame_rate / 2}) Hz (below the Nyquist "
                             f"rate of {frame_rate:g} frames/s); got {cutoff_hz!r}")
    require(is_int(order) and order >= 1, "order", "an int >= 1", order)
    x = np.asarray(x, dtype=np.float64)
    if x.shape[0] < 2:
        return x.copy()
    sos, zi = _butter_sos(int(order), float(cutoff_hz), float(frame_rate))
    sos = sos.copy()
    padlen = min(max(3 * (2 * len(sos) + 1), int(np.ceil(3 * frame_rate / cutoff_hz))),
                 x.shape[0] - 1)
    return _sosfiltfilt(sos, zi, x, padlen)


def _sosfiltfilt(sos: np.ndarray, zi: np.ndarray, x: np.ndarray, padlen: int) -> np.ndarray:
    """``scipy.signal.sosfiltfilt(sos, x, axis=0, padlen=padlen)`` (odd extension, 1 <=
    padlen < T) step by step as scipy takes them, with its steady-state ``sosfilt_zi(sos)``
    given: computing it solved a linear system per section on every call, a third of the
    filter's time on an utterance (``tests/test_signal.py::test_lowpass_equals_sosfiltfilt``:
    the same numbers bit for bit)."""
    ext = np.concatenate((2 * x[:1] - x[padlen:0:-1], x, 2 * x[-1:] - x[-2:-(padlen + 2):-1]),
                         axis=0)
    zi = zi.reshape((len(sos), 2) + (1,) * (x.ndim - 1))
    y, _ = scipy.signal.sosfilt(sos, ext, axis=0, zi=zi * ext[:1])
    y, _ = scipy.signal.sosfilt(sos, y[::-1], axis=0, zi=zi * y[-1:])
    return y[::-1][padlen:-padlen]


@functools.lru_cache(maxsize=64)
def _butter_sos(order: int, cutoff_hz: float, frame_rate: float) -> tuple[np.ndarray, np.ndarray]:
    """(sections, 6) and their steady-state initial conditions (sections, 2), read-only.

    Designing the filter costs more than running it on an utterance; a few designs recur.
    """
    sos = scipy.signal.butter(order, cutoff_hz, fs=frame_rate, output="sos")
    zi = scipy.signal.sosfilt_zi(sos)
    sos.flags.writeable = zi.flags.writeable = False  # shared; callers copy sos (scipy writes)
    return sos, zi

"""The shared zero-phase low-pass (talkface.signal), against scipy and closed forms."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from talkface.errors import ParameterError
from talkface.signal import FRAME_RATE, lowpass


def test_the_long_extension_keeps_the_edges():
    """A slow signal passes unchanged up to the first and last frame; scipy's default
    extension (15 samples) leaves a start-up transient there at low cut-offs."""
    t = np.arange(360) / FRAME_RATE
    x = 20 * t + 3 * np.sin(2 * np.pi * 1.0 * t + 0.7)
    edges = np.r_[0:12, -12:0]
    for fc, tol in ((4.0, 0.0015), (2.0, 0.01)):
        err = np.abs(lowpass(x, fc) - x)[edges].max() / np.ptp(x)
        sos = scipy.signal.butter(4, fc, fs=FRAME_RATE, output="sos")
        short = np.abs(scipy.signal.sosfiltfilt(sos, x, padlen=15) - x)[edges].max() / np.ptp(x)
        assert err < tol < short


def test_lowpass_is_zero_phase_with_the_squared_butterworth_gain():
    """A sine in the steady state comes out scaled by |H(f)|^2 and not shifted."""
    t = np.arange(2400) / FRAME_RATE
    sos = scipy.signal.butter(4, 12.0, fs=FRAME_RATE, output="sos")
    for f in (3.0, 12.0, 20.0):
        x = np.sin(2 * np.pi * f * t)
        gain = np.abs(scipy.signal.sosfreqz(sos, worN=[f], fs=FRAME_RATE)[1][0]) ** 2
        mid = slice(600, -600)
        np.testing.assert_allclose(lowpass(x[:, None], 12.0)[mid, 0], gain * x[mid], atol=1e-6)
    assert abs(np.abs(scipy.signal.sosfreqz(sos, worN=[12.0], fs=FRAME_RATE)[1][0]) ** 2
               - 0.5) < 1e-9  # -6 dB of the forward-backward pair at the cut-off


def test_lowpass_shapes_short_input_and_errors():
    x = np.random.default_rng(0).normal(size=(50, 4, 3))
    assert lowpass(x, 10.0).shape == x.shape
    np.testing.assert_array_equal(lowpass(x[:1], 10.0), x[:1])  # one frame: nothing to smooth
    assert np.isfinite(lowpass(x[:3], 10.0)).all()  # shorter than the extension
    for bad in (0.0, -1.0, 60.0, 75.0):
        with pytest.raises(ParameterError, match="cutoff_hz"):
            lowpass(x, bad)
    with pytest.raises(ParameterError, match="order"):
        lowpass(x, 10.0, order=0)

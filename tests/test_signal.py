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


@pytest.mark.parametrize("order", [1, 2, 4, 5])
def test_lowpass_equals_sosfiltfilt(rng, order):
    """lowpass is scipy's sosfiltfilt with the odd extension of the documented length, bit
    for bit and with the same memory layout (downstream products see the same operands): 1-,
    2- and 3-D inputs, from 2 frames (padlen capped at T - 1) to 700, cut-offs 2-40 Hz."""
    from talkface.signal import _butter_sos

    for T, shape, cutoff in [(2, (), 4.0), (3, (5,), 12.0), (17, (4, 3), 2.0), (60, (20, 3), 4.0),
                             (333, (16, 3), 12.0), (700, (7,), 40.0), (45, (3, 2, 2), 30.0)]:
        x = rng.normal(1450.0, 30.0, (T, *shape))
        sos = _butter_sos(order, cutoff, 120.0)[0].copy()
        padlen = min(max(3 * (2 * len(sos) + 1), int(np.ceil(3 * 120.0 / cutoff))), T - 1)
        want = scipy.signal.sosfiltfilt(sos, x, axis=0, padlen=padlen)
        got = lowpass(x, cutoff, 120.0, order)
        assert got.shape == want.shape and got.strides == want.strides
        assert np.array_equal(got, want), (T, shape, cutoff)

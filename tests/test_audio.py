"""Audio loading: formats, mono mix-down, resampling, and one-line errors for bad files."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import soundfile as sf

from talkface.audio import check_audio_quality, load_audio
from talkface.errors import DataError, ParameterError


def _tone(sr: int = 16000, seconds: float = 0.5) -> np.ndarray:
    t = np.arange(int(sr * seconds)) / sr
    return 0.5 * np.sin(2 * np.pi * 220.0 * t)


@pytest.mark.parametrize(
    ("fmt", "subtype", "tol"),
    [("WAV", "PCM_16", 2**-15), ("WAV", "PCM_24", 2**-23), ("WAV", "PCM_32", 2**-31),
     ("WAV", "FLOAT", 1e-7), ("WAV", "DOUBLE", 0.0), ("FLAC", "PCM_16", 2**-15),
     ("FLAC", "PCM_24", 2**-23)],
)
def test_formats_load_as_float64_full_scale(tmp_path, fmt, subtype, tol):
    y = _tone()
    path = tmp_path / f"a.{fmt.lower()}"
    sf.write(path, y, 16000, format=fmt, subtype=subtype)
    got, sr = load_audio(path)
    assert sr == 16000 and got.dtype == np.float64 and got.shape == y.shape
    np.testing.assert_allclose(got, y, atol=tol)


def test_stereo_is_mixed_down_and_logged(tmp_path, caplog):
    y = _tone()
    path = tmp_path / "st.wav"
    sf.write(path, np.stack([y, 0.5 * y], axis=1), 16000, subtype="FLOAT")
    with caplog.at_level(logging.WARNING, logger="talkface.audio"):
        got, _ = load_audio(path)
    np.testing.assert_allclose(got, 0.75 * y, atol=1e-7)
    assert "st.wav" in caplog.text and "2 channels" in caplog.text


def test_resampling_to_a_target_rate(tmp_path):
    path = tmp_path / "a.wav"
    sf.write(path, _tone(16000, 1.0), 16000)
    got, sr = load_audio(path, target_sr=44100)
    assert sr == 44100 and len(got) == 44100
    spectrum = np.abs(np.fft.rfft(got[4410:-4410]))
    peak_hz = np.argmax(spectrum) * 44100 / len(got[4410:-4410])
    assert abs(peak_hz - 220.0) < 2.0
    with pytest.raises(ParameterError, match="target_sr"):
        load_audio(path, target_sr=0)


def test_missing_file(tmp_path):
    with pytest.raises(DataError, match=r"nope\.wav: audio file not found"):
        load_audio(tmp_path / "nope.wav")


def test_truncated_wav_names_the_file(tmp_path):
    path = tmp_path / "cut.wav"
    sf.write(path, _tone(), 16000, subtype="PCM_16")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # cut in the middle of the samples
    with pytest.raises(DataError, match=r"cut\.wav: truncated: \d+ of 8000 declared") as exc:
        load_audio(path)
    assert "\n" not in str(exc.value)


def test_truncated_header_and_garbage(tmp_path):
    path = tmp_path / "head.wav"
    sf.write(path, _tone(), 16000)
    path.write_bytes(path.read_bytes()[:30])
    with pytest.raises(DataError, match=r"head\.wav: unreadable audio file"):
        load_audio(path)
    junk = tmp_path / "junk.flac"
    junk.write_bytes(b"not audio at all" * 10)
    with pytest.raises(DataError, match=r"junk\.flac: unreadable"):
        load_audio(junk)


def test_truncated_flac(tmp_path):
    path = tmp_path / "cut.flac"
    sf.write(path, np.random.default_rng(0).uniform(-0.5, 0.5, 16000), 16000)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match=r"cut\.flac: (truncated|unreadable)"):
        load_audio(path)


def test_empty_audio(tmp_path):
    path = tmp_path / "empty.wav"
    sf.write(path, np.zeros(0), 16000)
    with pytest.raises(DataError, match=r"empty\.wav: audio file holds no samples"):
        load_audio(path)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_samples(tmp_path, bad):
    y = np.full(100, bad)
    y[:10] = 0.1
    path = tmp_path / "nan.wav"
    sf.write(path, y, 16000, subtype="FLOAT")
    with pytest.raises(DataError, match=r"nan\.wav: 90 of 100 samples are NaN or infinite"):
        load_audio(path)


def test_quality_warnings():
    y = _tone()
    assert check_audio_quality(y, 16000, "ok.wav") == []
    silent = check_audio_quality(y * 1e-4, 16000, "quiet.wav")
    assert len(silent) == 1 and silent[0].startswith("quiet.wav: audio is silent")
    assert "silent" in check_audio_quality(np.zeros(100), 16000)[0]
    clipped = np.clip(4 * y, -1.0, 1.0)
    msgs = check_audio_quality(clipped, 16000, "loud.wav")
    assert len(msgs) == 1 and msgs[0].startswith("loud.wav: audio is clipped")
    few = y.copy()
    few[:2] = 1.0  # two full-scale samples are not clipping
    assert check_audio_quality(few, 16000) == []


@pytest.mark.parametrize(("name", "duration"), [("arctic_a0007.wav", 4.0),
                                                ("arctic_a0009.wav", 3.095)])
def test_arctic_fixtures_load(fixtures_dir, name, duration):
    y, sr = load_audio(fixtures_dir / "arctic" / name)
    assert sr == 16000 and len(y) == pytest.approx(duration * sr, abs=1)
    assert check_audio_quality(y, sr) == []
    assert 0.1 < np.max(np.abs(y)) < 1.0


def test_real_recordings_in_three_formats(realdata_dir, caplog):
    speech = realdata_dir / "speech"
    ref, sr = load_audio(speech / "bobby.wav")
    assert sr == 48000 and ref.ndim == 1
    y32, sr32 = load_audio(speech / "bobby_32bit_48khz.wav")
    assert sr32 == 48000
    np.testing.assert_allclose(y32, ref, atol=2**-15)
    with caplog.at_level(logging.WARNING, logger="talkface.audio"):
        st, sr16 = load_audio(speech / "bobby_16bit_16khz_2ch.wav")
    assert sr16 == 16000 and st.ndim == 1 and "2 channels" in caplog.text
    up, _ = load_audio(speech / "bobby_16bit_16khz_2ch.wav", target_sr=48000)
    n = min(len(up), len(ref))
    assert abs(len(up) - len(ref)) <= 3
    assert np.corrcoef(up[:n], ref[:n])[0, 1] > 0.99
    for y, rate in ((ref, sr), (y32, sr32), (st, sr16)):
        assert check_audio_quality(y, rate) == []

"""Audio loading: WAV / FLAC (any integer or float sample format) to a mono float64 signal.

Every problem with a file is a :class:`talkface.errors.DataError` naming the file and the
problem in one line: missing, unreadable, truncated, empty, or with non-finite samples.

Public API
----------
load_audio            path -> (y (N,) float64, sr)
audio_rate            path -> the sampling rate its header declares (no samples read)
match_model_rate      (y, sr) -> (y, sr, notice): resampled to a model's training rate, or refused
check_audio_quality   (N,) -> list of one-line warnings (silent, clipped)
"""

from __future__ import annotations

import logging
import os
import struct
from pathlib import Path

import numpy as np
import soundfile as sf

from talkface.errors import DataError, ParameterError

__all__ = ["audio_rate", "check_audio_quality", "load_audio", "match_model_rate"]

logger = logging.getLogger(__name__)

#: peak below this (dBFS) counts as silent
SILENCE_DBFS = -60.0
#: a sample whose magnitude reaches this fraction of full scale counts as clipped
CLIP_LEVEL = 0.999
#: audio is reported clipped when more than this fraction of its samples are clipped ...
CLIP_FRACTION = 1e-3
#: ... and at least this many
CLIP_MIN_SAMPLES = 3
#: sampling rates accepted for speech (Hz): below 4 kHz there is no speech band left to analyse
MIN_RATE = 4000
MAX_RATE = 768_000
#: a file whose decoded samples would need more memory than this (float64) is refused
MAX_DECODED_BYTES = 2 << 30
#: speech below this fraction of a model's training rate lacks part of the band it learnt
MIN_RATE_FRACTION = 0.9
#: such speech is refused below this rate (telephone band), else upsampled with a warning
MIN_UPSAMPLED_RATE = 16000


def load_audio(path: str | Path, *, target_sr: int | None = None) -> tuple[np.ndarray, int]:
    """Read a WAV or FLAC file as a mono float64 signal in full-scale units.

    Parameters
    ----------
    path : str or Path
    target_sr : int, optional
        Resample to this rate (soxr, high quality); None keeps the file's rate.

    Returns
    -------
    y : ndarray of shape (N,), float64
        Integer formats are scaled to [-1, 1); float files are returned as stored.  Files with
        several channels are averaged to mono, which is logged (a corpus should be mono).
    sr : int
        Sampling rate of ``y``.

    Raises
    ------
    DataError
        The file is missing, unreadable, truncated (fewer samples than its header declares),
        holds no samples, or holds NaN / infinite samples.
    ParameterError
        ``target_sr`` is not a positive int.
    """
    path = Path(path)
    if target_sr is not None and (isinstance(target_sr, bool) or int(target_sr) != target_sr
                                  or target_sr <= 0):
        raise ParameterError(f"target_sr must be a positive int or None; got {target_sr!r}")
    data, sr = _read(path)
    if data.shape[1] > 1:
        logger.warning("%s: %d channels mixed down to mono", path, data.shape[1])
    y = data.mean(axis=1) if data.shape[1] > 1 else data[:, 0]
    if not np.all(np.isfinite(y)):
        n_bad = int(np.count_nonzero(~np.isfinite(y)))
        raise DataError(path, f"{n_bad} of {len(y)} samples are NaN or infinite")
    if target_sr is not None and int(target_sr) != sr:
        import soxr

        y = soxr.resample(y, sr, int(target_sr), quality="HQ").astype(np.float64)
        sr = int(target_sr)
    return np.ascontiguousarray(y, dtype=np.float64), int(sr)


def _read(path: Path) -> tuple[np.ndarray, int]:
    """(N, C) float64 and the rate, with every libsndfile failure turned into a DataError."""
    if not path.exists():
        raise DataError(path, "audio file not found")
    if not path.is_file():
        raise DataError(path, "not a regular file")
    try:
        info = sf.info(str(path))
    except (sf.LibsndfileError, RuntimeError, ValueError, TypeError, OSError) as exc:
        raise DataError(path, f"unreadable audio file ({_one_line(exc)})") from None
    _check_declared(path, info)
    try:
        data, sr = sf.read(str(path), dtype="float64", always_2d=True)
    except (sf.LibsndfileError, RuntimeError, ValueError, TypeError, OSError) as exc:
        raise DataError(path, f"unreadable audio file ({_one_line(exc)})") from None
    if data.shape[0] < info.frames:
        raise DataError(path, f"truncated: {data.shape[0]} of {info.frames} declared samples")
    declared = _wav_declared_frames(path)
    if declared is not None and data.shape[0] < declared:
        raise DataError(path, f"truncated: {data.shape[0]} of {declared} declared samples")
    if data.shape[0] == 0:
        raise DataError(path, "audio file holds no samples")
    return data, int(sr)


def _check_declared(path: Path, info) -> None:
    """Refuse, before any sample is decoded, a rate or size that makes no sense for speech."""
    sr, frames, channels = int(info.samplerate), int(info.frames), int(info.channels)
    if not MIN_RATE <= sr <= MAX_RATE:
        raise DataError(path, f"sampling rate {sr} Hz is not a speech recording's "
                              f"({MIN_RATE}-{MAX_RATE} Hz); is the header damaged?")
    need = frames * max(channels, 1) * 8
    if need > MAX_DECODED_BYTES:
        raise DataError(path, f"declares {frames} samples x {channels} channels "
                              f"({need / 2**30:.1f} GB decoded); refused before reading "
                              f"(talkface takes at most {MAX_DECODED_BYTES / 2**30:.0f} GB)")
    if channels < 1:
        raise DataError(path, "declares no audio channel")


def audio_rate(path: str | Path) -> int:
    """The sampling rate a WAV / FLAC header declares (Hz); no sample is read."""
    path = Path(path)
    try:
        return int(sf.info(str(path)).samplerate)
    except (sf.LibsndfileError, RuntimeError, ValueError, TypeError, OSError) as exc:
        raise DataError(path, f"unreadable audio file ({_one_line(exc)})") from None


def match_model_rate(y: np.ndarray, sr: int, model_rate: int | None,
                     path: str | Path | None = None) -> tuple[np.ndarray, int, str | None]:
    """Bring speech to the sampling rate a model was trained at.

    The acoustic features (LPC over the whole band) depend on the sampling rate, so speech at
    another rate drives the model with features it never saw. Speech at a higher rate is
    resampled down (soxr, high quality) with a one-line notice. Speech below
    ``MIN_RATE_FRACTION`` of the model's rate lacks the upper part of the band the model learnt
    (upsampling cannot restore it): below 16 kHz it is refused (a DataError), at 16 kHz or more
    it is upsampled with a warning that says so.

    Returns
    -------
    y : ndarray of shape (N',), sr : int, notice : str or None
    """
    if model_rate is None or int(model_rate) == int(sr):
        return y, int(sr), None
    prefix = f"{path}: " if path is not None else ""
    model_rate = int(model_rate)
    missing = sr < MIN_RATE_FRACTION * model_rate
    if missing and sr < MIN_UPSAMPLED_RATE:
        raise DataError(path, f"speech at {sr} Hz has no band above {sr / 2000:g} kHz, but the "
                              f"model was trained on {model_rate} Hz speech (band to "
                              f"{model_rate / 2000:g} kHz); record at >= {model_rate} Hz or "
                              "train a model on speech at this rate")
    import soxr

    out = soxr.resample(np.asarray(y, dtype=np.float64), int(sr), model_rate, quality="HQ")
    notice = f"{prefix}resampled from {sr} Hz to the model's training rate {model_rate} Hz"
    if missing:
        notice += (f"; the band above {sr / 2000:g} kHz the model learnt is missing, so the face "
                   "may not follow the speech (train a model on speech at this rate)")
    return np.ascontiguousarray(out, dtype=np.float64), model_rate, notice


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _wav_declared_frames(path: Path) -> int | None:
    """Frames a RIFF/WAVE header declares, or None when it is not a plain WAV or says 'unknown'.

    libsndfile silently shortens a WAV whose data chunk runs past the end of the file, so the
    declared chunk size is read here (only the chunk headers, no sample data).
    """
    with open(path, "rb") as fh:
        head = fh.read(12)
        if len(head) < 12 or head[:4] != b"RIFF" or head[8:12] != b"WAVE":
            return None
        block_align = None
        while True:
            chunk = fh.read(8)
            if len(chunk) < 8:
                return None
            cid, size = chunk[:4], struct.unpack("<I", chunk[4:])[0]
            if cid == b"fmt ":
                fmt = fh.read(size + (size & 1))
                if len(fmt) < 14:
                    return None
                block_align = struct.unpack("<H", fmt[12:14])[0]
                continue
            if cid == b"data":
                # 0 and 0xFFFFFFFF are what streaming writers leave when the length is unknown
                if block_align in (None, 0) or size in (0, 0xFFFFFFFF):
                    return None
                _check_after_data(path, fh, size, block_align)
                return size // block_align
            fh.seek(size + (size & 1), 1)


def _check_after_data(path: Path, fh, size: int, block_align: int) -> None:
    """Refuse a data chunk that declares less than the audio behind it.

    Chunks may follow the data chunk (LIST, id3, cue ...), each an ASCII id and a size that
    fits the file. Anything else behind a short data chunk is more audio the header does not
    count: libsndfile would silently read only the declared part (2 frames of a 2.4 s file).
    """
    start = fh.tell()
    end = os.fstat(fh.fileno()).st_size
    pos = start + size + (size & 1)
    if pos >= end - 1:
        return
    while pos + 8 <= end:
        fh.seek(pos)
        head = fh.read(8)
        cid, csize = head[:4], struct.unpack("<I", head[4:])[0]
        if not all(32 <= b < 127 for b in cid) or pos + 8 + csize > end + 1:
            trailing = end - start - size
            raise DataError(path, f"WAV data chunk declares {size} bytes but {trailing} more "
                                  f"bytes of audio follow it ({trailing // block_align} "
                                  "samples); the header is damaged")
        pos += 8 + csize + (csize & 1)


def check_audio_quality(y: np.ndarray, sr: int, path: str | Path | None = None) -> list[str]:
    """One-line warnings about a signal that loads but is unlikely to be usable speech.

    Parameters
    ----------
    y : ndarray of shape (N,)
        Mono signal in full-scale units, as :func:`load_audio` returns it.
    sr : int
        Its sampling rate (used for the clipped duration in the message).
    path : str or Path, optional
        Named at the start of every message.

    Returns
    -------
    list of str
        Empty for clean audio.  "silent" when the peak is below -60 dBFS; "clipped" when more
        than 0.1 % (and at least 3) of the samples reach 99.9 % of full scale.
    """
    y = np.asarray(y, dtype=np.float64)
    prefix = f"{path}: " if path is not None else ""
    if y.size == 0:
        return [f"{prefix}audio holds no samples"]
    out = []
    peak = float(np.max(np.abs(y)))
    peak_db = 20.0 * np.log10(peak) if peak > 0 else -np.inf
    if peak_db < SILENCE_DBFS:
        out.append(f"{prefix}audio is silent (peak {peak_db:.1f} dBFS < {SILENCE_DBFS:.0f} dBFS)")
    n_clip = int(np.count_nonzero(np.abs(y) >= CLIP_LEVEL))
    if n_clip >= CLIP_MIN_SAMPLES and n_clip > CLIP_FRACTION * y.size:
        out.append(
            f"{prefix}audio is clipped ({n_clip} samples, {100.0 * n_clip / y.size:.2f} %, "
            f"{1000.0 * n_clip / sr:.1f} ms at full scale)"
        )
    return out

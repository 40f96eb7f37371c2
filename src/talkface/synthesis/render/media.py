"""MP4 encoding and media probing with the ffmpeg binary of ``imageio-ffmpeg``.

Every MP4 talkface writes carries its mark in the file's ``comment`` tag (the iTunes-style
``moov/udta/meta/ilst/\u00a9cmt`` item ffmpeg writes for ``-metadata comment=``; players and
ffprobe show it as ``comment``)::

    talkface 0.1.0 sha256 <64 hex digits>

the SHA-256 of the whole file with these 64 digits read as zeros, written in place once ffmpeg
has finished (:func:`talkface.io.sign_file`). :func:`is_talkface_mp4` reads the boxes itself
(no ffprobe) and recomputes the digest, so a video another tool made from a talkface video
(ffmpeg copies the tags when it re-encodes, cuts or remuxes) is not taken for talkface's own.
"""

from __future__ import annotations

import errno
import os
import re
import signal
import struct
import subprocess
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any, cast

import numpy as np

from talkface.errors import DataError, ParameterError, TalkfaceError
from talkface.io import (
    DIGEST_BLANK,
    GENERATOR,
    atomic_output,
    file_sha256,
    is_generator,
    sign_file,
)

DEFAULT_FPS = 30.0


def _ffmpeg() -> str:
    try:
        import imageio_ffmpeg
    except ImportError as exc:
        raise TalkfaceError("video needs imageio-ffmpeg: pip install 'talkface[render]'") from exc
    return imageio_ffmpeg.get_ffmpeg_exe()


def write_mp4(path: str | Path, frames: Iterable[np.ndarray], *, fps: float = DEFAULT_FPS,
              audio: str | Path | None = None, audio_samples: np.ndarray | None = None,
              audio_rate: int | None = None) -> Path:
    """Encode RGB frames (H, W, 3) uint8 and the speech into an MP4 (H.264 + AAC, yuv420p).

    Parameters
    ----------
    path : str or Path
        Written to a temporary name beside it and renamed on success.
    frames : iterable of ndarray of shape (H, W, 3), uint8
        All of one size; H and W must be even (yuv420p).
    fps : float
    audio : str or Path, optional
        A speech file ffmpeg reads (wav, flac, ...).
    audio_samples : ndarray of shape (S,) or (S, C), optional
        Speech as samples instead of a file, with ``audio_rate``.
    """
    if audio is not None and audio_samples is not None:
        raise ParameterError("audio, audio_samples: give one of them, not both")
    path = Path(path)
    it = iter(frames)
    try:
        first = np.asarray(next(it))
    except StopIteration:
        raise ParameterError("frames: expected at least one frame") from None
    if first.ndim != 3 or first.shape[2] != 3 or first.dtype != np.uint8:
        raise ParameterError(f"frames: expected (H, W, 3) uint8, got {first.shape} {first.dtype}")
    h, w = first.shape[:2]
    if h % 2 or w % 2:
        raise ParameterError(f"frames: H and W must be even for yuv420p, got {w}x{h}")
    with tempfile.TemporaryDirectory() as tmpdir:
        if audio_samples is not None:
            if not audio_rate:
                raise ParameterError("audio_rate: required with audio_samples")
            import soundfile

            audio = Path(tmpdir) / "speech.wav"
            try:
                soundfile.write(audio, np.asarray(audio_samples, dtype=np.float32),
                                int(audio_rate))
            except (soundfile.LibsndfileError, OSError) as exc:  # full disk, size limit
                raise DataError(path, f"cannot write: the speech track's temporary file in "
                                      f"{tmpdir} failed ({exc}); no space left?") from None
        with atomic_output(path, suffix=".mp4") as tmp:
            cmd = [_ffmpeg(), "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
                   "-s", f"{w}x{h}", "-r", f"{fps:g}", "-i", "-"]
            if audio is not None:
                if not Path(audio).exists():
                    raise DataError(audio, "speech file not found")
                cmd += ["-i", str(audio), "-c:a", "aac", "-b:a", "160k", "-ac", "1"]
            cmd += ["-c:v", "libx264", "-preset", "veryfast", "-crf", "20", "-pix_fmt", "yuv420p",
                    "-metadata", f"comment={_mp4_comment(DIGEST_BLANK)}",
                    "-movflags", "+faststart", "-f", "mp4", str(tmp)]
            _pipe_frames(cmd, first, it, (h, w))
            _sign_mp4(tmp, path)
    return path


_MP4_MARK = re.compile(r"(\S+ \S+) sha256 ([0-9a-f]{64})")
#: the boxes on the way to the comment item; ``meta`` is a full box (4 bytes of version, flags)
_MP4_PATH = (b"moov", b"udta", b"meta", b"ilst", b"\xa9cmt", b"data")
_MP4_MAX_MOOV = 256 << 20


def _mp4_comment(digest: str) -> str:
    return f"{GENERATOR} sha256 {digest}"


def _mp4_children(buf: bytes, start: int, end: int) -> Iterator[tuple[bytes, int, int]]:
    """The boxes in ``buf[start:end]``: (type, payload start, box end)."""
    pos = start
    while pos + 8 <= end:
        size, kind = struct.unpack(">I4s", buf[pos:pos + 8])
        head = 8
        if size == 1 and pos + 16 <= end:
            size, head = struct.unpack(">Q", buf[pos + 8:pos + 16])[0], 16
        elif size == 0:
            size = end - pos
        if size < head or pos + size > end:
            return
        yield kind, pos + head, pos + size
        pos += size


def _mp4_comment_text(path: Path) -> tuple[int, bytes] | None:
    """An MP4's comment text and its file offset, from the top-level boxes and the ``moov``
    box (None when there is none)."""
    size = os.path.getsize(path)
    with open(path, "rb") as fh:
        pos = 0
        while pos + 8 <= size:
            fh.seek(pos)
            head = fh.read(16)
            length, kind = struct.unpack(">I4s", head[:8])
            skip = 8
            if length == 1 and len(head) == 16:
                length, skip = struct.unpack(">Q", head[8:16])[0], 16
            elif length == 0:
                length = size - pos
            if length < skip or pos + length > size:
                return None
            if kind == b"moov":
                if length > _MP4_MAX_MOOV:
                    return None
                fh.seek(pos)
                return _mp4_comment_item(fh.read(length), skip, pos)
            pos += length
    return None


def _mp4_comment_item(moov: bytes, skip: int, offset: int) -> tuple[int, bytes] | None:
    start, end = skip, len(moov)
    for kind in _MP4_PATH[1:]:
        for child, payload, child_end in _mp4_children(moov, start, end):
            if child == kind:
                start, end = payload + (4 if kind == b"meta" else 0), child_end
                break
        else:
            return None
    # a data box: 4 bytes of type (1 = UTF-8), 4 of locale, then the text
    if end - start < 8 or moov[start:start + 4] != b"\x00\x00\x00\x01":
        return None
    return offset + start + 8, moov[start + 8:end]


def _sign_mp4(tmp: Path, path: Path) -> None:
    """Write the file's digest over the blank in the comment tag ffmpeg wrote."""
    comment = _mp4_comment_text(tmp)
    blank = _mp4_comment(DIGEST_BLANK).encode()
    if comment is None or comment[1] != blank:
        raise DataError(path, "cannot write: ffmpeg wrote no comment tag where talkface "
                              "expects it")
    sign_file(tmp, comment[0] + len(blank) - len(DIGEST_BLANK))


def is_talkface_mp4(path: str | Path) -> bool:
    """True if ``path`` is an MP4 :func:`write_mp4` wrote and nothing changed since: its
    comment tag holds talkface's mark and the SHA-256 of the file as it is now."""
    path = Path(path)
    comment = _mp4_comment_text(path)
    if comment is None:
        return False
    m = _MP4_MARK.fullmatch(comment[1].decode("utf-8", "replace"))
    at = comment[0] + len(comment[1]) - len(DIGEST_BLANK)
    return (m is not None and is_generator(m.group(1)) and m.group(2) != DIGEST_BLANK
            and m.group(2) == file_sha256(path, blank=at))


def _pipe_frames(cmd: list[str], first: np.ndarray, rest: Iterator[np.ndarray],
                 shape: tuple[int, int]) -> None:
    """Run ffmpeg with raw frames on stdin; a failure raises with ffmpeg's own message."""
    with tempfile.TemporaryFile() as err:
        proc: subprocess.Popen[bytes] = subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=err)
        stdin = cast(IO[bytes], proc.stdin)  # a pipe: stdin=PIPE
        try:
            stdin.write(first.tobytes())
            for frame in rest:
                frame = np.asarray(frame)
                if frame.shape[:2] != shape:
                    raise ParameterError(f"frames: all frames must be {shape}, got {frame.shape}")
                stdin.write(np.ascontiguousarray(frame, dtype=np.uint8).tobytes())
        except BrokenPipeError:
            pass  # ffmpeg died; its exit status and message are reported below
        finally:
            stdin.close()
            code = proc.wait()
        if code != 0:
            err.seek(0)
            msg = err.read().decode(errors="replace").strip().splitlines()
            last = msg[-1] if msg else "no message"
            # a full disk or a file-size limit: an OSError, so the writer names the output
            if code == -signal.SIGXFSZ or "File too large" in last:
                raise OSError(errno.EFBIG, "File too large")
            if "No space left" in last:
                raise OSError(errno.ENOSPC, "No space left on device")
            raise TalkfaceError(f"ffmpeg failed ({code}): {last}")


def _speech_duration(audio: str | Path | None, audio_samples: np.ndarray | None,
                     audio_rate: int | None) -> float | None:
    if audio_samples is not None:
        if not audio_rate:
            raise ParameterError("audio_rate: required with audio_samples")
        return len(audio_samples) / float(audio_rate)
    if audio is not None:
        import soundfile

        try:
            return soundfile.info(str(audio)).duration
        except RuntimeError as exc:
            raise DataError(audio, f"unreadable speech file ({exc})") from None
    return None


_STREAM = re.compile(r"Stream #\d+:\d+.*?: (Video|Audio): (\w+)")
_DURATION = re.compile(r"Duration: (\d+):(\d+):(\d+\.\d+)")


def probe_media(path: str | Path) -> dict[str, Any]:
    """Streams and durations of a media file, from ``ffmpeg -i`` and a decode pass.

    Returns
    -------
    dict
        ``{"duration": s, "streams": [("video", "h264"), ("audio", "aac")],
        "video_frames": n, "video_duration": s, "audio_duration": s}``.
    """
    ffmpeg = _ffmpeg()
    info = subprocess.run([ffmpeg, "-hide_banner", "-i", str(path)], capture_output=True,
                          text=True).stderr
    m = _DURATION.search(info)
    if m is None:
        raise DataError(path, "not a media file ffmpeg can read")
    h, mi, sec = m.groups()
    streams = [(kind.lower(), codec) for kind, codec in _STREAM.findall(info)]
    out = {"duration": int(h) * 3600 + int(mi) * 60 + float(sec), "streams": streams}
    for kind, flag in (("video", "-an"), ("audio", "-vn")):
        if any(k == kind for k, _ in streams):
            dec = subprocess.run([ffmpeg, "-hide_banner", "-i", str(path), flag, "-f", "null",
                                  "-"], capture_output=True, text=True).stderr
            times = re.findall(r"time=(\d+):(\d+):(\d+\.\d+)", dec)
            hh, mm, ss = times[-1]
            out[f"{kind}_duration"] = int(hh) * 3600 + int(mm) * 60 + float(ss)
            if kind == "video":
                frames = re.findall(r"frame=\s*(\d+)", dec)
                out["video_frames"] = int(frames[-1])
    return out

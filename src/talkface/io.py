"""Model, transform and cache files: data, never code.

A talkface artefact is one ``.npz`` file (loaded with ``allow_pickle=False``) whose member
``__header__`` is a UTF-8 JSON document::

    {"format": "talkface", "kind": "dbn-model", "version": 1, "talkface_version": "0.1.0",
     "arrays": {"name": {"shape": [..], "dtype": "float64"}}, "sha256": "...", "meta": {...}}

``sha256`` covers every array's name, dtype, shape and bytes plus ``meta``, so a changed byte
anywhere is reported as corruption instead of silently giving other numbers.

Public API
----------
atomic_output   context manager: write to a temporary name in the target folder, fsync, rename
atomic_folder   the same for a folder output that replaces only a talkface folder of its kind
check_output_file, check_outputs, check_output_folder
                refuse, before the first write, an output that is an input, not a regular file,
                of another kind, unwritable, or an existing file or folder talkface did not
                create (a file is recognised by its format's recogniser; ``overwrite``)
GENERATOR       the generator mark talkface writes into its files ("talkface 0.1.0")
is_generator    a generator text of talkface's
mark_json, is_talkface_json
                a JSON document's generator mark (with a digest of the rest); recognise it
is_talkface_artifact
                an npz artefact of save_artifact whose checksum holds
file_sha256, sign_file
                a file's SHA-256 with its own digest blanked; write that digest into the file
save_artifact   write arrays + metadata under a kind and a format version
load_artifact   read them back, checking kind, version, shapes and checksum
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
import stat
import struct
import tempfile
import zipfile
import zlib
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from talkface import __version__
from talkface.errors import DataError, ModelFormatError, ParameterError, TalkfaceError

HEADER_KEY = "__header__"

#: the mark talkface writes in each format's own place for the program that wrote a file
#: (glTF ``asset.generator``, the MP4 ``comment`` tag, C3D ``MANUFACTURER:SOFTWARE``, a JSON
#: ``generator`` member); with a digest of the content where the format has room for one, so
#: that a file another tool rewrote with the mark copied along is not taken for talkface's
GENERATOR_NAME = "talkface"
GENERATOR = f"{GENERATOR_NAME} {__version__}"

#: the hint of a refusal to replace a file talkface did not write
OVERWRITE_HINT = "give another name, or add --overwrite to replace it"


@contextlib.contextmanager
def atomic_output(path: str | Path, suffix: str | None = None, *,
                  durable: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds.

    Nothing half-written is ever left under the final name: the block writes the temporary
    file, which is flushed to the disk (fsync) before it is renamed onto ``path`` (and the
    folder is synced so the rename survives a crash).  ``durable=False`` skips both syncs
    (about 6 ms of waiting per file on this project's disk): the rename is still atomic for
    every reader while the machine runs, but a crash of the machine may leave the file empty or
    torn, so it is only for files whose loss is harmless and detected, such as the feature
    cache (a torn artefact fails its checksum and is recomputed).  On an exception the
    temporary file is removed and the previous content of ``path`` (if any) is untouched.
    Only regular files are written: an existing ``path`` that is a folder, a device node, a
    FIFO or a socket is refused before anything is written. Every OSError (no space,
    permission, name too long, read-only disk) becomes a :class:`DataError` naming ``path``.
    """
    path = check_output_file(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(
            prefix=f".{path.name[:40]}.", suffix=suffix if suffix is not None else path.suffix,
            dir=path.parent,
        )
    except OSError as exc:
        raise _write_error(path, exc) from None
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if not tmp_path.is_file():
            raise DataError(path, "the writer produced no file")
        if durable:
            _fsync_file(tmp_path)
        os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes files private (0600)
        check_output_file(path)  # it may have become something else while we wrote
        _check_unchanged_since_checked(path)
        os.replace(tmp_path, path)
        _CHECKED.pop(os.path.realpath(path), None)
        if durable:
            _fsync_dir(path.parent)
    except OSError as exc:
        raise _write_error(path, exc, tmp_path) from None
    finally:
        with contextlib.suppress(OSError):
            if tmp_path.exists():
                tmp_path.unlink()


def _write_error(path: Path, exc: OSError, tmp: Path | None = None) -> DataError:
    """An OSError while writing ``path`` as one line naming the file the user gave."""
    culprit = exc.filename
    if culprit is None or (tmp is not None and Path(culprit) == tmp):
        culprit = path
    why = {errno.ENOSPC: "no space left on the disk",
           errno.EFBIG: "file too large (no space left or a file-size limit)",
           errno.EDQUOT: "disk quota exceeded",
           errno.EROFS: "read-only file system",
           errno.EACCES: "permission denied",
           errno.EPERM: "permission denied",
           errno.ENAMETOOLONG: "file name too long",
           errno.EISDIR: "is a folder, expected a file",
           errno.ENOTDIR: "a parent of the path is not a folder",
           errno.EEXIST: "exists"}.get(exc.errno or -1, exc.strerror or str(exc))
    return DataError(culprit, f"cannot write: {why}; nothing was written")


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # some file systems cannot open folders; the rename is done anyway
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def check_output_file(
    path: str | Path,
    *,
    inputs: Iterable[str | Path | None] = (),
    suffixes: tuple[str, ...] | None = None,
    what: str = "output",
    is_ours: Callable[[Path], bool] | None = None,
    overwrite: bool = False,
    hint: str = OVERWRITE_HINT,
) -> Path:
    """Refuse an output file talkface must not write, before anything is written.

    Refused (:class:`DataError` naming the path): an existing path that is not a regular file
    (a folder, a device node such as /dev/null, a FIFO), a path that resolves to one of
    ``inputs`` (the same file under any name, hard or symbolic link), a suffix outside
    ``suffixes`` (so a typo cannot overwrite a file of another kind), a parent that is a file,
    a name longer than the file system allows, a read-only or unwritable folder. A symbolic
    link to a regular file is followed: the file it points to is the target.

    With ``is_ours`` (a recogniser of talkface's own files of this kind, e.g.
    :func:`talkface.synthesis.export.is_talkface_glb`), an existing regular file is refused
    too unless ``is_ours(path)`` is true (talkface wrote it: a re-run replaces its own output)
    or ``overwrite`` (the user asked to replace it); the message ends with ``hint``. A
    recogniser that raises counts as "not ours". Without ``is_ours`` (the writers' own
    re-check in :func:`atomic_output`, after the command's check) ownership is not checked.

    Returns
    -------
    Path
        The path to write (the link target when ``path`` is a symbolic link).
    """
    path = Path(path)
    if str(path) in ("", "."):
        raise DataError(path, f"{what}: an empty file name")
    if path.is_symlink():
        path = Path(os.path.realpath(path))
    try:
        st = os.stat(path)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise _write_error(path, exc) from None
    if st is not None and not stat.S_ISREG(st.st_mode):
        kind = "a folder" if stat.S_ISDIR(st.st_mode) else "not a regular file"
        raise DataError(path, f"{what} is {kind}; talkface writes only regular files "
                              "(give a file name)")
    if suffixes is not None and path.suffix.lower() not in suffixes:
        raise DataError(path, f"{what} must end with {' or '.join(suffixes)}")
    for inp in inputs:
        if inp is not None and same_file(path, inp):
            raise DataError(path, f"{what} is the input {inp}; choose another output name")
    if st is not None and is_ours is not None and not overwrite and not _recognised(is_ours,
                                                                                   path):
        raise DataError(path, f"{what} exists and talkface did not write it (or it was "
                              f"changed since); nothing was changed ({hint})")
    _check_writable_parent(path, what)
    return path


def _recognised(is_ours: Callable[[Path], bool], path: Path) -> bool:
    """``is_ours(path)``, False when the recogniser fails on a file unlike any of talkface's."""
    try:
        return bool(is_ours(path))
    except Exception:  # noqa: BLE001 - a foreign file may break a recogniser in any way
        return False


def _check_writable_parent(path: Path, what: str) -> None:
    parent = path.parent
    while not parent.exists():  # mkdir will create the missing folders under the first one
        if parent.is_symlink() or parent == parent.parent:
            break
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise DataError(parent, f"{what}: a parent of {path} is a file, not a folder")
    try:
        name_max = os.pathconf(parent, "PC_NAME_MAX")
    except (OSError, ValueError):
        name_max = 255
    if len(os.fsencode(path.name)) > name_max - 12:  # room for the temporary name's affixes
        raise DataError(path, f"{what}: file name too long ({len(os.fsencode(path.name))} "
                              f"bytes; this file system allows {name_max - 12} here)")
    try:
        if os.statvfs(parent).f_flag & os.ST_RDONLY:
            raise DataError(path, f"cannot write: read-only file system ({parent})")
    except OSError:
        pass
    if not os.access(parent, os.W_OK | os.X_OK):
        raise DataError(path, f"cannot write: permission denied ({parent})")


def same_file(a: str | Path, b: str | Path) -> bool:
    """True if ``a`` and ``b`` name the same file (or folder) on disk, under any name."""
    a, b = Path(a), Path(b)
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


#: one output of a command: (path or None, accepted suffixes or None, the recogniser of
#: talkface's own files of its kind or None when the format has none)
OutputSpec = tuple[str | Path | None, tuple[str, ...] | None, Callable[[Path], bool] | None]


def check_outputs(
    outputs: Mapping[str, OutputSpec],
    inputs: Iterable[str | Path | None] = (),
    *,
    overwrite: bool = False,
    hint: str = OVERWRITE_HINT,
) -> None:
    """Check every output of a command before its first write (see :func:`check_output_file`).

    Parameters
    ----------
    outputs : mapping of option name to (path or None, accepted suffixes or None, recogniser)
        e.g. ``{"-o": ("talk.mp4", (".mp4",), is_talkface_mp4), "--markers": (None, (".c3d",),
        is_talkface_c3d)}``. An existing file is replaced only if its recogniser says
        talkface wrote it (a recogniser of None: never), or with ``overwrite``.
    inputs : iterable of paths
        Every file the command reads; no output may resolve to one of them.
    overwrite : bool
        Replace existing output files whoever wrote them (the user's ``--overwrite``).

    What each output was when checked is remembered until it is written: a file that another
    program creates or replaces under the name in the meantime is not replaced
    (:func:`atomic_output` refuses the rename, one line).
    """
    inputs = [p for p in inputs if p is not None]
    seen: dict[str, str] = {}
    checked: dict[str, tuple[int, int, int, int] | None] = {}
    for option, (path, suffixes, is_ours) in outputs.items():
        if path is None:
            continue
        target = check_output_file(path, inputs=inputs, suffixes=suffixes, what=option,
                                   is_ours=is_ours or _never, overwrite=overwrite, hint=hint)
        key = os.path.realpath(target)
        if key in seen:
            raise DataError(path, f"{option} and {seen[key]} name the same file")
        seen[key] = option
        checked[key] = _identity(target)
    _CHECKED.clear()
    _CHECKED.update(checked)


#: the outputs the last :func:`check_outputs` of this process passed: real path -> what was
#: there then (None: nothing; else device, inode, size, modification time). Until a file is
#: written, :func:`atomic_output` refuses to rename onto one of them if that changed since: a
#: file another program made or replaced under the output's name while the command worked is
#: kept, not replaced.
_CHECKED: dict[str, tuple[int, int, int, int] | None] = {}


def _identity(path: str | Path) -> tuple[int, int, int, int] | None:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns


def _check_unchanged_since_checked(path: Path) -> None:
    key = os.path.realpath(path)
    if key in _CHECKED and _identity(path) != _CHECKED[key]:
        raise DataError(path, "was created or changed by another program while talkface "
                              "worked; it was left as it is and the new output was not "
                              "written (give another name)")


def _never(path: Path) -> bool:
    """The recogniser of a format without a mark: no existing file is talkface's."""
    return False


def is_generator(text: object) -> bool:
    """True for a generator text talkface writes: ``talkface`` or ``talkface <version>``."""
    return isinstance(text, str) and (text == GENERATOR_NAME
                                      or text.startswith(GENERATOR_NAME + " "))


#: what a file's own digest is replaced by while its digest is computed
DIGEST_BLANK = "0" * 64


def file_sha256(path: str | Path, blank: int | None = None) -> str:
    """SHA-256 (hex) of a file, read in blocks; with ``blank``, the 64 bytes from that offset
    (where the file keeps its own digest) are read as :data:`DIGEST_BLANK`.

    A writer writes the file with the blank, computes this and writes the digest over the
    blank (:func:`sign_file`); a recogniser recomputes it: any other change to the file, by
    any tool, breaks it.
    """
    h = hashlib.sha256()
    pos = 0
    with open(path, "rb") as fh:
        while block := fh.read(1 << 20):
            if blank is not None and pos < blank + 64 and blank < pos + len(block):
                a, b = max(blank - pos, 0), min(blank + 64 - pos, len(block))
                block = block[:a] + DIGEST_BLANK[:b - a].encode() + block[b:]
            h.update(block)
            pos += len(block)
    return h.hexdigest()


def sign_file(path: str | Path, at: int) -> str:
    """Write the file's :func:`file_sha256` (blank at ``at``) over the 64 bytes at ``at``."""
    digest = file_sha256(path, blank=at)
    with open(path, "r+b") as fh:
        fh.seek(at)
        fh.write(digest.encode("ascii"))
    return digest


def _json_digest(doc: Mapping[str, Any]) -> str:
    rest = {k: v for k, v in doc.items() if k != "generator"}
    return hashlib.sha256(json.dumps(rest, sort_keys=True).encode("utf-8")).hexdigest()


def mark_json(doc: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of a JSON document with talkface's mark, ``"generator": {"name": "talkface",
    "version": ..., "sha256": ...}`` (the digest of the rest of the document, canonical JSON);
    readers that ignore unknown members read it as before."""
    out = {k: v for k, v in doc.items() if k != "generator"}
    out["generator"] = {"name": GENERATOR_NAME, "version": __version__,
                        "sha256": _json_digest(out)}
    return out


def is_talkface_json(path: str | Path) -> bool:
    """True if ``path`` is a JSON document :func:`mark_json` marked and nobody changed since
    (its digest holds: an edited copy with the mark left in is not talkface's)."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    if not isinstance(doc, dict):
        return False
    mark = doc.get("generator")
    return (isinstance(mark, dict) and mark.get("name") == GENERATOR_NAME
            and mark.get("sha256") == _json_digest(doc))


def is_talkface_artifact(path: str | Path) -> bool:
    """True if ``path`` is an artefact of :func:`save_artifact` (any kind or version) whose
    checksum holds."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            header = json.loads(_read_npz_header(fh, path))
        if not isinstance(header, dict) or header.get("format") != "talkface":
            return False
        load_artifact(path, kind=str(header.get("kind")), versions=int(header["version"]))
    except (TalkfaceError, OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile):
        return False
    return True


def _read_npz_header(fh, path: Path) -> bytes:
    """The bytes of an npz file's ``__header__`` member (ModelFormatError without one)."""
    with np.load(fh, allow_pickle=False) as z:
        if HEADER_KEY not in z.files:
            raise ModelFormatError(path, "not a talkface artefact (no header)")
        _check_member_sizes(z, path)
        return bytes(z[HEADER_KEY])


def folder_is(path: Path, marker: str, kind: str) -> bool:
    """True if folder ``path`` holds the JSON ``marker`` file of a talkface ``kind``."""
    try:
        doc = json.loads((path / marker).read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    return isinstance(doc, dict) and doc.get("format") == kind


def check_output_folder(path: str | Path, *, is_ours: Callable[[Path], bool], what: str,
                        inputs: Iterable[str | Path | None] = (), allow_empty: bool = True,
                        force_hint: str = "") -> Path:
    """Refuse a folder output that talkface would destroy or mix with someone else's files.

    Accepted: a path that does not exist; an empty folder (``allow_empty``); a folder that
    ``is_ours`` recognises (a talkface artefact of the same kind, by its header). Refused with
    one line: a file, a device node, any other folder (e.g. a corpus, or a folder holding the
    user's notes), a folder that is, contains or lies inside one of ``inputs``.
    """
    path = Path(path)
    if str(path) in ("", "."):
        raise DataError(path, f"{what}: give a folder name")
    for inp in inputs:
        if inp is None:
            continue
        inp_real, out_real = os.path.realpath(inp), os.path.realpath(path)
        if inp_real == out_real or inp_real.startswith(out_real.rstrip(os.sep) + os.sep):
            raise DataError(path, f"{what} would replace the input {inp}; choose another folder")
    if path.exists() or path.is_symlink():
        if not path.is_dir():
            raise DataError(path, f"{what} exists and is not a folder; give a folder name")
        try:
            empty = not any(path.iterdir())
        except OSError as exc:
            raise _write_error(path, exc) from None
        if not ((allow_empty and empty) or is_ours(path)):
            raise DataError(path, f"{what} exists and is not a talkface {what}; nothing was "
                                  f"changed (choose a new folder{force_hint})")
    _check_writable_parent(path / "x", what)
    return path


@contextlib.contextmanager
def atomic_folder(path: str | Path, *, is_ours: Callable[[Path], bool],
                  what: str) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; swap it in place of ``path`` on success.

    ``path`` is replaced only if it does not exist, is empty or ``is_ours`` (checked before
    and again just before the swap, see :func:`check_output_folder`); the previous folder is
    deleted only after the new one is in place. Files written inside go through
    :func:`atomic_output` (flushed); the folders are synced after the rename.
    """
    path = check_output_folder(path, is_ours=is_ours, what=what)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name[:40]}.", dir=path.parent))
    except OSError as exc:
        raise _write_error(path, exc) from None
    old: Path | None = None
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())
        check_output_folder(path, is_ours=is_ours, what=what)
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name[:40]}.old.", dir=path.parent))
            os.rmdir(old)
            os.replace(path, old)
        os.replace(tmp, path)
        _fsync_dir(path)
        _fsync_dir(path.parent)
    except OSError as exc:
        if old is not None and old.exists() and not path.exists():
            os.replace(old, path)  # put the previous folder back
        raise _write_error(path, exc) from None
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and old.exists() and path.exists():
            shutil.rmtree(old, ignore_errors=True)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _digest(arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    h.update(json.dumps(meta, sort_keys=True).encode())
    return h.hexdigest()


def save_artifact(
    path: str | Path,
    *,
    kind: str,
    version: int,
    arrays: Mapping[str, np.ndarray],
    meta: Mapping[str, Any] | None = None,
    compress: bool = True,
    durable: bool = True,
) -> Path:
    """Write ``arrays`` and JSON-serialisable ``meta`` to ``path`` atomically.

    Parameters
    ----------
    path : str or Path
        Target file; ``.npz`` is the conventional suffix.
    kind : str
        What the file holds (``"dbn-model"``, ``"optical-transform"``, ...); checked on load.
    version : int
        Format version of that kind; bump it whenever the layout changes.
    arrays : mapping of str to ndarray
        Numeric arrays only (object arrays are refused: they would need pickle).
    meta : mapping, optional
        Configuration and provenance; must be JSON-serialisable.
    compress : bool
        Deflate the members (``numpy.savez_compressed``); False stores them as they are
        (``numpy.savez``), for files written often and read back soon, such as the feature
        cache, whose float64 arrays deflate by about 13 % at the cost of most of the write
        time.  Either kind is read by :func:`load_artifact` (and by any npz reader).
    durable : bool
        False: not synced to the disk (:func:`atomic_output`), for a cache whose torn file
        is detected by its checksum.
    """
    meta = dict(meta or {})
    clean: dict[str, np.ndarray] = {}
    for name, a in arrays.items():
        a = np.asarray(a)
        if a.dtype.hasobject:
            raise ParameterError(f"array {name!r} has dtype object; artefacts hold numeric data "
                                 "only")
        if name == HEADER_KEY:
            raise ParameterError(f"array name {HEADER_KEY!r} is reserved")
        clean[name] = a
    header = {
        "format": "talkface",
        "kind": kind,
        "version": int(version),
        "talkface_version": __version__,
        "arrays": {n: {"shape": list(a.shape), "dtype": a.dtype.str} for n, a in clean.items()},
        "sha256": _digest(clean, meta),
        "meta": meta,
    }
    blob = np.frombuffer(json.dumps(header, sort_keys=True).encode("utf-8"), dtype=np.uint8)
    path = Path(path)
    with atomic_output(path, suffix=".npz", durable=durable) as tmp:
        with open(tmp, "wb") as fh:
            (np.savez_compressed if compress else np.savez)(fh, **{HEADER_KEY: blob}, **clean)
    return path


#: an artefact member declaring more than this many bytes is refused before it is read
MAX_MEMBER_BYTES = 2 << 30


def _check_member_sizes(z, path: Path) -> None:
    """Refuse an npz member whose .npy header declares more data than the member holds.

    numpy allocates the declared shape before reading a zip member; a damaged header could
    ask for terabytes. Only the .npy headers are read here.
    """
    from numpy.lib import format as npy

    for info in z.zip.infolist():
        with z.zip.open(info) as fh:
            version = npy.read_magic(fh)
            if version == (1, 0):
                shape, _, dtype = npy.read_array_header_1_0(fh)
            else:
                shape, _, dtype = npy.read_array_header_2_0(fh)
        if dtype.hasobject:
            raise ModelFormatError(path, f"member {info.filename!r} holds Python objects")
        need = int(np.prod(shape, dtype=object)) * dtype.itemsize
        if need > MAX_MEMBER_BYTES or need > info.file_size:
            raise ModelFormatError(path, f"member {info.filename!r} declares {need} bytes of "
                                         f"data but holds {info.file_size}")


def load_artifact(
    path: str | Path, *, kind: str, versions: tuple[int, ...] | int
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read an artefact written by :func:`save_artifact`.

    Returns
    -------
    arrays : dict of str to ndarray
    meta : dict
        The ``meta`` mapping given at save time.

    Raises
    ------
    ModelFormatError
        Not a talkface artefact, another kind, an unsupported version, shapes that differ from
        the header, or a checksum mismatch (the file was modified or truncated).
    """
    path = Path(path)
    accepted = (versions,) if isinstance(versions, int) else tuple(versions)
    try:
        # the file is opened here, not by np.load: np.load leaks its handle when the zip
        # directory of a truncated file is unreadable
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            files = set(z.files)
            if HEADER_KEY not in files:
                raise ModelFormatError(path, "not a talkface artefact (no header)")
            _check_member_sizes(z, path)
            header = json.loads(bytes(z[HEADER_KEY]).decode("utf-8"))
            arrays = {n: z[n] for n in files - {HEADER_KEY}}
    except ModelFormatError:
        raise
    except FileNotFoundError:
        raise ModelFormatError(path, "file not found") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, UnicodeDecodeError,
            zlib.error, KeyError, RuntimeError, NotImplementedError, struct.error,
            OverflowError, TypeError, IndexError) as exc:
        # RuntimeError: a member flagged encrypted; NotImplementedError: another compression
        raise ModelFormatError(path, f"unreadable or corrupted artefact "
                                     f"({' '.join(str(exc).split())[:200]})") from None
    if not isinstance(header, dict):
        raise ModelFormatError(path, "not a talkface artefact (the header is not a table)")
    if header.get("format") != "talkface":
        raise ModelFormatError(path, "not a talkface artefact")
    if header.get("kind") != kind:
        raise ModelFormatError(path, f"holds a {header.get('kind')!r}, expected a {kind!r}")
    if header.get("version") not in accepted:
        raise ModelFormatError(
            path,
            f"format version {header.get('version')} of {kind!r} is not supported "
            f"(this talkface reads {', '.join(map(str, accepted))}); regenerate the file",
        )
    declared = header.get("arrays", {})
    if set(declared) != set(arrays):
        raise ModelFormatError(path, "arrays differ from those the header lists")
    for n, spec in declared.items():
        if list(arrays[n].shape) != spec["shape"] or arrays[n].dtype.str != spec["dtype"]:
            raise ModelFormatError(path, f"array {n!r} has another shape or dtype than declared")
    meta = header.get("meta", {})
    if _digest(arrays, meta) != header.get("sha256"):
        raise ModelFormatError(path, "checksum mismatch: the file was modified or corrupted")
    return arrays, meta

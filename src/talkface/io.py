"""Model, transform and cache files: data, never code.

A talkface artefact is one ``.npz`` file (loaded with ``allow_pickle=False``) whose member
``__header__`` is a UTF-8 JSON document::

    {"format": "talkface", "kind": "dbn-model", "version": 1, "talkface_version": "0.1.0",
     "arrays": {"name": {"shape": [..], "dtype": "float64"}}, "sha256": "...", "meta": {...}}

``sha256`` covers every array's name, dtype, shape and bytes plus ``meta``, so a changed byte
anywhere is reported as corruption instead of silently giving other numbers.

Public API
----------
atomic_output   context manager: write to a temporary name in the target folder, rename on success
save_artifact   write arrays + metadata under a kind and a format version
load_artifact   read them back, checking kind, version, shapes and checksum
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
import zipfile
import zlib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from talkface import __version__
from talkface.errors import ModelFormatError, ParameterError

HEADER_KEY = "__header__"


@contextlib.contextmanager
def atomic_output(path: str | Path, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds.

    Nothing half-written is ever left under the final name: on an exception the temporary file
    is removed and the previous content of ``path`` (if any) is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.name}.", suffix=suffix if suffix is not None else path.suffix,
        dir=path.parent,
    )
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if tmp_path.exists():  # mkstemp makes files private (0600); give them the usual mode
            os.chmod(tmp_path, 0o666 & ~_umask())
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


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
    with atomic_output(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **{HEADER_KEY: blob}, **clean)
    return path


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
            header = json.loads(bytes(z[HEADER_KEY]).decode("utf-8"))
            arrays = {n: z[n] for n in files - {HEADER_KEY}}
    except ModelFormatError:
        raise
    except FileNotFoundError:
        raise ModelFormatError(path, "file not found") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, UnicodeDecodeError,
            zlib.error, KeyError) as exc:
        raise ModelFormatError(path, f"unreadable or corrupted artefact ({exc})") from None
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

"""Corpus files in the formats labs use: FLAC, C3D, Praat TextGrid, corpus.toml."""

from __future__ import annotations

import os
from pathlib import Path

import ezc3d
import numpy as np
import soundfile as sf
from praatio import textgrid


def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.name}.part{path.suffix}")


def write_flac(path: Path, y: np.ndarray, sr: int) -> Path:
    tmp = _tmp(path)
    sf.write(str(tmp), y, sr, format="FLAC", subtype="PCM_16")
    return tmp


def write_c3d(path: Path, markers_mm: np.ndarray, labels: list[str], rate: float) -> Path:
    """(T, M, 3) mm, NaN = missing -> C3D (float, residual -1 where missing)."""
    T, M, _ = markers_mm.shape
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [float(rate)]
    c["parameters"]["POINT"]["LABELS"]["value"] = list(labels)
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    pts = np.ones((4, M, T))
    pts[:3] = np.transpose(markers_mm, (2, 1, 0))
    missing = np.isnan(markers_mm).any(axis=2).T  # (M, T)
    pts[:3, missing] = np.nan
    c["data"]["points"] = pts
    res = np.zeros((1, M, T))
    res[0, missing] = -1.0
    c["data"]["meta_points"]["residuals"] = res
    tmp = _tmp(path)
    c.write(str(tmp))
    return tmp


def write_textgrid(path: Path, phones: list[str], bounds: np.ndarray, tier: str = "phones") -> Path:
    entries = [(float(a), float(b), p) for p, a, b in zip(phones, bounds[:-1], bounds[1:],
                                                          strict=True)]
    tg = textgrid.Textgrid()
    tg.addTier(textgrid.IntervalTier(tier, entries, 0.0, float(bounds[-1])))
    tmp = _tmp(path)
    tg.save(str(tmp), format="short_textgrid", includeBlankSpaces=True)
    return tmp


def commit(tmps: list[Path], finals: list[Path]) -> None:
    """Rename temporaries onto their final names; the last one marks the utterance done."""
    for t, f in zip(tmps, finals, strict=True):
        os.replace(t, f)


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(type(v))


def write_toml(path: Path, doc: dict) -> None:
    """A small TOML writer: top-level scalars, then one table per dict (one level deep)."""
    lines = []
    for k, v in doc.items():
        if not isinstance(v, dict):
            lines.append(f"{k} = {toml_value(v)}")
    for k, v in doc.items():
        if isinstance(v, dict):
            lines.append(f"\n[{k}]")
            for kk, vv in v.items():
                lines.append(f"{kk} = {toml_value(vv)}")
    tmp = _tmp(path)
    tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    os.replace(tmp, path)

"""Readers and writers for the formats labs use, through maintained libraries.

* C3D (motion capture; Vicon, Qualisys, OptiTrack, Optotrak export it) via ezc3d. Points are
  returned as (T, M, 3) float64 in millimetres whatever the file's POINT:UNITS (m, cm, mm; one
  unit or one per marker), with NaN where the residual is negative (the C3D convention for a
  missing sample) or the coordinates are not finite.
* Praat TextGrid (short and long text format) via praatio; the phone tier is chosen by name.
* HTK label files: ``start end label`` per line in 100 ns units; HTS full-context names such
  as ``x^x-sil+ao=th@x_x/...`` are reduced to their centre phone.

Every reader raises :class:`talkface.errors.DataError` naming the file and the problem.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from talkface.errors import DataError, ParameterError
from talkface.io import atomic_output

log = logging.getLogger(__name__)

_UNIT_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "dm": 100.0, "in": 25.4}
HTK_UNITS_PER_S = 1e7


@dataclass(frozen=True)
class MarkerData:
    """Marker trajectories from a C3D file.

    Attributes
    ----------
    points : ndarray of shape (T, M, 3)
        Positions in mm; NaN where a marker was not seen.
    labels : list of str, length M
    rate : float
        Frame rate in Hz.
    """

    points: np.ndarray
    labels: list[str]
    rate: float

    @property
    def n_frames(self) -> int:
        return int(self.points.shape[0])

    @property
    def duration(self) -> float:
        return self.n_frames / self.rate

    def select(self, labels: list[str]) -> np.ndarray:
        """(T, len(labels), 3) points of the named markers, in the order given."""
        idx = {lab: i for i, lab in enumerate(self.labels)}
        return self.points[:, [idx[lab] for lab in labels]]


@dataclass(frozen=True)
class Segment:
    """One labelled interval in seconds: [start, end)."""

    label: str
    start: float
    end: float


def _param(c3d, group: str, name: str, default=None):
    try:
        return c3d["parameters"][group][name]["value"]
    except KeyError:
        return default


def read_c3d(path: str | Path) -> MarkerData:
    """Read marker trajectories from a C3D file (see the module docstring for conventions)."""
    import ezc3d

    path = Path(path)
    if not path.is_file():
        raise DataError(path, "file not found")
    try:
        c = ezc3d.c3d(str(path))
    except Exception as exc:  # ezc3d raises plain RuntimeError/IOError on bad files
        why = str(exc).strip() or type(exc).__name__
        raise DataError(path, f"not a readable C3D file ({why})") from None
    pts = np.asarray(c["data"]["points"], dtype=float)
    if pts.ndim != 3 or pts.shape[0] < 3:
        raise DataError(path, "C3D file holds no 3-D point data")
    n_markers = pts.shape[1]
    labels = [str(s).strip() for s in (_param(c, "POINT", "LABELS", []) or [])]
    for extra in ("LABELS2", "LABELS3", "LABELS4"):
        labels += [str(s).strip() for s in (_param(c, "POINT", extra, []) or [])]
    labels = labels[:n_markers]
    if len(labels) < n_markers or any(not lab for lab in labels):
        raise DataError(path, f"C3D file has {n_markers} markers but "
                              f"{sum(bool(lab) for lab in labels)} labels (POINT:LABELS)")
    if len(set(labels)) != len(labels):
        dup = sorted({lab for lab in labels if labels.count(lab) > 1})
        raise DataError(path, f"duplicate marker labels: {', '.join(dup)}")
    rate = _param(c, "POINT", "RATE", [0.0])
    rate = float(rate[0]) if len(rate) else 0.0
    if not rate > 0:
        raise DataError(path, "C3D POINT:RATE is missing or not positive")
    xyz = np.transpose(pts[:3], (2, 1, 0)).copy()  # (T, M, 3)
    res = c["data"].get("meta_points", {}).get("residuals")
    if res is not None and np.size(res):
        missing = np.asarray(res)[0].T < 0  # (T, M)
        xyz[missing] = np.nan
    xyz[~np.isfinite(xyz)] = np.nan
    units = [str(u).strip().lower() for u in (_param(c, "POINT", "UNITS", ["mm"]) or ["mm"])]
    scale = np.ones(n_markers)
    for m in range(n_markers):
        u = units[m] if len(units) == n_markers else units[0]
        if u not in _UNIT_TO_MM:
            raise DataError(path, f"unknown POINT:UNITS {u!r} (expected mm, cm or m)")
        scale[m] = _UNIT_TO_MM[u]
    xyz *= scale[None, :, None]
    return MarkerData(points=xyz, labels=labels, rate=rate)


def write_c3d(path: str | Path, points: np.ndarray, labels: list[str], rate: float) -> Path:
    """Write (T, M, 3) positions in mm (NaN = missing, residual -1) to a C3D file atomically."""
    import ezc3d

    points = np.asarray(points, dtype=float)
    if points.ndim != 3 or points.shape[2] != 3 or points.shape[1] != len(labels):
        raise ParameterError(f"points must be (T, {len(labels)}, 3); got {points.shape}")
    T, M, _ = points.shape
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [float(rate)]
    c["parameters"]["POINT"]["LABELS"]["value"] = list(labels)
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    data = np.ones((4, M, T))
    data[:3] = np.transpose(points, (2, 1, 0))
    missing = ~np.isfinite(points).all(axis=2).T
    data[:3, missing] = np.nan
    c["data"]["points"] = data
    res = np.zeros((1, M, T))
    res[0, missing] = -1.0
    c["data"]["meta_points"]["residuals"] = res
    path = Path(path)
    with atomic_output(path, suffix=".c3d") as tmp:
        c.write(str(tmp))
    return path


_HTS_CENTRE = re.compile(r"^[^-]*-([^+]+)\+")


def centre_phone(label: str) -> str:
    """Reduce an HTS full-context label to its centre phone; plain labels pass through."""
    m = _HTS_CENTRE.match(label)
    return m.group(1) if m else label


def read_htk_lab(path: str | Path) -> list[Segment]:
    """Read an HTK label file (``start end label``, 100 ns units) into segments in seconds."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except FileNotFoundError:
        raise DataError(path, "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(path, f"unreadable label file ({exc})") from None
    segs: list[Segment] = []
    for n, line in enumerate(text.splitlines(), 1):
        fields = line.split()
        if not fields or fields[0] == ".":  # HTK master-label-file terminator
            continue
        if len(fields) < 3:
            raise DataError(path, f"line {n}: expected 'start end label', got {line.strip()!r}")
        try:
            start, end = int(fields[0]) / HTK_UNITS_PER_S, int(fields[1]) / HTK_UNITS_PER_S
        except ValueError:
            raise DataError(path, f"line {n}: times must be integers in 100 ns units") from None
        if end < start:
            raise DataError(path, f"line {n}: end {end:.4f} s before start {start:.4f} s")
        segs.append(Segment(centre_phone(fields[2]), start, end))
    if not segs:
        raise DataError(path, "no labels in file")
    return segs


def write_htk_lab(path: str | Path, segments: list[Segment]) -> Path:
    """Write segments as an HTK label file (100 ns units) atomically."""
    lines = [f"{round(s.start * HTK_UNITS_PER_S)} {round(s.end * HTK_UNITS_PER_S)} {s.label}"
             for s in segments]
    path = Path(path)
    with atomic_output(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


PHONE_TIER_NAMES = ("phones", "phone", "phonemes", "phoneme", "segments", "segment")


def read_textgrid(path: str | Path, tier: str | None = None,
                  empty_label: str = "sil") -> list[Segment]:
    """Read the phone tier of a Praat TextGrid (short or long format).

    Parameters
    ----------
    tier : str, optional
        Tier name. By default the first interval tier named like a phone tier
        (phones, phone, phonemes, segments, ...), or the only interval tier.
    empty_label : str
        Label given to empty intervals (Praat leaves silence unlabelled).
    """
    from praatio import textgrid

    path = Path(path)
    if not path.is_file():
        raise DataError(path, "file not found")
    try:
        tg = textgrid.openTextgrid(str(path), includeEmptyIntervals=True)
    except Exception as exc:
        raise DataError(path, f"not a readable TextGrid ({str(exc).strip()[:120]})") from None
    interval_tiers = [n for n in tg.tierNames if tg.getTier(n).entryType.__name__ == "Interval"]
    if tier is None:
        named = [n for n in interval_tiers if n.strip().lower() in PHONE_TIER_NAMES]
        if named:
            tier = named[0]
        elif len(interval_tiers) == 1:
            tier = interval_tiers[0]
        else:
            raise DataError(path, f"no phone tier found (interval tiers: "
                                  f"{', '.join(interval_tiers) or 'none'}); "
                                  "name one in corpus.toml")
    elif tier not in tg.tierNames:
        raise DataError(path, f"no tier named {tier!r} (tiers: {', '.join(tg.tierNames)})")
    t = tg.getTier(tier)
    segs: list[Segment] = []
    cursor = float(t.minTimestamp)
    # Praat tiers cover their whole range; files written by other tools may leave unlabelled
    # stretches out, so gaps are filled with silence to keep the segmentation contiguous.
    for e in t.entries:
        if e.start > cursor + 1e-9:
            segs.append(Segment(empty_label, cursor, float(e.start)))
        segs.append(Segment(e.label.strip() or empty_label, float(e.start), float(e.end)))
        cursor = float(e.end)
    if segs and t.maxTimestamp > cursor + 1e-9:
        segs.append(Segment(empty_label, cursor, float(t.maxTimestamp)))
    if not segs:
        raise DataError(path, f"tier {tier!r} is empty")
    return segs


def write_textgrid(path: str | Path, segments: list[Segment], tier: str = "phones") -> Path:
    """Write segments as a one-tier Praat TextGrid (short text format) atomically."""
    from praatio import textgrid

    tg = textgrid.Textgrid()
    start, end = min(s.start for s in segments), max(s.end for s in segments)
    tg.addTier(textgrid.IntervalTier(tier, [(s.start, s.end, s.label) for s in segments],
                                     min(0.0, start), end))
    path = Path(path)
    with atomic_output(path, suffix=".TextGrid") as tmp:
        tg.save(str(tmp), format="short_textgrid", includeBlankSpaces=True)
    return path


def read_labels(path: str | Path, tier: str | None = None) -> list[Segment]:
    """Read phone labels from a ``.TextGrid`` or an HTK ``.lab`` file, by suffix."""
    path = Path(path)
    if path.suffix.lower() == ".textgrid":
        return read_textgrid(path, tier=tier)
    if path.suffix.lower() in (".lab", ".rec", ".mlf"):
        return read_htk_lab(path)
    raise DataError(path, "unknown label format (expected .TextGrid or .lab)")


def read_pairs(path: str | Path, what: str, expected: str) -> list[tuple[int, str, str]]:
    """A text file of two-column lines (``#`` starts a comment, blank lines skipped), e.g. a
    phone map (``label phone``) or a marker map (``marker point``): ``-> [(line number, first,
    second)]``.

    Raises
    ------
    DataError
        The file is missing or unreadable (``what`` names it, e.g. ``"phone map"``), or a line
        does not have two columns (``expected`` says what it should hold).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataError(path, "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(path, f"unreadable {what} ({exc})") from None
    out: list[tuple[int, str, str]] = []
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 2:
            raise DataError(path, f"line {n}: expected {expected}, got {line!r}")
        out.append((n, parts[0], parts[1]))
    return out

"""Edits of VocalTractLab gestural scores: token-to-token timing variation.

VTL's gesture rules put every lip gesture at a fixed offset from its segment, so on a plain VTL
corpus the lead of the lips before bilabials is almost constant. Real talkers vary it. Here,
before synthesis, each tier of the score is re-timed (seeded):

* the lip tier as a whole is shifted by a per-utterance lead/lag ``lip_shift_s`` (positive = the
  lips move earlier than the other tiers);
* every lip constriction gesture moves as a whole by a per-token jitter, and its time constant
  is scaled per token; a slower movement also starts earlier, so the acoustic closure stays
  near its place while the visible closing onset moves ahead of it (the lead varies);
* the other tiers get a smaller boundary jitter and time-constant scaling.

Audio and geometry both come from the same edited score, so they stay consistent. Phone labels
follow the acoustics: the label of a bilabial segment moves with the measured closure and
release (lip distance LD crossing 1 mm) of the edited score against the unedited one, and the
label of a labiodental moves with its lip gesture; all other boundaries stay where VTL's
segmentation put them (the acoustic landmarks of those segments are not on the lip tier).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass

import numpy as np

LIP_TIER = "lip-gestures"
MIN_GESTURE_S = 0.010
MIN_TIME_CONSTANT_S = 0.006
LEAD_PER_TC = 4.0  # a critically damped 3rd-order target approach takes ~4 tc to get close
# Only the supralaryngeal tiers are re-timed: VTL rejects edited glottal, velic and
# lung-pressure scores as "out of range" (their gesture timing is tied to the source model).
EDITED_TIERS = {"vowel-gestures", "lip-gestures", "tongue-tip-gestures", "tongue-body-gestures"}
BILABIALS = {"p", "b", "m"}
LABIODENTALS = {"f", "v", "pf"}


@dataclass(frozen=True)
class TimingConfig:
    enabled: bool = True
    lip_shift_sd_s: float = 0.020      # per-utterance lip lead/lag
    lip_jitter_sd_s: float = 0.008     # per-gesture jitter on the lip tier (whole gesture)
    # per-gesture time-constant factor (log-uniform)
    lip_tc_range: tuple[float, float] = (0.5, 2.5)
    other_jitter_sd_s: float = 0.005
    other_tc_range: tuple[float, float] = (0.8, 1.25)

    def to_dict(self) -> dict:
        return asdict(self)


def _boundaries(seq: ET.Element) -> np.ndarray:
    d = np.array([float(g.get("duration_s")) for g in seq.findall("gesture")])
    return np.concatenate([[0.0], np.cumsum(d)])


def _set_durations(seq: ET.Element, bounds: np.ndarray) -> None:
    for g, d in zip(seq.findall("gesture"), np.diff(bounds), strict=True):
        g.set("duration_s", f"{d:.6f}")


def _rebound(bounds: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """Move interior boundaries by ``shift``, keeping the order, the total and a minimum length.

    The minimum of a gesture is MIN_GESTURE_S or its original duration if that was shorter
    (VTL writes a few 3 ms gestures; those are kept, not stretched).
    """
    b = bounds.copy()
    b[1:-1] += shift
    min_d = np.minimum(np.diff(bounds), MIN_GESTURE_S)
    n = len(b) - 1
    for i in range(1, n):  # forward pass: minimum duration
        b[i] = max(b[i], b[i - 1] + min_d[i - 1])
    b[-1] = bounds[-1]
    for i in range(n - 1, 0, -1):  # backward pass: keep the end fixed
        b[i] = min(b[i], b[i + 1] - min_d[i])
    return b


def _lip_tier_bounds(seq: ET.Element, rng: np.random.Generator, cfg: TimingConfig,
                     lip_shift: float) -> tuple[np.ndarray, np.ndarray]:
    """New boundaries and time-constant factors for the lip tier.

    Each constriction gesture moves as a whole (per-utterance shift + per-token jitter), so
    closures stay complete; a time-constant factor f > 1 (a slower movement) also starts the
    gesture earlier by LEAD_PER_TC * (f - 1) * tc, keeping the acoustic closure near its place
    while the visible closing onset moves ahead of it: this is what varies the lip lead.
    """
    gestures = seq.findall("gesture")
    b = _boundaries(seq)
    n = len(gestures)
    factors = np.exp(rng.uniform(np.log(cfg.lip_tc_range[0]), np.log(cfg.lip_tc_range[1]), n))
    jitter = rng.normal(0.0, cfg.lip_jitter_sd_s, n)
    active = np.array([g.get("neutral") != "1" for g in gestures])
    start, end = b[:-1].copy(), b[1:].copy()
    for j, g in enumerate(gestures):
        if not active[j]:
            factors[j] = 1.0
            continue
        tc = float(g.get("time_constant_s"))
        start[j] += -lip_shift + jitter[j] - LEAD_PER_TC * (factors[j] - 1.0) * tc
        end[j] += -lip_shift + jitter[j]
    new = b.copy()
    for i in range(1, n):  # boundary between gesture i-1 and gesture i
        if active[i - 1] and active[i]:
            new[i] = 0.5 * (end[i - 1] + start[i])
        elif active[i]:
            new[i] = start[i]
        elif active[i - 1]:
            new[i] = end[i - 1]
    return _rebound(b, new[1:-1] - b[1:-1]), factors


def edit_score(xml_text: str, rng: np.random.Generator, cfg: TimingConfig) -> tuple[str, dict]:
    """Return the edited score and a record of the edits (for the truth file)."""
    root = ET.fromstring(xml_text)
    record: dict = {"lip_shift_s": 0.0, "lip_boundary_shift_s": [], "lip_tc_factors": []}
    if not cfg.enabled:
        return xml_text, record
    lip_shift = float(rng.normal(0.0, cfg.lip_shift_sd_s))
    record["lip_shift_s"] = lip_shift
    for seq in root.findall("gesture_sequence"):
        gestures = seq.findall("gesture")
        if len(gestures) == 0 or seq.get("type") not in EDITED_TIERS:
            continue
        bounds = _boundaries(seq)
        if seq.get("type") == LIP_TIER:
            new, factors = _lip_tier_bounds(seq, rng, cfg, lip_shift)
            record["lip_boundary_shift_s"] = (new - bounds)[1:-1].round(6).tolist()
            record["lip_tc_factors"] = factors.round(4).tolist()
        else:
            lo, hi = cfg.other_tc_range
            new = _rebound(bounds, rng.normal(0.0, cfg.other_jitter_sd_s, len(bounds) - 2))
            factors = np.exp(rng.uniform(np.log(lo), np.log(hi), len(gestures)))
        _set_durations(seq, new)
        for g, f in zip(gestures, factors, strict=True):
            tc = float(g.get("time_constant_s"))
            g.set("time_constant_s", f"{max(MIN_TIME_CONSTANT_S, tc * f):.6f}")
    return ET.tostring(root, encoding="unicode"), record


def lip_gesture_intervals(xml_text: str) -> list[tuple[str, float, float]]:
    """(value, start, end) of every non-neutral lip gesture."""
    root = ET.fromstring(xml_text)
    out = []
    for seq in root.findall("gesture_sequence"):
        if seq.get("type") != LIP_TIER:
            continue
        b = _boundaries(seq)
        for g, s, e in zip(seq.findall("gesture"), b[:-1], b[1:], strict=True):
            if g.get("neutral") != "1" and g.get("value"):
                out.append((g.get("value"), float(s), float(e)))
    return out


CLOSED_LD_CM = 0.1  # below 1 mm of lip distance the lip tube is acoustically closed


def closures(ld: np.ndarray, rate: float) -> list[tuple[float, float]]:
    """Intervals (s) where the lip distance LD is below CLOSED_LD_CM (lips closed or nearly)."""
    closed = ld <= CLOSED_LD_CM
    edges = np.flatnonzero(np.diff(closed.astype(int)))
    out = []
    start = 0.0 if closed[0] else None
    for e in edges:
        t = (e + 1) / rate
        if closed[e + 1]:
            start = t
        elif start is not None:
            out.append((start, t))
            start = None
    if start is not None:
        out.append((start, len(ld) / rate))
    return out


def _nearest(intervals, t0: float, t1: float):
    best, best_overlap = None, 0.0
    for s, e in intervals:
        ov = min(e, t1 + 0.05) - max(s, t0 - 0.05)
        if ov > best_overlap:
            best, best_overlap = (s, e), ov
    return best


def adjust_labels(
    phones: list[str], bounds: np.ndarray,
    ld_plain: np.ndarray, ld_edit: np.ndarray, rate: float,
    gest_plain: list, gest_edit: list,
) -> np.ndarray:
    """Move label boundaries of lip-constriction segments with their acoustic landmarks.

    A boundary gets the mean of the shifts proposed for it: the start of a bilabial moves with
    the closure onset, its end with the release (a cluster such as /m p/ shares one closure, so
    its inner boundary gets the mean of the two); labiodentals move with their lip gesture.
    """
    proposals: dict[int, list[float]] = {}
    cl_plain, cl_edit = closures(ld_plain, rate), closures(ld_edit, rate)
    for i, p in enumerate(phones):
        t0, t1 = bounds[i], bounds[i + 1]
        if p in BILABIALS:
            a, b = _nearest(cl_plain, t0, t1), _nearest(cl_edit, t0, t1)
            if a is None or b is None:
                continue
            proposals.setdefault(i, []).append(b[0] - a[0])
            proposals.setdefault(i + 1, []).append(b[1] - a[1])
        elif p in LABIODENTALS and len(gest_edit) == len(gest_plain):
            k = [j for j, g in enumerate(gest_plain) if g[1] < t1 and g[2] > t0]
            if len(k) == 1:
                j = k[0]
                proposals.setdefault(i, []).append(gest_edit[j][1] - gest_plain[j][1])
                proposals.setdefault(i + 1, []).append(gest_edit[j][2] - gest_plain[j][2])
    new = bounds.copy()
    for i, shifts in proposals.items():
        if 0 < i < len(bounds) - 1:
            new[i] = bounds[i] + float(np.mean(shifts))
    # Keep the order and a minimum duration of 15 ms, with the utterance ends fixed.
    for i in range(1, len(new) - 1):
        new[i] = max(new[i], new[i - 1] + 0.015)
    for i in range(len(new) - 2, 0, -1):
        new[i] = min(new[i], new[i + 1] - 0.015)
    return new

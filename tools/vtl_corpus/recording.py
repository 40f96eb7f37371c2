"""What a motion-capture session adds to the true face, and what the audio never shows.

Visual-only motion (part of the clean truth, since the face really does it):
  * a slow lip-corner spread / smile, outward and slightly up, coupled into lips and cheeks;
  * a jaw posture offset of 1-3 mm with a slow drift, on the jaw-carried markers (and a third of
    it on the lower lip);
  * eyebrow raises at random times (eyebrow markers only).
Recording layer (recorded = truth + these; the truth is stored beside):
  * slow rigid head motion: a few degrees of rotation about a point inside the head and a few
    mm of translation, plus a fixed placement of the head in the lab;
  * isotropic marker jitter, 0.1-0.3 mm;
  * gaps: a marker missing for 5-60 frames (never more than one head reference at a time).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.signal import butter, sosfiltfilt

from face import MARKERS, ROLES

FS = 120.0
HEAD_CENTRE_MM = np.array([0.0, 20.0, -30.0])  # marker frame, behind the nose, inside the head
LAB_OFFSET_MM = np.array([120.0, 1450.0, 300.0])


@dataclass(frozen=True)
class RecordingConfig:
    enabled: bool = True
    head_rotation_deg: tuple[float, float] = (1.0, 3.0)
    head_translation_mm: tuple[float, float] = (1.0, 4.0)
    jitter_mm: tuple[float, float] = (0.1, 0.3)
    gaps_per_utterance: float = 1.5
    gap_frames: tuple[int, int] = (5, 60)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class VisualOnlyConfig:
    enabled: bool = True
    smile_mm: tuple[float, float] = (0.5, 2.0)
    jaw_offset_mm: tuple[float, float] = (1.0, 3.0)
    eyebrow_raises_per_s: float = 0.4

    def to_dict(self) -> dict:
        return asdict(self)


def _slow(rng: np.random.Generator, n: int, cutoff_hz: float) -> np.ndarray:
    """Zero-mean, unit-sd low-pass noise of length n (padded to avoid edge effects)."""
    pad = int(2 * FS / cutoff_hz)
    x = rng.standard_normal(n + 2 * pad)
    sos = butter(2, cutoff_hz / (FS / 2), output="sos")
    y = sosfiltfilt(sos, x)[pad:pad + n]
    sd = y.std()
    return y / sd if sd > 0 else y


def _idx(names) -> list[int]:
    return [MARKERS.index(n) for n in names]


def add_visual_only(markers: np.ndarray, rng: np.random.Generator,
                    cfg: VisualOnlyConfig) -> tuple[np.ndarray, dict]:
    """(T, M, 3) head-fixed markers -> the same with motion the audio does not reveal."""
    out = markers.copy()
    T = len(out)
    if not cfg.enabled:
        return out, {}
    amp = float(rng.uniform(*cfg.smile_mm))
    smile = amp * np.clip(0.5 + 0.5 * _slow(rng, T, 0.8), 0.0, None)
    # Outward is +X on the left (L) markers and -X on the right (R) ones.
    for name, k_out, k_up in [("LCL", 1.0, 0.3), ("LCR", 1.0, 0.3), ("ULL", 0.5, 0.15),
                              ("ULR", 0.5, 0.15), ("LLL", 0.5, 0.1), ("LLR", 0.5, 0.1),
                              ("CKL", 0.4, 0.4), ("CKR", 0.4, 0.4)]:
        i = MARKERS.index(name)
        sign = 1.0 if name.endswith("L") else -1.0
        out[:, i, 0] += sign * k_out * smile
        out[:, i, 1] += k_up * smile
    jaw_mag = float(rng.uniform(*cfg.jaw_offset_mm)) * float(rng.choice([-1.0, 1.0]))
    jaw = np.zeros((T, 3))
    jaw[:, 1] = jaw_mag + 0.5 * _slow(rng, T, 0.5)
    jaw[:, 2] = float(rng.normal(0.0, 0.7)) + 0.3 * _slow(rng, T, 0.5)
    for name, k in [("CH", 1.0), ("JWL", 1.0), ("JWR", 1.0), ("MLS", 0.7), ("LL", 0.3),
                    ("LLL", 0.3), ("LLR", 0.3)]:
        out[:, MARKERS.index(name)] += k * jaw
    brow = np.zeros(T)
    n_raise = rng.poisson(cfg.eyebrow_raises_per_s * T / FS)
    t = np.arange(T) / FS
    for _ in range(n_raise):
        c, w, h = rng.uniform(0, T / FS), rng.uniform(0.15, 0.3), rng.uniform(2.0, 4.0)
        brow += h * np.exp(-0.5 * ((t - c) / w) ** 2)
    for i in _idx(ROLES["eyebrows"]):
        out[:, i, 1] += brow
    return out, {"smile_mm": amp, "jaw_offset_mm": jaw_mag, "eyebrow_raises": int(n_raise)}


def _rotation(angles_rad: np.ndarray) -> np.ndarray:
    """(T, 3) pitch (about X), yaw (about Y), roll (about Z) -> (T, 3, 3)."""
    a, b, c = angles_rad[:, 0], angles_rad[:, 1], angles_rad[:, 2]
    one, zero = np.ones_like(a), np.zeros_like(a)
    rx = np.stack([one, zero, zero, zero, np.cos(a), -np.sin(a), zero, np.sin(a), np.cos(a)], 1)
    ry = np.stack([np.cos(b), zero, np.sin(b), zero, one, zero, -np.sin(b), zero, np.cos(b)], 1)
    rz = np.stack([np.cos(c), -np.sin(c), zero, np.sin(c), np.cos(c), zero, zero, zero, one], 1)
    return (rz.reshape(-1, 3, 3) @ ry.reshape(-1, 3, 3)) @ rx.reshape(-1, 3, 3)


def head_pose(rng: np.random.Generator, T: int, cfg: RecordingConfig):
    """Per-frame rotation (T, 3, 3) and translation (T, 3) of the head in the lab."""
    rot_amp = np.deg2rad(rng.uniform(*cfg.head_rotation_deg, 3))
    angles = np.stack([rot_amp[k] * _slow(rng, T, 0.4) / 2.0 for k in range(3)], 1)
    angles += np.deg2rad(rng.normal(0.0, 3.0, 3))  # where the head sits this take
    trans_amp = rng.uniform(*cfg.head_translation_mm, 3)
    trans = np.stack([trans_amp[k] * _slow(rng, T, 0.4) / 2.0 for k in range(3)], 1)
    return _rotation(angles), trans + LAB_OFFSET_MM + rng.normal(0.0, 5.0, 3)


def record(truth: np.ndarray, rng: np.random.Generator,
           cfg: RecordingConfig) -> tuple[np.ndarray, dict]:
    """(T, M, 3) clean head-fixed markers -> recorded markers in the lab, NaN in gaps."""
    T, M, _ = truth.shape
    if not cfg.enabled:
        return truth.copy(), {"gaps": []}
    R, t = head_pose(rng, T, cfg)
    lab = np.einsum("tij,tmj->tmi", R, truth - HEAD_CENTRE_MM) + HEAD_CENTRE_MM + t[:, None, :]
    sd = float(rng.uniform(*cfg.jitter_mm))
    lab = lab + rng.normal(0.0, sd, lab.shape)
    refs = set(_idx(ROLES["head_reference"]))
    gaps = []
    ref_busy = np.zeros(T, dtype=bool)
    for _ in range(rng.poisson(cfg.gaps_per_utterance)):
        m = int(rng.integers(M))
        n = int(rng.integers(cfg.gap_frames[0], cfg.gap_frames[1] + 1))
        if n >= T - 2:
            continue
        s = int(rng.integers(1, T - n - 1))
        if m in refs:
            if ref_busy[s:s + n].any():
                continue
            ref_busy[s:s + n] = True
        lab[s:s + n, m] = np.nan
        gaps.append({"marker": MARKERS[m], "start": s, "frames": n})
    return lab, {"jitter_mm": sd, "gaps": gaps}

"""A 20-marker face carried by VocalTractLab's vocal tract.

Lip markers are vertices of VTL's own lip surfaces (UPPER_LIP_TWOSIDE=21, LOWER_LIP_TWOSIDE=22:
17 ribs x 10 points, rib 8 the midline, ribs 0 and 16 the corners, point 4 the lip edge, points
5-9 the outer surface). VTL has no skin, so chin, mentolabial and jaw-line markers are points
rigidly carried by the jaw, whose motion is exactly VTL's: a shift by JX along x, then a rotation
by JA degrees about (-6.5, 2.0, 0) cm (checked against VTL's lower-teeth surface in the tests).
Cheeks are coupled partly to the jaw and partly to the lip corners. Nose ridge, forehead and the
two zygoma points are rigid on the skull; the eyebrows move on their own (not with speech).

Coordinates: VTL's are cm with x anterior, y up, z to the talker's right. Markers are written in
mm in a frame with X to the talker's left, Y up and Z anterior (right-handed, the face looking
down +Z as in glTF), before the recording layer puts the head somewhere in the lab.
"""

from __future__ import annotations

import numpy as np
import vocaltractlab_cython as vtl

UPPER_LIP, LOWER_LIP = 21, 22
JAW_PIVOT = np.array([-6.5, 2.0, 0.0])
MID, EDGE, OUTER = 8, 4, 6

MARKERS = [
    "UL", "LL", "ULL", "ULR", "LLL", "LLR", "LCL", "LCR",   # lips (VTL surfaces)
    "CH", "MLS", "JWL", "JWR",                               # jaw-carried
    "CKL", "CKR",                                            # cheeks
    "EBL", "EBR",                                            # eyebrows (own motion)
    "NR", "FH", "ZYL", "ZYR",                                # rigid head references
]
ROLES = {
    "lips": ["UL", "LL", "ULL", "ULR", "LLL", "LLR", "LCL", "LCR"],
    "jaw": ["CH", "MLS", "JWL", "JWR"],
    "cheeks": ["CKL", "CKR"],
    "eyebrows": ["EBL", "EBR"],
    "head_reference": ["NR", "FH", "ZYL", "ZYR"],
    "nose_ridge": "NR",
    "head_size_pair": ["ZYL", "ZYR"],
    "lip_width_pair": ["LCL", "LCR"],
    "lip_height_pair": ["UL", "LL"],
}
# Jaw-carried points at JA = 0, JX = 0 (VTL cm; z < 0 is the talker's left).
_JAW_POINTS = {
    "CH": (6.1, -3.9, 0.0), "MLS": (5.75, -2.7, 0.0),
    "JWL": (2.2, -4.5, -4.3), "JWR": (2.2, -4.5, 4.3),
}
_CHEEKS = {"CKL": (4.3, -0.6, -3.4), "CKR": (4.3, -0.6, 3.4)}
_RIGID = {
    "EBL": (5.6, 6.8, -2.7), "EBR": (5.6, 6.8, 2.7),
    "NR": (6.9, 4.5, 0.0), "FH": (6.0, 9.5, 0.0),
    "ZYL": (3.6, 2.8, -5.6), "ZYR": (3.6, 2.8, 5.6),
}


def jaw_transform(points: np.ndarray, ja_deg: float, jx_cm: float) -> np.ndarray:
    """VTL jaw motion of points given at JA = JX = 0: shift by JX, rotate by JA about the pivot."""
    th = np.deg2rad(ja_deg)
    c, s = np.cos(th), np.sin(th)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return (points + np.array([jx_cm, 0.0, 0.0]) - JAW_PIVOT) @ rz.T + JAW_PIVOT


def vtl_to_marker_frame(p_cm: np.ndarray) -> np.ndarray:
    """(..., 3) VTL cm -> (..., 3) mm with X = talker's left, Y up, Z anterior."""
    return np.stack([-p_cm[..., 2], p_cm[..., 1], p_cm[..., 0]], axis=-1) * 10.0


def markers_from_state(state: np.ndarray) -> np.ndarray:
    """(19,) VTL tract parameters -> (20, 3) marker positions in VTL cm (no visual-only motion)."""
    up = vtl.get_surface_vertices(state, UPPER_LIP)
    lo = vtl.get_surface_vertices(state, LOWER_LIP)
    n_ribs = up.shape[0]
    left, right = 3, n_ribs - 4
    pos = {
        "UL": up[MID, OUTER], "LL": lo[MID, OUTER],
        "ULL": up[left, OUTER], "ULR": up[right, OUTER],
        "LLL": lo[left, OUTER], "LLR": lo[right, OUTER],
        "LCL": 0.5 * (up[0, EDGE] + lo[0, EDGE]),
        "LCR": 0.5 * (up[-1, EDGE] + lo[-1, EDGE]),
    }
    ja, jx = float(state[3]), float(state[2])
    jaw_rest = np.array(list(_JAW_POINTS.values()))
    jaw_now = jaw_transform(jaw_rest, ja, jx)
    for name, p in zip(_JAW_POINTS, jaw_now, strict=True):
        pos[name] = p
    # The mentolabial sulcus also follows the lower lip's own motion a little.
    pos["MLS"] = pos["MLS"] + 0.3 * (pos["LL"] - _lip_rest("LL"))
    for side, corner in (("CKL", "LCL"), ("CKR", "LCR")):
        rest = np.array(_CHEEKS[side])
        jaw_disp = jaw_transform(rest[None], ja, jx)[0] - rest
        pos[side] = rest + 0.35 * jaw_disp + 0.35 * (pos[corner] - _lip_rest(corner))
    for name, p in _RIGID.items():
        pos[name] = np.array(p)
    return np.array([pos[m] for m in MARKERS])


def standard_state() -> np.ndarray:
    """VTL's standard tract parameters (JD3), used as the neutral face."""
    return np.array([p["standard"] for p in vtl.get_param_info("tract")], dtype=float)


_LIP_REST: dict[str, np.ndarray] = {}


def _lip_rest(name: str) -> np.ndarray:
    """Lip-marker positions at the standard (neutral) tract state, VTL cm."""
    if not _LIP_REST:
        s = standard_state()
        up = vtl.get_surface_vertices(s, UPPER_LIP)
        lo = vtl.get_surface_vertices(s, LOWER_LIP)
        _LIP_REST["LL"] = lo[MID, OUTER]
        _LIP_REST["LCL"] = 0.5 * (up[0, EDGE] + lo[0, EDGE])
        _LIP_REST["LCR"] = 0.5 * (up[-1, EDGE] + lo[-1, EDGE])
    return _LIP_REST[name]


def markers_from_states(states: np.ndarray) -> np.ndarray:
    """(T, 19) tract parameters -> (T, 20, 3) markers in mm (marker frame, head-fixed)."""
    return vtl_to_marker_frame(np.array([markers_from_state(s) for s in states]))


def lip_distance_geometric(states: np.ndarray) -> np.ndarray:
    """(T, 19) -> (T,) vertical distance between the midline lip edges in mm (VTL surfaces)."""
    out = np.empty(len(states))
    for i, s in enumerate(states):
        out[i] = (vtl.get_surface_vertices(s, UPPER_LIP)[MID, EDGE, 1]
                  - vtl.get_surface_vertices(s, LOWER_LIP)[MID, EDGE, 1]) * 10.0
    return out

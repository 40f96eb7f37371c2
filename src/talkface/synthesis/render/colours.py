"""The face model's colours: part colours, the mouth's shadow, the eyes, the fade of the
cut edges."""

from __future__ import annotations

import numpy as np

SKIN = (0.86, 0.67, 0.56)
INSIDE = (0.35, 0.08, 0.08)
#: colour per ``FaceMesh.part``: skin, mouth cavity, upper teeth, lower teeth, tongue, eyes
#: (the eyes' iris and pupil are drawn by the fragment shader from the eye direction)
PART_COLOURS = np.array([SKIN, (0.42, 0.12, 0.12), (0.92, 0.90, 0.83), (0.92, 0.90, 0.83),
                         (0.72, 0.33, 0.33), (0.94, 0.94, 0.92)])
EYE_PART = 5
IRIS = (0.30, 0.20, 0.12)


#: the skin fades into the background over this distance from the mesh's cut edges
EDGE_FADE_MM = 12.0
#: iris and pupil radii as the angle (radians) from the eye's forward axis
IRIS_ANGLE, PUPIL_ANGLE = 0.42, 0.17
BACKGROUND = (0.16, 0.17, 0.20)
MARKER_COLOUR = (0.1, 0.45, 1.0)


def edge_fade(neutral: np.ndarray, faces: np.ndarray, part: np.ndarray,
              distance_mm: float = EDGE_FADE_MM) -> np.ndarray:
    """(V,) in [0, 1]: 1 on the skin's boundary (where the face mesh was cut out of a head),
    falling smoothly to 0 at ``distance_mm`` along the surface; 0 on the inner parts."""
    from scipy.sparse.csgraph import dijkstra

    from talkface.synthesis.geodesic import surface_graph

    out = np.zeros(len(neutral))
    if distance_mm <= 0:
        return out
    skin_faces = faces[(part[faces] <= 1).all(axis=1)]
    e = np.sort(np.concatenate([skin_faces[:, [0, 1]], skin_faces[:, [1, 2]],
                                skin_faces[:, [2, 0]]]), axis=1)
    edges, count = np.unique(e, axis=0, return_counts=True)
    boundary = np.unique(edges[count == 1])
    if boundary.size == 0:  # a closed surface has no cut edge
        return out
    # plain edge paths: precision does not matter for a fade, the speed of building does
    d = dijkstra(surface_graph(neutral, skin_faces, rings=1), directed=False,
                 indices=boundary, min_only=True, limit=distance_mm)
    x = np.clip(1.0 - d / distance_mm, 0.0, 1.0)
    out[:] = x * x * (3 - 2 * x)  # smoothstep
    out[part > 1] = 0.0
    return out


def vertex_colours(neutral: np.ndarray, part: np.ndarray | None = None) -> np.ndarray:
    """Per-vertex linear RGB (V, 3) of the face model for tools that take vertex colours
    (the glTF export, the matplotlib fallback): the part colours, the mouth's shadow, and the
    iris and pupil painted on the eyeball vertices (the EGL renderer draws those per pixel)."""
    neutral = np.asarray(neutral, dtype=np.float64)
    part = np.zeros(len(neutral), np.int8) if part is None else np.asarray(part)
    out = PART_COLOURS[part] * _mouth_shadow(neutral, part)[:, None]
    eye = _eye_directions(neutral, part)
    on = eye[:, 3] > 0.5
    angle = np.arccos(np.clip(eye[on, 2], -1.0, 1.0))
    out[on] = np.where((angle < PUPIL_ANGLE)[:, None], 0.03,
                       np.where((angle < IRIS_ANGLE)[:, None], IRIS, out[on]))
    return out


def _mouth_shadow(neutral: np.ndarray, part: np.ndarray) -> np.ndarray:
    """(V,) a darkening of the mouth's inside with depth behind the front of the teeth, a
    cheap stand-in for the shadow the lips cast (lit like the outer skin, the inside of an
    open mouth looks lit from within): 1 at the front teeth, 0.25 from 20 mm further back."""
    out = np.ones(len(neutral))
    inner = (part >= 1) & (part <= 4)
    if inner.any():
        front = neutral[part == 2, 2].max() if (part == 2).any() else neutral[inner, 2].max()
        out[inner] = np.clip(1.0 - (front - neutral[inner, 2]) / 20.0 * 0.75, 0.25, 1.0)
    return out


def _eye_directions(neutral: np.ndarray, part: np.ndarray) -> np.ndarray:
    """(V, 4): for eyeball vertices the unit direction from their eyeball's centre and 1,
    else zeros. The eyeballs are told apart by the side of the face (x > 0 is the left)."""
    out = np.zeros((len(neutral), 4))
    for side in (neutral[:, 0] > 0, neutral[:, 0] <= 0):
        eye = (part == EYE_PART) & side
        if eye.any():
            d = neutral[eye] - neutral[eye].mean(0)
            out[eye, :3] = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
            out[eye, 3] = 1.0
    return out

"""The fixed perspective camera on +Z that frames the neutral mesh."""

from __future__ import annotations

import math

import numpy as np

FOV_DEG = 20.0


def _look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    f = target - eye
    f = f / np.linalg.norm(f)
    s = np.cross(f, up)
    s = s / np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def _perspective(fov_deg: float, aspect: float, near: float, far: float) -> np.ndarray:
    f = 1.0 / math.tan(math.radians(fov_deg) / 2)
    m = np.zeros((4, 4))
    m[0, 0], m[1, 1] = f / aspect, f
    m[2, 2] = (far + near) / (near - far)
    m[2, 3] = 2 * far * near / (near - far)
    m[3, 2] = -1.0
    return m


def camera_matrices(
    neutral: np.ndarray, width: int, height: int, margin: float = 1.08
) -> tuple[np.ndarray, np.ndarray]:
    """Model-view and projection for a camera on +Z that frames the neutral mesh (V, 3)."""
    lo, hi = neutral.min(0), neutral.max(0)
    centre = 0.5 * (lo + hi)
    half = 0.5 * max((hi[1] - lo[1]), (hi[0] - lo[0]) * height / width) * margin
    dist = half / math.tan(math.radians(FOV_DEG) / 2) + (hi[2] - centre[2])
    eye = centre + np.array([0.0, 0.0, dist])
    view = _look_at(eye, centre, np.array([0.0, 1.0, 0.0]))
    proj = _perspective(FOV_DEG, width / height, dist * 0.3, dist * 3.0)
    return view, proj

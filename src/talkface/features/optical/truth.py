"""Validation of the cleaning against the clean truth (synthetic corpora)."""

from __future__ import annotations

import numpy as np

from talkface.errors import ParameterError
from talkface.features.optical._checks import _check_markers
from talkface.geometry import kabsch


def marker_errors(
    clean: np.ndarray,
    truth: np.ndarray,
    *,
    clean_neutral: np.ndarray,
    truth_neutral: np.ndarray,
) -> np.ndarray:
    """Euclidean displacement error per marker and frame, mm: ``(T, M', 3) x 2 -> (T, M')``.

    The cleaned markers live in the head frame of the recorded neutral take, the truth in the
    head frame of the true neutral face; the two frames differ by one rigid motion R0, t0.  The
    displacements are compared::

        e[t, m] = | R0 (clean[t, m] - clean_neutral[m]) - (truth[t, m] - truth_neutral[m]) |

    where R0 is the Kabsch rotation of ``clean_neutral`` onto ``truth_neutral`` (all M' markers):
    a constant offset between the frames cancels in the differences, and R0 turns the cleaned
    displacement vectors into the truth's axes.  Both neutrals must be the same rigid face
    (true when head_size_mm is None).
    """
    c = _check_markers(clean, "clean")
    tr = _check_markers(truth, "truth")
    if c.shape != tr.shape:
        raise ParameterError(f"clean {c.shape} and truth {tr.shape} differ in shape")
    cn = np.asarray(clean_neutral, dtype=np.float64)
    tn = np.asarray(truth_neutral, dtype=np.float64)
    r0, _ = kabsch(cn, tn)
    e = (c - cn) @ r0.T - (tr - tn)
    return np.linalg.norm(e, axis=-1)


def _summary(d: np.ndarray) -> dict[str, float]:
    if d.size == 0:
        return {"rms_mm": float("nan"), "p99_mm": float("nan"), "n": 0}
    return {"rms_mm": float(np.sqrt(np.mean(d**2))), "p99_mm": float(np.percentile(d, 99)),
            "n": int(d.size)}


def truth_errors(
    clean: np.ndarray,
    truth: np.ndarray,
    gap_mask: np.ndarray,
    *,
    clean_neutral: np.ndarray,
    truth_neutral: np.ndarray,
) -> dict[str, dict[str, float]]:
    """RMS and 99th percentile of :func:`marker_errors`, overall, outside and inside gaps.

    Parameters
    ----------
    clean, truth : ndarray of shape (T, M', 3)
        Cleaned markers (``CleanResult.markers``) and the truth with the same labels.
    gap_mask : ndarray of shape (T, M') bool
        True where the recorded marker was missing (``CleanResult.filled``).
    clean_neutral, truth_neutral : ndarray of shape (M', 3)

    Returns
    -------
    dict
        ``{"overall" | "outside_gaps" | "inside_gaps": {"rms_mm", "p99_mm", "n"}}``; ``n``
        counts marker-frames; an empty set gives NaN.
    """
    d = marker_errors(clean, truth, clean_neutral=clean_neutral, truth_neutral=truth_neutral)
    g = np.asarray(gap_mask, dtype=bool)
    if g.shape != d.shape:
        raise ParameterError(f"gap_mask must have shape {d.shape}; got {g.shape}")
    return {"overall": _summary(d), "outside_gaps": _summary(d[~g]),
            "inside_gaps": _summary(d[g])}

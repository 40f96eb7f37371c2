"""Optical preprocessing and optical features (paper Sec. 2.1 and 4.1).

The recorded markers (T, M, 3) in mm, NaN where a marker was not seen, go through the paper's
five preprocessing steps, in its order:

1. gap filling: short interior gaps by a cubic spline through the marker's own track, longer
   and edge gaps by a low-rank (iterative PCA) reconstruction from the correlated markers;
2. eyebrow-motion removal: the eyebrow markers move on their own and are dropped;
3. head-motion compensation: a rigid Kabsch fit of the head-reference markers of every frame to
   the neutral face (the pose track low-passed), applied to all markers; the nose-ridge marker
   is dropped afterwards;
4. noise removal: a zero-phase Butterworth low-pass, then Wiener shrinkage of the principal
   components (jitter is spread over all coordinates, facial motion over a few axes);
5. head-size normalisation: a scale so that the head-size pair of the neutral face is a given
   distance.

Then ``V_disp`` (T, 3M') = markers - neutral, and :class:`OpticalTransform` holds the global
linear map ``W_lms`` from ``[lsp, 1]`` (Eq. 1) and the PCA of the residual (``W_ipca``, Eq. 2).
See docs/features-optical.md.

Modules: ``config`` (OpticalConfig), ``gaps`` (step 1), ``head``
(steps 3 and 5), ``noise`` (step 4; the low-pass itself is :func:`talkface.signal.lowpass`),
``clean`` (the five steps, V_disp), ``transform`` (W_lms + PCA), ``truth`` (errors against a
clean truth).

Public API
----------
OpticalConfig        frozen preprocessing settings
CleanResult          markers, labels, neutral, fill mask and report of :func:`clean_markers`
MarkerFill           per-marker fill report entry
fill_gaps            (T, M, 3) with NaN -> (T, M, 3) filled, report
compensate_head_motion  (T, M, 3) -> (T, M, 3) in the neutral head frame, R (T,3,3), t (T,3)
smooth_pose          low-pass of a (R, t) track, re-projected onto rotations
neutral_frame        (N, M, 3) recorded neutral take -> (M, 3) one neutral face
spatial_denoise      Wiener shrinkage of the markers' principal components
normalise_head_size  scale markers and neutral so that the head-size pair has a given length
clean_markers        the five steps
displacements        (T, M', 3), (M', 3) -> (T, 3M')  V_disp
OpticalTransform     W_lms + PCA of the residual: fit / transform / inverse / save / load
marker_errors        (T, M', 3) cleaned vs truth -> (T, M') Euclidean displacement error, mm
truth_errors         RMS and 99th percentile of those, overall / outside gaps / inside gaps
"""

from talkface.features.optical.clean import CleanResult, clean_markers, displacements
from talkface.features.optical.config import OpticalConfig
from talkface.features.optical.gaps import MarkerFill, fill_gaps
from talkface.features.optical.head import (
    compensate_head_motion,
    neutral_frame,
    normalise_head_size,
    smooth_pose,
)
from talkface.features.optical.noise import spatial_denoise
from talkface.features.optical.transform import OpticalTransform
from talkface.features.optical.truth import marker_errors, truth_errors

__all__ = [
    "CleanResult",
    "MarkerFill",
    "OpticalConfig",
    "OpticalTransform",
    "clean_markers",
    "compensate_head_motion",
    "displacements",
    "fill_gaps",
    "marker_errors",
    "neutral_frame",
    "normalise_head_size",
    "smooth_pose",
    "spatial_denoise",
    "truth_errors",
]

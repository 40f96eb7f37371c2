"""The plausibility bound: synthesised faces stay inside the space of faces seen in training.

Whatever the audio (another voice, noise, music, silence, clipping), the decoded trajectory and
Eq. 2's LSP map can leave the region of faces the model was trained on: an out-of-range LSP
vector goes through ``[lsp, 1] W_lms`` linearly and nothing in the paper stops it. The bound is
fitted on the training frames and applied to every synthesised frame, for every method and
trajectory, as the last step of :func:`talkface.model.synthesize`.

The set of plausible faces C is the intersection of three convex sets over the displacements
V_disp (D = 3M columns, mm), all fitted on the training V_disp:

``ellipsoid``  d(v) = ||(v - mu) A^T / s||_2 <= r: a Mahalanobis radius in the PCA of the
               training V_disp (axes A, standard deviations s, floored at
               ``VARIANCE_FLOOR`` x the largest so that directions the training faces never
               moved along do not blow the distance up), r = ``RADIUS_MARGIN`` x the
               ``PERCENTILE`` percentile of d over the training frames;
``box``        low_d <= v_d <= high_d: each marker coordinate's training range widened by
               ``BOX_MARGIN`` of the range plus ``BOX_FLOOR_MM`` on each side;

and, between consecutive frames, a velocity bound |v_t,d - v_t-1,d| <= max_step_d:
``STEP_MARGIN`` x the largest frame-to-frame change of coordinate d in training (mm per frame).

What happens at the bound (:meth:`PlausibilityBound.enforce`):

1. a frame outside the ellipsoid or the box is pulled straight towards the training mean face
   mu, v' = mu + s (v - mu), with the largest s in [0, 1] that puts it inside both (the mean is
   inside both, and both are convex, so such an s exists and the face keeps its shape, only
   less of it);
2. then the velocity bound: a forward pass y_t = y_t-1 + lambda_t (v_t - y_t-1) with the
   largest lambda_t in [0, 1] meeting it, the same pass backwards in time, and their average.
   Every y_t lies on a segment between two points of C, so it stays in C; the average of two
   sequences that meet the bound meets it, and averaging both directions adds no lag.

Frames inside the bound are returned unchanged (bit for bit). The V_rpc trajectories of the
DBN are bounded before Eq. 2 in the same way (:meth:`PlausibilityBound.bound_vrpc`: a
Mahalanobis radius over the training V_rpc, whose PCA variances are the transform's), so the
decoded part stays in the DBN's trained space and the final bound seldom has to act.

:meth:`PlausibilityBound.violations` is the independent check: which frames break any of the
three conditions (the test suite and ``bench/voices.py`` count them).

Public API
----------
PlausibilityBound, BoundReport, PLAUSIBILITY_KIND, PLAUSIBILITY_VERSION
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from talkface.errors import ParameterError
from talkface.io import load_artifact, save_artifact

PLAUSIBILITY_KIND = "plausibility-bound"
PLAUSIBILITY_VERSION = 1

#: Training percentile of the Mahalanobis distances that sets the radius.
PERCENTILE = 99.9
#: The radius is this times that percentile.
RADIUS_MARGIN = 1.25
#: PCA variances below this fraction of the largest are raised to it.
VARIANCE_FLOOR = 1e-3
#: Each coordinate's training range is widened by this fraction of it on each side ...
BOX_MARGIN = 0.10
#: ... plus this many mm.
BOX_FLOOR_MM = 0.5
#: The velocity bound is this times the largest training frame-to-frame change.
STEP_MARGIN = 1.5
#: Relative slack of the check (floating-point rounding of the enforcement).
TOLERANCE = 1e-9


@dataclass
class BoundReport:
    """What :meth:`PlausibilityBound.enforce` did to one utterance."""

    n_frames: int
    pulled: int        # frames pulled towards the mean face (ellipsoid or box)
    rate_limited: int  # frames moved by the velocity bound
    max_distance: float  # the largest Mahalanobis distance before the bound, in radii

    @property
    def touched(self) -> int:
        return max(self.pulled, self.rate_limited)


def _mahalanobis(x: np.ndarray, mean: np.ndarray, axes: np.ndarray,
                 scales: np.ndarray) -> np.ndarray:
    """d_t = ||(x_t - mean) axes^T / scales||: ``(T, D) -> (T,)``."""
    return np.linalg.norm(((x - mean) @ axes.T) / scales, axis=1)


def _pca(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, orthonormal axes (D, D) and floored standard deviations (D,) of ``x`` (N, D)."""
    mean = x.mean(axis=0)
    xc = x - mean
    var, vecs = np.linalg.eigh(xc.T @ xc / max(len(x) - 1, 1))  # ascending
    var, axes = np.maximum(var[::-1], 0.0), vecs[:, ::-1].T
    var = np.maximum(var, VARIANCE_FLOOR * max(float(var.max()), 1e-12))
    return mean, np.ascontiguousarray(axes), np.sqrt(var)


class PlausibilityBound:
    """The set of plausible faces of a trained model (see the module docstring).

    Attributes
    ----------
    mean_ : (D,) training mean of V_disp; axes_ : (D, D); scales_ : (D,); radius_ : float
    low_, high_ : (D,) the box; max_step_ : (D,) mm per frame
    rpc_scales_ : (K,) standard deviations of the training V_rpc; rpc_radius_ : float
    """

    def fit(self, vdisp_list: Sequence[np.ndarray],
            vrpc_list: Sequence[np.ndarray] | None = None) -> PlausibilityBound:
        """Fit on the training utterances' V_disp (T_i, D) and, optionally, V_rpc (T_i, K)."""
        if not vdisp_list:
            raise ParameterError("the plausibility bound needs training utterances")
        v = np.vstack([np.asarray(x, dtype=np.float64) for x in vdisp_list])
        v = v[np.isfinite(v).all(axis=1)]
        if len(v) < 2:
            raise ParameterError("the plausibility bound needs at least two finite frames")
        self.mean_, self.axes_, self.scales_ = _pca(v)
        d = _mahalanobis(v, self.mean_, self.axes_, self.scales_)
        self.radius_ = float(RADIUS_MARGIN * np.percentile(d, PERCENTILE))
        lo, hi = v.min(axis=0), v.max(axis=0)
        pad = BOX_MARGIN * (hi - lo) + BOX_FLOOR_MM
        self.low_, self.high_ = lo - pad, hi + pad
        steps = [np.abs(np.diff(np.asarray(x, dtype=np.float64), axis=0))
                 for x in vdisp_list if len(x) > 1]
        step = np.nanmax(np.vstack(steps), axis=0) if steps else np.zeros(v.shape[1])
        self.max_step_ = STEP_MARGIN * step + 1e-6
        if vrpc_list is not None:
            r = np.vstack([np.asarray(x, dtype=np.float64) for x in vrpc_list])
            r = r[np.isfinite(r).all(axis=1)]
            self.rpc_scales_ = np.sqrt(np.maximum(r.var(axis=0, ddof=1),
                                                  VARIANCE_FLOOR * r.var(axis=0).max() + 1e-12))
            dr = np.linalg.norm(r / self.rpc_scales_, axis=1)
            self.rpc_radius_ = float(RADIUS_MARGIN * np.percentile(dr, PERCENTILE))
        else:
            self.rpc_scales_, self.rpc_radius_ = np.zeros(0), 0.0
        self.n_frames_ = len(v)
        return self

    @property
    def dim(self) -> int:
        return len(self.mean_)

    def _check(self, vdisp: np.ndarray) -> np.ndarray:
        vdisp = np.asarray(vdisp, dtype=np.float64)
        if vdisp.ndim != 2 or vdisp.shape[1] != self.dim:
            raise ParameterError(f"V_disp: expected shape (T, {self.dim}), got {vdisp.shape}")
        return vdisp

    # -- the check ------------------------------------------------------------------------------
    def distance(self, vdisp: np.ndarray) -> np.ndarray:
        """Mahalanobis distance of each frame in radii (<= 1 inside): ``(T, D) -> (T,)``."""
        vdisp = self._check(vdisp)
        return _mahalanobis(vdisp, self.mean_, self.axes_, self.scales_) / self.radius_

    def violations(self, vdisp: np.ndarray) -> np.ndarray:
        """Frames that break the bound: outside the ellipsoid, the box or the velocity bound.

        ``(T, D) -> (T,) bool``. Non-finite frames always break it.
        """
        vdisp = self._check(vdisp)
        finite = np.isfinite(vdisp).all(axis=1)
        x = np.where(finite[:, None], vdisp, self.mean_)
        out = ~finite
        out |= self.distance(x) > 1.0 + TOLERANCE
        slack = TOLERANCE * (np.abs(self.high_ - self.low_) + 1.0)
        out |= ((x < self.low_ - slack) | (x > self.high_ + slack)).any(axis=1)
        if len(x) > 1:
            fast = (np.abs(np.diff(x, axis=0)) > self.max_step_ * (1 + TOLERANCE)).any(axis=1)
            out[1:] |= fast
        return out

    # -- enforcement ----------------------------------------------------------------------------
    def _pull(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Scale each frame towards the mean face into the ellipsoid and the box."""
        dev = x - self.mean_
        d = _mahalanobis(x, self.mean_, self.axes_, self.scales_)
        s = np.minimum(1.0, self.radius_ / np.maximum(d, 1e-300))
        with np.errstate(divide="ignore", invalid="ignore"):
            up = np.where(x > self.high_, (self.high_ - self.mean_) / dev, np.inf)
            down = np.where(x < self.low_, (self.low_ - self.mean_) / dev, np.inf)
        s = np.minimum(s, np.minimum(up, down).min(axis=1))
        s = np.clip(s, 0.0, 1.0)
        pulled = s < 1.0
        out = x.copy()
        out[pulled] = self.mean_ + s[pulled, None] * dev[pulled]
        return out, pulled

    def _rate_limit(self, x: np.ndarray) -> np.ndarray:
        """One pass of the segment-wise velocity limiter (forwards in time)."""
        y = x.copy()
        for t in range(1, len(y)):
            step = x[t] - y[t - 1]
            excess = np.abs(step) / self.max_step_
            worst = excess.max()
            y[t] = x[t] if worst <= 1.0 else y[t - 1] + step / worst
        return y

    def enforce(self, vdisp: np.ndarray) -> tuple[np.ndarray, BoundReport]:
        """Bring every frame inside the bound: ``(T, D) -> (T, D), BoundReport``.

        Non-finite frames (a numerical failure upstream) are replaced by the mean face first.
        """
        vdisp = self._check(vdisp)
        T = len(vdisp)
        x = np.where(np.isfinite(vdisp).all(axis=1)[:, None], vdisp, self.mean_)
        dist = float(self.distance(x).max()) if T else 0.0
        x, pulled = self._pull(x)
        limited = np.zeros(T, dtype=bool)
        if T > 1 and (np.abs(np.diff(x, axis=0)) > self.max_step_).any():
            fwd = self._rate_limit(x)
            bwd = self._rate_limit(x[::-1])[::-1]
            y = 0.5 * (fwd + bwd)
            limited = (y != x).any(axis=1)
            x = y
        return x, BoundReport(T, int(pulled.sum()), int(limited.sum()), dist)

    def bound_vrpc(self, vrpc: np.ndarray) -> np.ndarray:
        """Scale V_rpc frames (T, K) beyond the training radius back onto it (towards 0)."""
        vrpc = np.asarray(vrpc, dtype=np.float64)
        if self.rpc_radius_ <= 0 or vrpc.shape[1] != len(self.rpc_scales_):
            return vrpc
        d = np.linalg.norm(vrpc / self.rpc_scales_, axis=1)
        s = np.minimum(1.0, self.rpc_radius_ / np.maximum(d, 1e-300))
        return np.where((s < 1.0)[:, None], vrpc * s[:, None], vrpc)

    # -- persistence ----------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        arrays = {"mean": self.mean_, "axes": self.axes_, "scales": self.scales_,
                  "low": self.low_, "high": self.high_, "max_step": self.max_step_,
                  "rpc_scales": self.rpc_scales_}
        meta: dict[str, Any] = {
            "radius": self.radius_, "rpc_radius": self.rpc_radius_, "n_frames": self.n_frames_,
            "percentile": PERCENTILE, "radius_margin": RADIUS_MARGIN,
            "variance_floor": VARIANCE_FLOOR, "box_margin": BOX_MARGIN,
            "box_floor_mm": BOX_FLOOR_MM, "step_margin": STEP_MARGIN}
        return save_artifact(path, kind=PLAUSIBILITY_KIND, version=PLAUSIBILITY_VERSION,
                             arrays=arrays, meta=meta)

    @classmethod
    def load(cls, path: str | Path) -> PlausibilityBound:
        arrays, meta = load_artifact(path, kind=PLAUSIBILITY_KIND, versions=PLAUSIBILITY_VERSION)
        self = cls()
        self.mean_, self.axes_, self.scales_ = arrays["mean"], arrays["axes"], arrays["scales"]
        self.low_, self.high_, self.max_step_ = arrays["low"], arrays["high"], arrays["max_step"]
        self.rpc_scales_ = arrays["rpc_scales"]
        self.radius_, self.rpc_radius_ = float(meta["radius"]), float(meta["rpc_radius"])
        self.n_frames_ = int(meta["n_frames"])
        return self

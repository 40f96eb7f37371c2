"""``W_lms`` and the PCA of its residual (Eq. 1 and 2): :class:`OpticalTransform`."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from talkface.errors import NotFittedError, ParameterError
from talkface.features.optical.config import OpticalConfig
from talkface.io import load_artifact, save_artifact
from talkface.signal import FRAME_RATE
from talkface.validation import is_int, require

TRANSFORM_KIND = "optical-transform"
TRANSFORM_VERSION = 1


def _with_intercept(lsp: np.ndarray) -> np.ndarray:
    return np.hstack([lsp, np.ones((len(lsp), 1))])


def _pairs(lsp: np.ndarray, vdisp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(lsp, dtype=np.float64)
    v = np.asarray(vdisp, dtype=np.float64)
    if a.ndim != 2 or v.ndim != 2 or len(a) != len(v):
        raise ParameterError(f"lsp (T, P) and vdisp (T, D) must be 2-D with equal T; got "
                             f"{a.shape} and {v.shape}")
    if not (np.isfinite(a).all() and np.isfinite(v).all()):
        raise ParameterError("lsp and vdisp must be finite")
    return a, v


class OpticalTransform:
    """The global linear map ``W_lms`` and the PCA of its residual (Eq. 1 and 2).

    Fitted on training utterances only; applied to any utterance::

        V_r   = V_disp - [lsp, 1] W_lms                      (Eq. 1)
        V_rpc = (V_r - mean) W_ipca^T                         (T, K)
        V_disp = [lsp, 1] W_lms + V_rpc W_ipca + mean         (Eq. 2)

    Parameters
    ----------
    labels : sequence of str, optional
        Marker labels of the V_disp columns (stored in the saved file).
    config : OpticalConfig, optional
        The preprocessing that produced V_disp (stored in the saved file).

    Attributes
    ----------
    w_lms_ : ndarray of shape (P + 1, D)
        ``[lsp, 1] @ w_lms_`` predicts V_disp; the last row is the intercept.
    mean_ : ndarray of shape (D,)
        Mean of the residual V_r over the training frames.
    components_ : ndarray of shape (K, D)
        ``W_ipca``: the K leading principal axes of V_r (orthonormal rows).
    explained_variance_ : ndarray of shape (min(n_frames, D),)
        Variance of V_r along every principal axis (all, not only the K kept).
    explained_variance_lms_ : float
        Fraction of the total V_disp variance (over all training frames) removed by W_lms.
    n_lms_frames_, n_frames_ : int
        Frames used for W_lms and for the PCA.
    """

    def __init__(self, *, labels: Sequence[str] | None = None,
                 config: OpticalConfig | None = None) -> None:
        self.labels = None if labels is None else tuple(labels)
        self.config = config

    # -- fitting -------------------------------------------------------------------------------

    def fit(
        self,
        lsp_list: Sequence[np.ndarray],
        vdisp_list: Sequence[np.ndarray],
        *,
        lms_seconds: float | None = 120.0,
        frame_rate: float = FRAME_RATE,
        n_components: int | None = None,
        variance: float | None = None,
    ) -> OpticalTransform:
        """Fit W_lms and the residual PCA on training utterances.

        Parameters
        ----------
        lsp_list : sequence of ndarray of shape (T_i, P)
            LSP features (P = 17) of each training utterance.
        vdisp_list : sequence of ndarray of shape (T_i, D)
            Their displacements (:func:`displacements`).
        lms_seconds : float > 0 or None
            W_lms is estimated on the first ``lms_seconds`` of training speech, utterances taken
            in the given order (the paper: 2 minutes); None uses all frames.
        frame_rate : float
            Frames per second, to turn ``lms_seconds`` into frames.
        n_components : int >= 1, optional
            Principal components kept (the paper: 20).
        variance : float in (0, 1], optional
            Keep the fewest components explaining this fraction of the residual variance
            instead.  At most one of ``n_components`` / ``variance``; neither means 20.

        Returns
        -------
        self
        """
        if len(lsp_list) == 0 or len(lsp_list) != len(vdisp_list):
            raise ParameterError("lsp_list and vdisp_list must be non-empty and of equal length")
        if n_components is not None and variance is not None:
            raise ParameterError("give n_components or variance, not both")
        pairs = [_pairs(a, v) for a, v in zip(lsp_list, vdisp_list, strict=True)]
        dims = {(a.shape[1], v.shape[1]) for a, v in pairs}
        if len(dims) != 1:
            raise ParameterError(f"utterances differ in feature dimensions: {sorted(dims)}")
        a = np.vstack([p[0] for p in pairs])
        v = np.vstack([p[1] for p in pairs])
        n_lms = len(a)
        if lms_seconds is not None:
            require(lms_seconds > 0, "lms_seconds", "None or > 0", lms_seconds)
            n_lms = min(len(a), int(round(lms_seconds * frame_rate)))
        x = _with_intercept(a)
        if n_lms < x.shape[1]:
            raise ParameterError(f"W_lms needs at least {x.shape[1]} frames; lms_seconds gives "
                                 f"{n_lms}")
        self.w_lms_ = np.linalg.lstsq(x[:n_lms], v[:n_lms], rcond=None)[0]
        resid = v - x @ self.w_lms_  # Eq. 1, on all training frames
        total = float(np.sum(np.var(v, axis=0)))
        self.explained_variance_lms_ = (1.0 - float(np.sum(np.var(resid, axis=0))) / total
                                        if total > 0 else 0.0)
        self.mean_ = resid.mean(axis=0)
        _, s, vt = np.linalg.svd(resid - self.mean_, full_matrices=False)
        self.explained_variance_ = s**2 / max(len(resid) - 1, 1)
        self.n_lms_frames_ = n_lms
        self.n_frames_ = len(a)
        if variance is not None:
            require(0 < variance <= 1, "variance", "in (0, 1]", variance)
            k = self.n_components_for(variance)
        else:
            k = 20 if n_components is None else n_components
            require(is_int(k) and 1 <= k <= len(s), "n_components",
                     f"an int in [1, {len(s)}]", k)
        self.components_ = vt[: int(k)]
        return self

    def _check_fitted(self) -> None:
        if not hasattr(self, "components_"):
            raise NotFittedError("this OpticalTransform is not fitted; call fit or load first")

    @property
    def n_components(self) -> int:
        """K, the number of principal components kept."""
        self._check_fitted()
        return len(self.components_)

    @property
    def explained_variance_lms(self) -> float:
        """Fraction of the V_disp variance explained by W_lms (all training frames)."""
        self._check_fitted()
        return self.explained_variance_lms_

    @property
    def explained_variance_ratio_(self) -> np.ndarray:
        """(min(n_frames, D),) variance fraction of V_r along each principal axis."""
        self._check_fitted()
        ev = self.explained_variance_
        return ev / ev.sum() if ev.sum() > 0 else ev

    def n_components_for(self, fraction: float) -> int:
        """Fewest principal components explaining ``fraction`` of the residual variance."""
        if not hasattr(self, "explained_variance_"):
            raise NotFittedError("this OpticalTransform is not fitted; call fit or load first")
        require(0 < fraction <= 1, "fraction", "in (0, 1]", fraction)
        ev = self.explained_variance_
        cum = np.cumsum(ev) / ev.sum() if ev.sum() > 0 else np.ones_like(ev)
        return min(int(np.searchsorted(cum, fraction - 1e-12)) + 1, len(ev))

    # -- applying ------------------------------------------------------------------------------

    def predict_lms(self, lsp: np.ndarray) -> np.ndarray:
        """``[lsp, 1] W_lms``: (T, P) -> (T, D)."""
        self._check_fitted()
        a = np.asarray(lsp, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] + 1 != self.w_lms_.shape[0]:
            raise ParameterError(f"lsp must have shape (T, {self.w_lms_.shape[0] - 1}); got "
                                 f"{a.shape}")
        return _with_intercept(a) @ self.w_lms_

    def transform(self, lsp: np.ndarray, vdisp: np.ndarray) -> np.ndarray:
        """``V_rpc``: (T, P), (T, D) -> (T, K), the residual (Eq. 1) on the principal axes."""
        a, v = _pairs(lsp, vdisp)
        resid = v - self.predict_lms(a)
        return (resid - self.mean_) @ self.components_.T

    def inverse(self, lsp: np.ndarray, vrpc: np.ndarray) -> np.ndarray:
        """``V_disp``: (T, P), (T, K) -> (T, D) by Eq. 2 (with the residual mean added back)."""
        self._check_fitted()
        r = np.asarray(vrpc, dtype=np.float64)
        if r.ndim != 2 or r.shape[1] != self.n_components:
            raise ParameterError(f"vrpc must have shape (T, {self.n_components}); got {r.shape}")
        lms = self.predict_lms(lsp)
        if len(lms) != len(r):
            raise ParameterError(f"lsp has {len(lms)} frames, vrpc {len(r)}")
        return lms + r @ self.components_ + self.mean_

    # -- persistence ---------------------------------------------------------------------------

    def save(self, path: str | Path) -> Path:
        """Write the fitted transform (npz + JSON header, kind ``optical-transform`` v1)."""
        self._check_fitted()
        meta = {
            "labels": None if self.labels is None else list(self.labels),
            "config": None if self.config is None else self.config.to_dict(),
            "explained_variance_lms": self.explained_variance_lms_,
            "n_lms_frames": self.n_lms_frames_,
            "n_frames": self.n_frames_,
        }
        arrays = {"w_lms": self.w_lms_, "mean": self.mean_, "components": self.components_,
                  "explained_variance": self.explained_variance_}
        return save_artifact(path, kind=TRANSFORM_KIND, version=TRANSFORM_VERSION,
                             arrays=arrays, meta=meta)

    @classmethod
    def load(cls, path: str | Path) -> OpticalTransform:
        """Read a transform written by :meth:`save`.

        Raises
        ------
        ModelFormatError
            Another kind or version, inconsistent shapes, or a modified file.
        """
        from talkface.errors import ModelFormatError

        arrays, meta = load_artifact(path, kind=TRANSFORM_KIND, versions=TRANSFORM_VERSION)
        need = {"w_lms", "mean", "components", "explained_variance"}
        if set(arrays) != need:
            raise ModelFormatError(path, f"arrays {sorted(arrays)}, expected {sorted(need)}")
        d = arrays["w_lms"].shape[1]
        if arrays["mean"].shape != (d,) or arrays["components"].shape[1:] != (d,):
            raise ModelFormatError(path, "W_lms, mean and components disagree in dimension")
        cfg = meta.get("config")
        obj = cls(labels=meta.get("labels"),
                  config=None if cfg is None else OpticalConfig(**cfg))
        obj.w_lms_ = arrays["w_lms"]
        obj.mean_ = arrays["mean"]
        obj.components_ = arrays["components"]
        obj.explained_variance_ = arrays["explained_variance"]
        obj.explained_variance_lms_ = float(meta["explained_variance_lms"])
        obj.n_lms_frames_ = int(meta["n_lms_frames"])
        obj.n_frames_ = int(meta["n_frames"])
        return obj

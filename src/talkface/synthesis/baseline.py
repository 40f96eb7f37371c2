"""The paper's baseline (Sec. 4.2): per-phone multilinear regression from LSP to V_disp.

For each phone p, ``V_disp ~ [lsp, 1] W_p`` fitted on the labelled training frames of p and
applied to the frames the test utterance's labels give p. Rare phones: every W_p is shrunk
towards the global regression W_g (all training frames), i.e.

    W_p = argmin ||Y_p - X_p W||^2 + lam_p ||W - W_g||^2
        = (X_p^T X_p + lam_p I)^-1 (X_p^T Y_p + lam_p W_g),

with lam_p = ridge * trace(X_g^T X_g) / n_g (the global mean of the squared feature norm, so
``ridge`` is in units of "frames": a phone with n frames is pulled towards W_g with the weight
of ``ridge`` average frames). A phone with no training frames uses W_g. The default ridge of
1 frame barely touches phones with hundreds of frames and keeps a phone with a handful stable.

The paper's baseline uses the test utterance's true phone boundaries, which a user never has;
:func:`aligned_segments` gives the deployable variant's boundaries from audio-only forced
alignment with a trained DBN set.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from talkface.errors import NotFittedError, ParameterError
from talkface.io import load_artifact, save_artifact

BASELINE_KIND = "baseline-regression"
BASELINE_VERSION = 1


def _design(lsp: np.ndarray) -> np.ndarray:
    return np.hstack([np.asarray(lsp, dtype=np.float64), np.ones((len(lsp), 1))])


class PhoneRegression:
    """Per-phone multilinear regression ``[lsp, 1] -> V_disp`` (the paper's baseline).

    Parameters
    ----------
    ridge : float >= 0
        Shrinkage towards the global regression, in units of average frames (see module doc).
    """

    def __init__(self, ridge: float = 1.0) -> None:
        self.ridge = ridge

    def fit(self, lsp_list: Sequence[np.ndarray], vdisp_list: Sequence[np.ndarray],
            segments_list: Sequence[Sequence[tuple[str, int, int]]]) -> PhoneRegression:
        """Fit on training utterances: lsp (T, P), vdisp (T, D), segments (phone, start, end)."""
        if not self.ridge >= 0:
            raise ParameterError(f"ridge must be >= 0; got {self.ridge!r}")
        if not (len(lsp_list) == len(vdisp_list) == len(segments_list)) or not lsp_list:
            raise ParameterError("lsp_list, vdisp_list and segments_list must be equally long "
                                 "and not empty")
        X = np.vstack([_design(x) for x in lsp_list])
        Y = np.vstack([np.asarray(y, dtype=np.float64) for y in vdisp_list])
        n, d = X.shape
        xtx_g = X.T @ X
        self.global_ = np.linalg.lstsq(X, Y, rcond=None)[0]
        lam = self.ridge * np.trace(xtx_g) / n
        by_phone: dict[str, list[np.ndarray]] = {}
        offset = 0
        for x, segs in zip(lsp_list, segments_list, strict=True):
            for p, a, b in segs:
                by_phone.setdefault(p, []).append(np.arange(offset + a, offset + b))
            offset += len(x)
        self.coef_: dict[str, np.ndarray] = {}
        self.n_frames_: dict[str, int] = {}
        for p, idx in sorted(by_phone.items()):
            rows = np.concatenate(idx)
            Xp, Yp = X[rows], Y[rows]
            A = Xp.T @ Xp + lam * np.eye(d)
            self.coef_[p] = np.linalg.solve(A, Xp.T @ Yp + lam * self.global_)
            self.n_frames_[p] = int(len(rows))
        self.lam_ = float(lam)
        return self

    def _check(self) -> None:
        if not hasattr(self, "coef_"):
            raise NotFittedError("PhoneRegression is not fitted; call fit first")

    def predict(self, lsp: np.ndarray, segments: Sequence[tuple[str, int, int]]) -> np.ndarray:
        """``(T, P), [(phone, start, end)] -> V_disp (T, D)``; unknown phones use W_g."""
        self._check()
        X = _design(lsp)
        out = X @ self.global_
        for p, a, b in segments:
            W = self.coef_.get(p)
            if W is not None:
                out[a:b] = X[a:b] @ W
        return out

    def save(self, path: str | Path) -> Path:
        self._check()
        phones = sorted(self.coef_)
        arrays = {"global": self.global_,
                  "coef": np.stack([self.coef_[p] for p in phones]) if phones else
                  np.zeros((0,) + self.global_.shape)}
        return save_artifact(path, kind=BASELINE_KIND, version=BASELINE_VERSION, arrays=arrays,
                             meta={"ridge": self.ridge, "lam": self.lam_, "phones": phones,
                                   "n_frames": [self.n_frames_[p] for p in phones]})

    @classmethod
    def load(cls, path: str | Path) -> PhoneRegression:
        arrays, meta = load_artifact(path, kind=BASELINE_KIND, versions=BASELINE_VERSION)
        self = cls(ridge=float(meta["ridge"]))
        self.global_ = arrays["global"]
        self.coef_ = {p: arrays["coef"][i] for i, p in enumerate(meta["phones"])}
        self.n_frames_ = dict(zip(meta["phones"], meta["n_frames"], strict=True))
        self.lam_ = float(meta["lam"])
        return self


def aligned_segments(model, lpcc: np.ndarray, phones: Sequence[str]) -> list[tuple[str, int, int]]:
    """Phone boundaries from audio-only forced alignment (the deployable baseline's labels)."""
    return model.forced_align(lpcc, list(phones))

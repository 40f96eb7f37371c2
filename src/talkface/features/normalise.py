"""The acoustic front end recorded in a model: per-utterance feature normalisation.

A model trained on normalised features must see the same normalisation at synthesis, so the
front end is part of the model (``model.json`` ``front_end``): ``train_model`` applies it to
every training utterance, ``synthesize`` and the phone recogniser to the input.

``cmvn``      per-utterance cepstral mean and variance normalisation of the LPCC (the audio
              chain): ``c'_td = (c_td - mean_t c_td) / std_t c_td``. A voice's average
              spectral envelope (vocal tract, microphone, room) is a constant added to every
              cepstrum, so removing the mean removes it; dividing by the standard deviation
              undoes the compression of the cepstral range that additive noise causes.
``lsp_mean``  the same mean removal for the LSPs (the LSP map of Eq. 1-2 and the baseline),
              with the training set's mean LSP vector added back so the map keeps its
              operating point: ``l'_td = l_td - mean_t l_td + mu_d``.
``warp``      ``"ml"``: the LSP frequencies warped towards the model (VTLN) by the factor of
              maximum likelihood before the normalisations above
              (:mod:`talkface.features.warp`); recorded when training warp-normalised the
              voice-perturbed copies, and then the default at synthesis. The search needs the
              DBN and the phones, so :func:`talkface.model.synthesize` applies it, not this class.

Public API
----------
FrontEnd, cmvn
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from talkface.errors import ModelFormatError, ParameterError
from talkface.features.warp import WARP_CHOICES

#: Standard deviations below this are treated as this (constant dims, digital silence).
STD_FLOOR = 1e-6


def cmvn(x: np.ndarray, *, variance: bool = True) -> np.ndarray:
    """Per-utterance mean (and variance) normalisation along time: ``(T, D) -> (T, D)``."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2:
        raise ParameterError(f"expected shape (T, D), got {x.shape}")
    if len(x) == 0:
        return x.copy()
    out = x - x.mean(axis=0)
    if variance:
        out /= np.maximum(x.std(axis=0), STD_FLOOR)
    return out


@dataclass
class FrontEnd:
    """What the model does to LPCC and LSP before using them (see the module docstring)."""

    cmvn: bool = False
    lsp_mean: bool = False
    lsp_reference: list[float] = field(default_factory=list)  # (P,) training mean LSP
    warp: str = "none"  # "none" | "ml" (talkface.features.warp.WARP_CHOICES)

    def __post_init__(self) -> None:
        if self.warp not in WARP_CHOICES:
            raise ParameterError(f"front end warp: expected one of {', '.join(WARP_CHOICES)}, "
                                 f"got {self.warp!r}")

    @property
    def name(self) -> str:
        parts = [n for n, on in (("cmvn", self.cmvn), ("lsp-mean", self.lsp_mean),
                                 ("warp-ml", self.warp == "ml")) if on]
        return "+".join(parts) or "none"

    def fit(self, lsp_list: list[np.ndarray]) -> FrontEnd:
        """Record the training mean LSP vector (needed by ``lsp_mean``)."""
        if self.lsp_mean:
            self.lsp_reference = np.vstack(lsp_list).mean(axis=0).tolist()
        return self

    def lpcc(self, lpcc: np.ndarray) -> np.ndarray:
        """The audio chain's observations: ``(T, 15) -> (T, 15)``."""
        return cmvn(lpcc) if self.cmvn else np.asarray(lpcc, dtype=np.float64)

    def lsp(self, lsp: np.ndarray) -> np.ndarray:
        """The LSP map's input: ``(T, 17) -> (T, 17)``."""
        lsp = np.asarray(lsp, dtype=np.float64)
        if not self.lsp_mean:
            return lsp
        if len(self.lsp_reference) != lsp.shape[1]:
            raise ParameterError(f"front end: {len(self.lsp_reference)} reference LSPs for "
                                 f"{lsp.shape[1]}-dimensional LSP features")
        return cmvn(lsp, variance=False) + np.asarray(self.lsp_reference)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "cmvn": self.cmvn, "lsp_mean": self.lsp_mean,
                "lsp_reference": list(self.lsp_reference), "warp": self.warp}

    @classmethod
    def from_dict(cls, doc: dict[str, Any] | None,
                  source: str | Path | None = "model.json") -> FrontEnd:
        if doc is None:
            return cls()
        try:
            out = cls(bool(doc["cmvn"]), bool(doc["lsp_mean"]),
                      [float(v) for v in doc.get("lsp_reference", [])],
                      str(doc.get("warp", "none")))  # models before the warp have none
        except (KeyError, TypeError, ValueError, ParameterError) as exc:
            raise ModelFormatError(source, f"front_end: {exc}") from None
        if out.lsp_mean and not out.lsp_reference:
            raise ModelFormatError(source, "front_end: lsp_mean without a reference")
        return out

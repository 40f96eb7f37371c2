"""The lip measures of the paper's Figure 4 and the figure itself.

Figure 4 compares, over one sentence, the *lip spreading width* (the distance between the two
mouth corners) and the *lip opening height* (upper to lower lip) of the recorded face with those
of the synthesised faces.  Which markers make the two pairs is the corpus's business
(corpus.toml ``[markers]``: ``lip_width_pair``, ``lip_height_pair``).

Public API
----------
lip_curves        markers (T, M, 3) -> width (T,), height (T,) in mm, or None without the pairs
plot_lip_curves   the figure: recorded and synthesised curves over time -> PNG
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from talkface.io import GENERATOR, atomic_output
from talkface.signal import FRAME_RATE

__all__ = ["lip_curves", "plot_lip_curves"]


def lip_curves(
    markers: np.ndarray, labels: Sequence[str], roles: Mapping[str, Any]
) -> tuple[np.ndarray, np.ndarray] | None:
    """Lip spreading width and opening height per frame, mm: ``(T, M, 3) -> (T,), (T,)``.

    ``width[t] = |x_a(t) - x_b(t)|`` for ``roles["lip_width_pair"] = (a, b)``, and the same
    for ``lip_height_pair``.  None when the roles do not name both pairs or ``labels`` lacks
    one of their markers (e.g. a marker set without mouth corners).
    """
    w, h = roles.get("lip_width_pair"), roles.get("lip_height_pair")
    labels = list(labels)
    if not w or not h or not all(m in labels for m in (*w, *h)):
        return None
    x = np.asarray(markers, dtype=np.float64)
    i = [labels.index(m) for m in (*w, *h)]
    return (np.linalg.norm(x[:, i[0]] - x[:, i[1]], axis=1),
            np.linalg.norm(x[:, i[2]] - x[:, i[3]], axis=1))


def plot_lip_curves(
    path: str | Path,
    recorded: tuple[np.ndarray, np.ndarray] | Sequence[Sequence[float]],
    curves: Mapping[str, tuple[np.ndarray, np.ndarray] | Sequence[Sequence[float]]],
    *,
    title: str,
    frame_rate: float = FRAME_RATE,
    legend_columns: int = 2,
) -> Path:
    """Figure 4: width (top) and opening (bottom) against time, recorded (black) and each
    synthesis in ``curves`` (name -> (width, height)); written atomically as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(len(recorded[0])) / frame_rate
    fig, ax = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for k in range(2):
        ax[k].plot(t, recorded[k], "k", lw=2.2, label="recorded")
    for name, curve in curves.items():
        for k in range(2):
            ax[k].plot(t, curve[k], lw=1.0, label=name)
    ax[0].set_ylabel("lip spreading width (mm)")
    ax[1].set_ylabel("lip opening height (mm)")
    ax[1].set_xlabel("time (s)")
    ax[0].set_title(title)
    ax[0].legend(fontsize=7, ncol=legend_columns)
    fig.tight_layout()
    path = Path(path)
    with atomic_output(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png", metadata={"Software": GENERATOR})
    plt.close(fig)
    return path

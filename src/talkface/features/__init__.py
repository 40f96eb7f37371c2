"""Features: acoustic (LPCC and LSP at the marker frame rate) and, beside it, optical.

Public API (acoustic)
---------------------
AcousticConfig, acoustic_features, acoustic_features_reference: see
:mod:`talkface.features.acoustic`.
"""

from talkface.features.acoustic import (
    AcousticConfig,
    acoustic_features,
    acoustic_features_reference,
)

__all__ = ["AcousticConfig", "acoustic_features", "acoustic_features_reference"]

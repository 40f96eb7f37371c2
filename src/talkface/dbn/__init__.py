"""Independent, coupled and product HMMs over joint audio-visual states (Sec. 2.2, 3).

One engine serves all three kinds: a phone model is a single-chain HMM over the joint states
``(i_a, i_v)`` within the asynchrony band, with emissions tied per chain (Eq. 9); the kinds
differ only in how the joint transitions are parameterised and re-estimated.  See
``docs/dbn.md``.

Public API
----------
Topology            joint states, allowed arcs, counts (Table 3)
DBNConfig           hyperparameters (kind, states, asynchrony, floors, iteration caps)
fit_dbn             HInit / HRest / HERest training over a corpus's features -> PhoneDBNSet
PhoneDBNSet         decode_audio_only, decode, decode_causal, posteriors, log_likelihood,
                    forced_align, visual_mean_path, visual_means, audio_means,
                    transition_matrix, save
DecodeResult, PosteriorResult, BackoffWarning
"""

from talkface.dbn.models import (
    KINDS,
    DBNConfig,
    DecodeResult,
    PhoneDBNSet,
    PosteriorResult,
)
from talkface.dbn.topology import SentenceModel, Topology, build_sentence
from talkface.dbn.training import BackoffWarning, fit_dbn

__all__ = [
    "KINDS",
    "BackoffWarning",
    "DBNConfig",
    "DecodeResult",
    "PhoneDBNSet",
    "PosteriorResult",
    "SentenceModel",
    "Topology",
    "build_sentence",
    "fit_dbn",
]

"""talkface: speech in, talking 3-D face out.

An implementation of Xue, Borgstrom, Jiang, Bernstein & Alwan, "Acoustically-driven talking face
synthesis using dynamic Bayesian networks" (ICME 2006).

Subpackages
-----------
corpus      utterances on disk: audio, C3D markers, phone labels, corpus.toml
features    acoustic (LPCC, LSP at 120 Hz) and optical (cleaning, W_lms, PCA) features
dbn         independent, coupled and product HMMs over joint audio-visual states
synthesis   state paths to marker trajectories, the regression baseline, deformation, video
evaluation  metrics, state-path statistics and the paper's experiment
"""

__version__ = "0.1.0"

"""Settings of the optical preprocessing."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from talkface.signal import FRAME_RATE
from talkface.validation import is_int, require


@dataclass(frozen=True)
class OpticalConfig:
    """Settings of the optical preprocessing (:func:`clean_markers`).

    Attributes
    ----------
    frame_rate : float > 0
        Marker frames per second (the paper: 120).
    max_spline_gap : int >= 0
        Interior gaps of at most this many frames are filled by a cubic spline through the
        marker's own track; longer and edge gaps by the low-rank fill.
    fill_rank : int >= 1 or None
        Principal components of the other markers used to reconstruct a long gap; None chooses
        it per gap by blocked cross-validation on the frames where the marker was seen.
    fill_max_rank : int >= 1
        Largest rank the cross-validation tries.
    drop_eyebrows : bool
        Step 2: exclude the eyebrow markers from the output.
    drop_nose_ridge : bool
        Drop the nose-ridge marker after head-motion compensation (as the paper).
    drop_head_reference : bool
        Also leave the other head-reference markers out of the output (after all five steps, so
        the cleaning itself is unchanged). After head-motion compensation they are constant
        but for noise: as speech features they carry nothing, drag the mean per-dimension
        correlation towards zero and blow up range- and variance-normalised distances.
    lowpass_hz : float > 0 or None
        Step 4 cutoff (-6 dB point of the zero-phase filter); None skips the step.
    lowpass_order : int >= 1
        Butterworth order of one pass (sosfiltfilt doubles it).
    head_size_mm : float > 0 or None
        Step 5: the head-size pair of the neutral face is scaled to this distance; None keeps the
        talker's own size (scale 1), which is right for a single-talker corpus.
    min_frames : int >= 4
        Fewer recorded frames than this is a DataError.
    head_pose_hz : float > 0 or None
        Cutoff of the low-pass applied to the per-frame head pose (:func:`smooth_pose`); None
        uses every frame's own fit.  The head is a heavy rigid body whose motion lies well
        below this, while the pose fitted to 4 jittering references is noisy, and a lever arm of
        about 100 mm from the references to the lips magnifies that noise.
    spatial_denoise : bool
        After the low-pass, shrink the principal components of the utterance's markers by
        their Wiener gain (:func:`spatial_denoise`); needs ``lowpass_hz``.
    """

    frame_rate: float = FRAME_RATE
    max_spline_gap: int = 10
    fill_rank: int | None = None
    fill_max_rank: int = 30
    drop_eyebrows: bool = True
    drop_nose_ridge: bool = True
    drop_head_reference: bool = True
    lowpass_hz: float | None = 15.0
    lowpass_order: int = 4
    head_size_mm: float | None = None
    min_frames: int = 8
    head_pose_hz: float | None = 4.0
    spatial_denoise: bool = True

    def __post_init__(self) -> None:
        require(self.frame_rate > 0, "frame_rate", "> 0", self.frame_rate)
        require(is_int(self.max_spline_gap) and self.max_spline_gap >= 0,
                 "max_spline_gap", "an int >= 0", self.max_spline_gap)
        require(self.fill_rank is None or (is_int(self.fill_rank)
                                            and self.fill_rank >= 1),
                 "fill_rank", "None or an int >= 1", self.fill_rank)
        require(is_int(self.fill_max_rank) and self.fill_max_rank >= 1,
                 "fill_max_rank", "an int >= 1", self.fill_max_rank)
        require(self.lowpass_hz is None or 0 < self.lowpass_hz < self.frame_rate / 2,
                 "lowpass_hz", f"None or in (0, {self.frame_rate / 2}) Hz", self.lowpass_hz)
        require(is_int(self.lowpass_order) and self.lowpass_order >= 1,
                 "lowpass_order", "an int >= 1", self.lowpass_order)
        require(self.head_size_mm is None or self.head_size_mm > 0, "head_size_mm",
                 "None or > 0", self.head_size_mm)
        require(is_int(self.min_frames) and self.min_frames >= 4, "min_frames",
                 "an int >= 4", self.min_frames)

    def to_dict(self) -> dict[str, object]:
        """The settings as a JSON-serialisable dict (for transform metadata)."""
        return dataclasses.asdict(self)

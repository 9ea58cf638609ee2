"""The paper's video preprocessing (§3): mean frame removal, region of interest, space-time
frames, resizing to the CNN input; composed in `pipeline`."""

from estimator.preprocessing.mean_removal import (
    DEFAULT_PIXEL_SCALE,
    RunningMeanRemover,
    mean_frame,
    remove_mean,
)
from estimator.preprocessing.pipeline import (
    PreprocessConfig,
    RealtimePreprocessor,
    preprocess_offline,
)
from estimator.preprocessing.resize import aspect_crop, fit_resize
from estimator.preprocessing.roi import PAPER_ROI_FRACTION_HW, Roi, RoiConfig, RoiTracker, roi_size
from estimator.preprocessing.spacetime import (
    PAPER_K,
    SpaceTimeBuffer,
    spacetime_indices_causal,
    spacetime_indices_offline,
    spacetime_offline,
)

__all__ = [
    "DEFAULT_PIXEL_SCALE",
    "PAPER_K",
    "PAPER_ROI_FRACTION_HW",
    "PreprocessConfig",
    "RealtimePreprocessor",
    "Roi",
    "RoiConfig",
    "RoiTracker",
    "RunningMeanRemover",
    "SpaceTimeBuffer",
    "aspect_crop",
    "fit_resize",
    "mean_frame",
    "preprocess_offline",
    "remove_mean",
    "roi_size",
    "spacetime_indices_causal",
    "spacetime_indices_offline",
    "spacetime_offline",
]

"""Two-stage training of the paper's RCNN (§4-5): presets, stages, caches, orchestration."""

from estimator.training.armax_fit import train_armax
from estimator.training.features import cached_features, cached_frames, extract_features
from estimator.training.options import TrainOptions, TrainResult
from estimator.training.presets import (
    PRESETS,
    CNNStageConfig,
    LSTMStageConfig,
    TrainingPlan,
    resolve_plan,
)
from estimator.training.trainer import train

__all__ = [
    "PRESETS",
    "CNNStageConfig",
    "LSTMStageConfig",
    "TrainOptions",
    "TrainResult",
    "TrainingPlan",
    "cached_features",
    "cached_frames",
    "extract_features",
    "resolve_plan",
    "train",
    "train_armax",
]

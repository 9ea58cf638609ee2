"""Neural force estimation models: CNN backbones, recurrent regressors and the RCNN."""

from estimator.models.compact import CompactCNN
from estimator.models.rcnn import BACKBONES, CASES, RCNN, Backbone, RCNNConfig
from estimator.models.recurrent import (
    CELLS,
    PAPER_TABLE3,
    CIFGCell,
    CIFGGates,
    RecurrentRegressor,
    RecurrentState,
)
from estimator.models.vgg16 import LoadReport, VGG16Regressor, load_torchvision_weights

__all__ = [
    "BACKBONES",
    "CASES",
    "CELLS",
    "PAPER_TABLE3",
    "RCNN",
    "Backbone",
    "CIFGCell",
    "CIFGGates",
    "CompactCNN",
    "LoadReport",
    "RCNNConfig",
    "RecurrentRegressor",
    "RecurrentState",
    "VGG16Regressor",
    "load_torchvision_weights",
]

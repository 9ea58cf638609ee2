"""Built-in estimators; importing this package registers them."""

from estimator.estimators.armax import ArmaxEstimator
from estimator.estimators.momentum import MomentumObserver
from estimator.estimators.oracle import OracleEstimator
from estimator.estimators.rcnn import RCNNEstimator, ToolLSTMEstimator, VideoLSTMEstimator
from estimator.estimators.zero import ZeroEstimator

__all__ = [
    "ArmaxEstimator",
    "MomentumObserver",
    "OracleEstimator",
    "RCNNEstimator",
    "ToolLSTMEstimator",
    "VideoLSTMEstimator",
    "ZeroEstimator",
]

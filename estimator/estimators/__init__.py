"""Built-in estimators; importing this package registers them."""

from estimator.estimators.momentum import MomentumObserver
from estimator.estimators.oracle import OracleEstimator
from estimator.estimators.zero import ZeroEstimator

__all__ = ["MomentumObserver", "OracleEstimator", "ZeroEstimator"]

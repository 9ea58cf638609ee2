"""Built-in estimators; importing this package registers them."""

from estimator.estimators.oracle import OracleEstimator
from estimator.estimators.zero import ZeroEstimator

__all__ = ["OracleEstimator", "ZeroEstimator"]

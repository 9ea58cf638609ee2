"""Tool-tissue wrench estimators, the zenoh service that hosts them, and the paper's RCNN."""

from estimator.base import Estimator
from estimator.observation import Observation, WrenchEstimate
from estimator.registry import available, create, register

__all__ = ["Estimator", "Observation", "WrenchEstimate", "available", "create", "register"]

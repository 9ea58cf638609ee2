"""Test-only estimators that misbehave on purpose, registered through an entry point."""

from __future__ import annotations

import threading

import numpy as np

from estimator.base import Estimator
from estimator.observation import FloatArray, Observation


class NanEstimator(Estimator):
    """Returns a NaN wrench: the service sends it, the client must refuse it."""

    def __init__(self, **_: object) -> None:
        pass

    def reset(self) -> None:
        pass

    def update(self, observation: Observation) -> FloatArray:
        return np.full(6, np.nan)


class HangEstimator(Estimator):
    """Answers `hang_after` observations with [fx, 0, 0, 0, 0, 0], then blocks in `update`."""

    def __init__(self, hang_after: int = 0, fx: float = 0.0, **_: object) -> None:
        self.hang_after = int(hang_after)
        self.fx = float(fx)
        self.count = 0

    def reset(self) -> None:
        self.count = 0

    def update(self, observation: Observation) -> FloatArray:
        self.count += 1
        if self.count > self.hang_after:
            threading.Event().wait()  # never set: a hung model
        return np.array([self.fx, 0.0, 0.0, 0.0, 0.0, 0.0])


class CounterEstimator(Estimator):
    """Fx = number of updates since the last reset: shows whether state was reset."""

    def __init__(self, **_: object) -> None:
        self.count = 0

    def reset(self) -> None:
        self.count = 0

    def update(self, observation: Observation) -> FloatArray:
        self.count += 1
        return np.array([float(self.count), 0.0, 0.0, 0.0, 0.0, 0.0])

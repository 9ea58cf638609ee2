"""`oracle`: the privileged ground-truth wrench, the upper bound of any estimator."""

from __future__ import annotations

from typing import Any

import numpy as np

from estimator.base import Estimator, InputNeeds
from estimator.observation import FloatArray, Observation
from estimator.registry import register


@register("oracle")
class OracleEstimator(Estimator):
    """Returns the observation's true wrench (what a perfect sensor would read)."""

    takes_model = False

    def __init__(self, **_: Any) -> None:
        pass

    def reset(self) -> None:
        pass

    def input_needs(self) -> InputNeeds:
        return InputNeeds(cameras=(), max_frame_px=0, tool=False)  # only the privileged true wrench

    def update(self, observation: Observation) -> FloatArray:
        return np.asarray(observation.true_wrench, dtype=np.float64).copy()

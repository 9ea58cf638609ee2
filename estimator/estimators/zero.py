"""`zero`: no feedback at all, the lower bound of any estimator."""

from __future__ import annotations

from typing import Any

import numpy as np

from estimator.base import Estimator, InputNeeds
from estimator.observation import FloatArray, Observation
from estimator.registry import register


@register("zero")
class ZeroEstimator(Estimator):
    """Always returns a zero wrench."""

    takes_model = False

    def __init__(self, **_: Any) -> None:
        pass

    def reset(self) -> None:
        pass

    def input_needs(self) -> InputNeeds:
        return InputNeeds(cameras=(), max_frame_px=0, tool=False)  # nothing

    def update(self, observation: Observation) -> FloatArray:
        return np.zeros(6)

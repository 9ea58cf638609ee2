"""`zero`: no feedback at all, the lower bound of any estimator."""

from __future__ import annotations

from typing import Any

import numpy as np

from estimator.base import Estimator, InputNeeds
from estimator.observation import FloatArray, Observation
from estimator.registry import register


@register("zero")
class ZeroEstimator(Estimator):
    """Always returns a zero wrench.

    Args:
        frames: How many leading frames it says it reads (and ignores): 0 by default; 1
            puts a video estimator's frame on the wire at no compute cost, to measure the
            transport alone (bench/transport.py).
    """

    takes_model = False

    def __init__(self, frames: int = 0, **_: Any) -> None:
        if isinstance(frames, bool) or not isinstance(frames, int) or not 0 <= frames <= 16:
            raise ValueError(f"zero: frames must be an integer in 0..16, got {frames!r}")
        self.frames = frames

    def reset(self) -> None:
        pass

    def input_needs(self) -> InputNeeds:
        if self.frames:
            return InputNeeds(cameras=tuple(range(self.frames)), tool=False)
        return InputNeeds(cameras=(), max_frame_px=0, tool=False)  # nothing

    def update(self, observation: Observation) -> FloatArray:
        return np.zeros(6)

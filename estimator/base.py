"""The estimator interface: causal, reset per episode, one wrench per observation."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar

from estimator.observation import FloatArray, Observation


class Estimator(ABC):
    """A causal tool-tissue wrench estimator.

    Subclasses see only the past and present: `reset()` at episode start, then
    `update(observation)` once per observation, in order.
    """

    #: Registry name, set by `register`.
    name: str = ""
    #: Whether it reads a model file (option model=PATH). None: it does not say (a plugin),
    #: so a model given to it is passed on unchecked; False: `teleop run --model` is refused.
    takes_model: ClassVar[bool | None] = None

    @abstractmethod
    def reset(self) -> None:
        """Forget all state (recurrent state, running means) before a new episode."""

    @abstractmethod
    def update(self, observation: Observation) -> FloatArray:
        """Return the wrench [N, N m] in the sensor frame, (6,), for this observation."""

    def describe(self) -> dict[str, Any]:
        """Small JSON-able description for reports."""
        return {"name": self.name}

"""The estimator interface: causal, reset per episode, one wrench per observation."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

from estimator.observation import FloatArray, Observation

#: An estimator that says nothing of its frames is sent at most this many, each at most
#: `DEFAULT_MAX_FRAME_PX` pixels (a 1080p frame).
DEFAULT_MAX_FRAMES = 4
DEFAULT_MAX_FRAME_PX = 1920 * 1080


@dataclass(frozen=True)
class InputNeeds:
    """What an estimator reads of an observation (published on the service's `info` key).

    The service refuses observations larger than these needs allow (`max_observation_bytes`
    in `estimator.transport.protocol`), and a client sends only the frames they name.

    Attributes:
        cameras: Indices into `Observation.frames` it reads; None: it does not say (frames
            0..`DEFAULT_MAX_FRAMES`-1 are sent and accepted).
        frame_hw: The (height, width) it was trained on, None if any size works.
        max_frame_px: Largest frame it accepts, height x width [px].
        tool: Whether it reads `x_tool`.
        joints: nq = nv it needs (q, dq, tau), None if it does not read them.
    """

    cameras: tuple[int, ...] | None = None
    frame_hw: tuple[int, int] | None = None
    max_frame_px: int = DEFAULT_MAX_FRAME_PX
    tool: bool = True
    joints: int | None = None

    @property
    def n_frames(self) -> int:
        """How many leading frames of an observation it may read."""
        if self.cameras is None:
            return DEFAULT_MAX_FRAMES
        return max(self.cameras) + 1 if self.cameras else 0

    def to_json(self) -> dict[str, Any]:
        return {
            "cameras": list(self.cameras) if self.cameras is not None else None,
            "n_frames": self.n_frames,
            "frame_hw": list(self.frame_hw) if self.frame_hw is not None else None,
            "max_frame_px": self.max_frame_px if self.n_frames else 0,
            "tool": self.tool,
            "joints": self.joints,
        }


#: The needs of an estimator that reads only the tool vector (or nothing but ground truth).
NO_FRAMES = InputNeeds(cameras=(), max_frame_px=0)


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

    def input_needs(self) -> InputNeeds:
        """What it reads of an observation; the default says nothing (`InputNeeds()`)."""
        return InputNeeds()

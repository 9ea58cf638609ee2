"""What the slave sends the estimator each camera frame, and what comes back."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
ImageArray = npt.NDArray[np.uint8]

WRENCH_COMPONENTS = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")
TOOL_DIM = 8  # X_tool = [P (3), Lambda (3), theta (1), s (1)]


@dataclass
class Observation:
    """One synchronized sample of the slave, taken at camera rate.

    Attributes:
        seq: Sequence number within the episode, starting at 0.
        sim_time_s: Simulated time of the sample [s].
        wall_time_s: Wall-clock time when it was published [s] (time.time()).
        frames: Per-camera uint8 RGB images, each (H, W, 3).
        x_tool: The paper's tool vector [P (m), Lambda (unit), theta (rad), s (1 open)], (8,).
        q: Joint positions [rad], (nq,).
        dq: Joint velocities [rad/s], (nv,).
        tau: Applied joint torques [N m], (nv,).
        true_wrench: Privileged ground truth [N, N m] in the sensor frame, (6,); only `oracle`
            and logging may read it.
        task: Optional label of the episode's task ("push", "pull", ...).
    """

    seq: int
    sim_time_s: float
    wall_time_s: float
    frames: list[ImageArray]
    x_tool: FloatArray
    q: FloatArray
    dq: FloatArray
    tau: FloatArray
    true_wrench: FloatArray = field(default_factory=lambda: np.zeros(6))
    task: str = ""


@dataclass(frozen=True)
class WrenchEstimate:
    """An estimator's answer to one observation.

    Attributes:
        seq: Sequence number of the observation it answers.
        wrench: [Fx Fy Fz (N), Tx Ty Tz (N m)] in the F/T sensor frame, (6,).
        received_wall_s: Wall time when the estimator received the observation [s].
        computed_wall_s: Wall time when the estimate was ready [s].
    """

    seq: int
    wrench: FloatArray
    received_wall_s: float = 0.0
    computed_wall_s: float = 0.0

"""Budgets of `estimator experiments`: what every experiment trains, and for how long.

`BUDGETS["full"]` runs the whole paper study (six cases, three cells, ARMAX, a REDUCED VGG16)
on the recorded dataset (its measured wall time: docs/results/README.md); `BUDGETS["quick"]`
runs it all on tiny synthetic episodes in well under a minute (CI). Every number here is
written into the report beside the paper's.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

#: The six cases of the paper's table 4, in its order: (case, loss).
CASES: tuple[tuple[str, str], ...] = (
    ("I", "A"),
    ("I", "B"),
    ("II", "A"),
    ("II", "B"),
    ("III", "A"),
    ("III", "B"),
)
#: Recurrent cells compared in case III-A (§5.3): the paper's choice first.
CELLS: tuple[str, ...] = ("cifg", "lstm", "gru")


@dataclass(frozen=True)
class ExperimentBudget:
    """How much every experiment trains and measures.

    Attributes:
        name: "full" or "quick".
        preset: Training preset of every model (`training.PRESETS`).
        cnn_epochs: Stage-1 epochs of the shared compact CNN when it is trained here
            (None: the preset's).
        lstm_epochs: Stage-2 epochs of every case, loss and cell (compact CNN or none).
        vgg16_cnn_iterations: Stage-1 optimizer steps of the REDUCED VGG16.
        vgg16_lstm_epochs: Its stage-2 epochs.
        vgg16_max_train_episodes: Training episodes it sees at most.
        vgg16_max_heldout_episodes: Held-out episodes of its split at most.
        vgg16_test_per_task: Test episodes per task both backbones are compared on.
        noise_sigmas: Standard deviations of the Gaussian noise added to the normalized tool
            data (its position spans +/-1) [normalized units].
        fps_frames: Observations timed per backbone for frames per second.
        train_preprocessing: Frames every model learns from ("realtime": what the running
            estimator sees; "offline": the paper's).
    """

    name: str
    preset: str
    cnn_epochs: float | None
    lstm_epochs: float
    vgg16_cnn_iterations: int
    vgg16_lstm_epochs: float
    vgg16_max_train_episodes: int
    vgg16_max_heldout_episodes: int
    vgg16_test_per_task: int
    noise_sigmas: tuple[float, ...]
    fps_frames: int
    train_preprocessing: str = "realtime"

    def __post_init__(self) -> None:
        if self.lstm_epochs <= 0 or self.vgg16_lstm_epochs <= 0:
            raise ValueError("lstm_epochs and vgg16_lstm_epochs must be > 0")
        if self.vgg16_cnn_iterations < 1 or self.fps_frames < 2:
            raise ValueError("vgg16_cnn_iterations must be >= 1 and fps_frames >= 2")
        if not self.noise_sigmas or self.noise_sigmas[0] != 0.0:
            raise ValueError("noise_sigmas must start with 0 (the clean reference)")
        if self.train_preprocessing not in ("offline", "realtime"):
            raise ValueError(f"train_preprocessing: {self.train_preprocessing!r}")

    def with_overrides(
        self, lstm_epochs: float | None = None, vgg16_cnn_iterations: int | None = None
    ) -> ExperimentBudget:
        """This budget with the stage-2 epochs or the VGG16 steps replaced where given."""
        changes: dict[str, Any] = {}
        if lstm_epochs is not None:
            changes["lstm_epochs"] = lstm_epochs
        if vgg16_cnn_iterations is not None:
            changes["vgg16_cnn_iterations"] = vgg16_cnn_iterations
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (written into results.json)."""
        return dataclasses.asdict(self)


BUDGETS: dict[str, ExperimentBudget] = {
    "full": ExperimentBudget(
        name="full",
        preset="cpu",
        cnn_epochs=None,  # the cpu preset's 8 epochs, as `make model` trains the shipped CNN
        lstm_epochs=30,
        vgg16_cnn_iterations=100,
        vgg16_lstm_epochs=20,
        vgg16_max_train_episodes=5,
        vgg16_max_heldout_episodes=2,
        vgg16_test_per_task=2,
        noise_sigmas=(0.0, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0),
        fps_frames=60,
    ),
    "quick": ExperimentBudget(
        name="quick",
        preset="quick",
        cnn_epochs=None,
        lstm_epochs=2,
        vgg16_cnn_iterations=1,
        vgg16_lstm_epochs=1,
        vgg16_max_train_episodes=1,
        vgg16_max_heldout_episodes=1,
        vgg16_test_per_task=1,
        noise_sigmas=(0.0, 0.1, 0.5),
        fps_frames=4,
    ),
}

"""Budgets of `estimator experiments`: what every experiment trains, and for how long.

`BUDGETS["full"]` runs the whole paper study (six cases, three cells, ARMAX, a REDUCED VGG16)
on the recorded dataset (its measured wall time: docs/results/README.md); `BUDGETS["quick"]`
runs it all on tiny synthetic episodes in well under a minute (CI). Every number here is
written into the report beside the paper's.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from estimator.checks import path_arg
from estimator.cli import torch_device
from robots.config import check_fields, field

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
    cnn_epochs: float | None = field(gt=0.0)
    lstm_epochs: float = field(gt=0.0)
    vgg16_cnn_iterations: int = field(min=1)
    vgg16_lstm_epochs: float = field(gt=0.0)
    vgg16_max_train_episodes: int = field(min=1)
    vgg16_max_heldout_episodes: int = field(min=1)
    vgg16_test_per_task: int = field(min=1)
    noise_sigmas: tuple[float, ...] = field(min=0.0)
    fps_frames: int = field(min=2)
    train_preprocessing: str = field("realtime", choices=("offline", "realtime"))

    def __post_init__(self) -> None:
        check_fields(self)  # types and the bounds declared on the fields
        if not self.noise_sigmas or self.noise_sigmas[0] != 0.0:
            raise ValueError("noise_sigmas: must start with 0 (the clean reference)")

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


@dataclass(frozen=True)
class ExperimentOptions:
    """What `estimator experiments` asks for (each field with a help is one of its options,
    `estimator.cli.add_options`).

    Attributes:
        out_dir: Where report.md, results.json and the PNGs go.
        work_dir: Models, caches and (quick) synthetic data; kept between runs to resume.
        data_dir: Training episodes (None with `quick`: synthetic ones are written).
        test_dir: Held-out test episodes (None: the held-out split of `data_dir`).
        quick: Tiny budgets (`BUDGETS["quick"]`) instead of the full ones.
        reuse_cnn: A trained compact CNN to reuse (a case II/III model or a run's ``cnn``
            checkpoint) instead of training stage 1 here.
        paper_tables: The paper's tables (None: the shipped ones, `resources.paper_tables`).
        seed: Seeds the split, training and the tool noise.
        device: Torch device.
        lstm_epochs: Override of the budget's stage-2 epochs.
        vgg16_iterations: Override of the budget's VGG16 stage-1 steps.
        fresh: Retrain models found in `work_dir`.
        command: The command line, for the report.
    """

    out_dir: Path = field(flag="--out", parse=path_arg, metavar="DIR", help="report directory")
    work_dir: Path = field(
        Path("runs/experiments"),
        flag="--work",
        metavar="DIR",
        help="models and caches; a rerun resumes from them (default %(default)s)",
    )
    data_dir: Path | None = field(
        None,
        flag="--data",
        metavar="DIR",
        help="training episodes (required unless --quick, which writes synthetic ones)",
    )
    test_dir: Path | None = field(
        None,
        flag="--test-data",
        metavar="DIR",
        help="held-out test episodes (default: the held-out split of --data)",
    )
    quick: bool = field(
        False, help="tiny budgets; without --data, on synthetic episodes written to --work (CI)"
    )
    reuse_cnn: Path | None = field(
        None,
        metavar="MODEL",
        help="reuse this trained compact CNN (a case II/III model: its stem or either file, "
        "or MODEL.run/cnn) instead of training stage 1; a case III model is also scored as "
        "'shipped'",
    )
    paper_tables: Path | None = field(
        None,
        metavar="PATH",
        help="the paper's tables (default: the shipped docs/paper_tables.json)",
    )
    seed: int = field(0, min=0, help="seed, >= 0 (default %(default)s)")
    device: str = field("cpu", parse=torch_device, help="torch device (default cpu)")
    lstm_epochs: float | None = field(None, gt=0.0, metavar="E", help="override stage-2 epochs")
    vgg16_iterations: int | None = field(None, min=1, metavar="N", help="override VGG16 steps")
    fresh: bool = field(False, help="retrain models found in --work")
    command: str = ""

    def __post_init__(self) -> None:
        check_fields(self)  # types and the bounds declared on the fields

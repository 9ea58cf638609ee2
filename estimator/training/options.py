"""The options of `estimator train` (`TrainOptions`), checked up front, and what a run returns."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from estimator.checks import check_out_dir, out_dir_problem
from estimator.model_info import CheckpointFiles, checkpoint_files, run_dir_of
from estimator.torch_device import check_device
from estimator.training.features import Mode
from estimator.training.presets import (
    TrainingPlan,
)
from estimator.training.run_folder import run_started


@dataclass(frozen=True)
class TrainOptions:
    """What `estimator train` asks for.

    Attributes:
        data_dir: Directory of episode files.
        out: Model path (stem; writes ``<out>.safetensors`` and ``<out>.json``).
        case: "I", "II" or "III".
        loss: "A" or "B".
        backbone: "compact" or "vgg16".
        preset: Name in `presets.PRESETS`.
        seed: Seeds the split, the initialization, the data order and dropout.
        camera: Camera index the video cases use.
        init_weights: CNN initialization: torchvision VGG16 ``.pth`` (ImageNet) or a model
            checkpoint holding the same backbone.
        reuse_cnn: Skip stage 1 and take the trained CNN of this model (case II/III) or of a
            run's finished ``cnn`` checkpoint (`cnn_reuse`); its plan's stage 1 is recorded.
        cell: Recurrent cell instead of the preset's LSTM-CIFG ("lstm", "gru").
        video_dropout: Stage 2's dropout on phi_video instead of the preset's
            (`LSTMStageConfig.video_dropout`).
        stored_state: Stage 2's windows start from stored states instead of zeros, or not
            (`LSTMStageConfig.stored_state`; None: the preset's).
        stored_state_share: The share of those windows that do (`LSTMStageConfig.
            stored_state_share`; None: the preset's).
        tool_position_jitter_m: Stage 2's translation augmentation of the tool positions
            (`LSTMStageConfig.tool_position_jitter_m`; None: the preset's).
        time_steps: Stage 2's window length T (`RCNNConfig.time_steps`; None: the preset's).
        tool_readout: The input-linear head term on phi_tool (`RCNNConfig.tool_readout`;
            None: the preset's, off).
        max_train_episodes, max_heldout_episodes: Use at most this many episodes of each side
            of the split (None: the preset's limit, if any).
        resume: Continue the run in ``<out>.run/``.
        overwrite: Discard the checkpoints of an earlier run in ``<out>.run/`` (keeps caches)
            and replace a model at `out`; without it (or `resume`) either is refused.
        test_fraction: Share of episodes held out (per task).
        test_episodes: Explicit held-out episodes (ids or file names) instead.
        cnn_epochs, cnn_iterations, lstm_epochs, lstm_iterations: Budget overrides.
        cache_dir: Where frame and feature caches go (default ``<out>.run/cache``).
        device: Torch device ("cpu", "cuda").
        preprocessing: Space-time frames stage 1 trains on and phi_video is extracted from:
            "offline" (the paper: whole-sequence mean, frames t - k, t, t + k) or "realtime"
            (what the running estimator sees: running mean, frames t - 2k, t - k, t).
        progress: Show progress bars.
        threads: torch threads of this process (None: torch's default; under torchrun,
            the cores divided by the processes per host).
        stop_after: Stop after this many optimizer steps (simulates an interruption).
    """

    data_dir: Path
    out: Path
    case: str = "III"
    loss: str = "A"
    backbone: str = "compact"
    preset: str = "cpu"
    seed: int = 0
    camera: int = 0
    init_weights: Path | None = None
    reuse_cnn: Path | None = None
    cell: str | None = None
    video_dropout: float | None = None
    stored_state: bool | None = None
    stored_state_share: float | None = None
    tool_position_jitter_m: float | None = None
    time_steps: int | None = None
    tool_readout: bool | None = None
    max_train_episodes: int | None = None
    max_heldout_episodes: int | None = None
    resume: bool = False
    overwrite: bool = False
    test_fraction: float = 0.25
    test_episodes: tuple[str, ...] | None = None
    cnn_epochs: float | None = None
    cnn_iterations: int | None = None
    lstm_epochs: float | None = None
    lstm_iterations: int | None = None
    cache_dir: Path | None = None
    device: str = "cpu"
    preprocessing: Mode = "offline"
    progress: bool = True
    threads: int | None = None
    stop_after: int | None = None


class TrainResult(NamedTuple):
    """Outcome of `train`.

    Attributes:
        model: The model files (written only when `completed`).
        run_dir: The run directory.
        plan: The resolved plan.
        history: Per stage, one record per epoch.
        completed: False when `stop_after` interrupted the run.
    """

    model: CheckpointFiles
    run_dir: Path
    plan: TrainingPlan
    history: dict[str, list[dict[str, Any]]]
    completed: bool


def check_train_options(opts: TrainOptions) -> None:
    """Refuse what can be refused before any episode is read or anything is written: a
    negative seed, fewer than one thread, a device torch cannot run on, output paths that
    cannot be made, and (without `overwrite`) an earlier run or a model at `opts.out`.

    Raises:
        ValueError: Naming the option and what is wrong with it.
    """
    if opts.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {opts.seed}")
    if opts.resume and opts.overwrite:
        raise ValueError("--resume and --overwrite exclude each other: go on, or start again")
    if opts.threads is not None and opts.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {opts.threads}")
    check_device(opts.device, "--device")
    files = checkpoint_files(opts.out)
    why = out_dir_problem(files.config.parent)
    if why is not None:
        raise ValueError(f"--out {opts.out}: the model's folder {files.config.parent} {why}")
    if opts.cache_dir is not None:
        check_out_dir(opts.cache_dir, "--cache")
    armax = opts.case == "armax"
    run_dir = run_dir_of(opts.out)
    if not armax:
        if run_dir.exists() and not run_dir.is_dir():
            raise ValueError(f"--out {opts.out}: {run_dir} exists and is not a folder")
        if opts.resume and not (run_dir / "plan.json").is_file():
            raise ValueError(f"{run_dir}: nothing to resume (no plan.json); drop --resume")
    if opts.overwrite or (opts.resume and not armax):
        return
    if not armax and run_started(run_dir):
        raise ValueError(
            f"{run_dir}: holds an earlier run; pass --resume to continue it or --overwrite"
        )
    existing = [f for f in files if f.exists()]
    if existing:
        raise ValueError(
            f"--out {opts.out}: {' and '.join(map(str, existing))} "
            f"{'hold' if len(existing) > 1 else 'holds'} a model already; pass --overwrite to "
            "replace it"
        )

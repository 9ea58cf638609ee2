"""The options of `estimator train` (`TrainOptions`), checked up front, and what a run returns."""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from estimator.checks import check_out_dir, out_dir_problem, path_arg
from estimator.cli import torch_device
from estimator.model_info import CheckpointFiles, checkpoint_files, run_dir_of
from estimator.models.rcnn import RCNNConfig
from estimator.models.recurrent import CELLS
from estimator.torch_device import check_device
from estimator.training.features import MODES, Mode
from estimator.training.presets import LOSSES, PRESETS, LSTMStageConfig, TrainingPlan
from estimator.training.run_folder import run_started
from robots.config import check_fields, field

#: The argument group of the budget overrides in `estimator train --help`.
BUDGET_GROUP = "budget overrides (otherwise the preset's)"


def _episode_list(text: str) -> tuple[str, ...]:
    """argparse type of --test-episodes: comma-separated ids or file names."""
    return tuple(t for t in text.split(",") if t)


def _preset_override(
    cls: type, name: str, metavar: str = "", flag: str = "", default: str = ""
) -> Any:
    """A TrainOptions field that overrides field `name` of the plan's `cls` (a stage or the
    model config): None keeps the preset's value; the bounds and help are `name`'s own,
    declared once there. `default` says what the presets choose where it is not the field's
    own default."""
    source = {f.name: f for f in dataclasses.fields(cls)}[name]
    meta = dict(source.metadata)
    meta["help"] = f"{meta.get('help', name)} (default: the preset's, {default or source.default})"
    if metavar:
        meta["metavar"] = metavar
    if flag:
        meta["flag"] = flag
    return field(None, **meta)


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
        peephole: Peephole connections in the LSTM-CIFG or vanilla LSTM, or not
            (`RCNNConfig.peephole`; None: the preset's, on in `paper`, off in `cpu` and
            `quick`; the GRU has none).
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

    data_dir: Path = field(flag="--data", metavar="DIR", help="episode directory")
    out: Path = field(
        parse=path_arg,
        metavar="MODEL",
        help="model path stem: writes MODEL.safetensors + MODEL.json, run in MODEL.run/",
    )
    case: str = field(
        "III",
        choices=("I", "II", "III", "armax"),
        help="I tool only, II video only, III video + tool, armax: the baseline "
        "(default %(default)s)",
    )
    loss: str = field(
        "A",
        choices=tuple(sorted(LOSSES)),
        help="LSTM loss: A = 0.75 RMSE + 0.25 GDL, B = RMSE (default %(default)s)",
    )
    backbone: str = field(
        "compact",
        choices=("compact", "vgg16"),
        help="CNN (default %(default)s; vgg16 is the paper's)",
    )
    preset: str = field(
        "cpu",
        choices=tuple(sorted(PRESETS)),
        help="hyper-parameters and budget (default %(default)s; see docs/training.md)",
    )
    seed: int = field(0, min=0, help="seed, >= 0 (default %(default)s)")
    camera: int = field(0, min=0, metavar="K", help="camera index (default 0)")
    init_weights: Path | None = field(
        None,
        metavar="PATH",
        help="CNN start: torchvision vgg16 .pth (ImageNet) or a model checkpoint",
    )
    reuse_cnn: Path | None = field(
        None,
        metavar="MODEL",
        help="skip stage 1: take the trained CNN of a case II/III model or a run's cnn checkpoint",
    )
    cell: str | None = field(
        None,
        choices=tuple(sorted(CELLS)),
        help="recurrent cell instead of the paper's LSTM-CIFG (cifg)",
    )
    peephole: bool | None = _preset_override(
        RCNNConfig, "peephole", default="on in paper, off in cpu and quick"
    )
    video_dropout: float | None = _preset_override(LSTMStageConfig, "video_dropout", "P")
    stored_state: bool | None = _preset_override(LSTMStageConfig, "stored_state")
    stored_state_share: float | None = _preset_override(LSTMStageConfig, "stored_state_share", "F")
    tool_position_jitter_m: float | None = _preset_override(
        LSTMStageConfig, "tool_position_jitter_m", "M", flag="--tool-position-jitter"
    )
    time_steps: int | None = _preset_override(RCNNConfig, "time_steps", "T")
    tool_readout: bool | None = _preset_override(RCNNConfig, "tool_readout")
    max_train_episodes: int | None = field(
        None,
        min=1,
        metavar="N",
        help="train on at most N of the training episodes: when the split holds more, N are "
        "drawn by a shuffle seeded by --seed, the tasks in turn (pull, push, pull, ...) so "
        "both stay in (default: all; --case armax always uses all)",
    )
    max_heldout_episodes: int | None = field(
        None, min=1, metavar="N", help="score at most N held-out episodes, drawn the same way"
    )
    resume: bool = field(False, help="continue the run in MODEL.run/")
    overwrite: bool = field(
        False,
        help="discard an earlier run's checkpoints in MODEL.run/ (caches are kept) and replace "
        "the model at MODEL (refused without it); armax over an RCNN also removes its "
        "MODEL.safetensors",
    )
    test_fraction: float = field(
        0.25,
        gt=0.0,
        lt=1.0,
        metavar="F",
        help="share of episodes held out, per task (default %(default)s)",
    )
    test_episodes: tuple[str, ...] | None = field(
        None,
        parse=_episode_list,
        metavar="ID,ID,...",
        help="hold out exactly these episodes (ids or file names)",
    )
    cnn_epochs: float | None = field(
        None, gt=0.0, metavar="E", group=BUDGET_GROUP, help="epochs of stage 1 (CNN)"
    )
    cnn_iterations: int | None = field(
        None, min=1, metavar="N", group=BUDGET_GROUP, help="optimizer steps of stage 1"
    )
    lstm_epochs: float | None = field(
        None, gt=0.0, metavar="E", group=BUDGET_GROUP, help="epochs of stage 2 (LSTM)"
    )
    lstm_iterations: int | None = field(
        None, min=1, metavar="N", group=BUDGET_GROUP, help="optimizer steps of stage 2"
    )
    cache_dir: Path | None = field(
        None,
        flag="--cache",
        metavar="DIR",
        help="frame and feature cache (default MODEL.run/cache)",
    )
    device: str = field(
        "cpu", parse=torch_device, help="torch device: cpu, cuda, cuda:N (default cpu)"
    )
    preprocessing: Mode = field(
        "offline",
        flag="--train-preprocessing",
        choices=MODES,
        help="space-time frames both stages learn from: offline (the paper, whole-sequence "
        "mean) or realtime (causal, as the running estimator sees them); default "
        "%(default)s, but the shipped models use realtime (as `make model` does) and "
        "`estimator evaluate` streams realtime frames by default, so an offline-trained "
        "model gets a mismatch note there",
    )
    progress: bool = field(True, help="no progress bars")
    threads: int | None = field(
        None,
        min=1,
        metavar="N",
        help="torch CPU threads (default: torch's; 1 is faster on busy shared cores)",
    )
    stop_after: int | None = field(None, min=1, help=argparse.SUPPRESS)  # tests: interrupt

    def __post_init__(self) -> None:
        check_fields(self)  # types and the bounds declared on the fields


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
    """Refuse what can be refused before any episode is read or anything is written (the
    fields' own bounds, a negative seed or fewer than one thread, are refused when `opts` is
    built): a device torch cannot run on, output paths that cannot be made, and (without
    `overwrite`) an earlier run or a model at `opts.out`.

    Raises:
        ValueError: Naming the option and what is wrong with it.
    """
    if opts.resume and opts.overwrite:
        raise ValueError("--resume and --overwrite exclude each other: go on, or start again")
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

"""Two-stage RCNN training (paper §4-5), resumable, seeded, data-parallel under torchrun.

`train(options)`:

1. Lists the episodes, splits them by episode (never by frame) into training and held-out
   sets, fits the `Normalizer` on the training episodes only.
2. Stage 1 (cases II, III): caches the space-time frames of every episode (offline as in the
   paper, or causal with ``preprocessing="realtime"``), then trains the CNN
   (`stage1_cnn.CNNStage`).
3. Extracts phi_video once per episode (`features.cached_features`).
4. Stage 2: trains the recurrent net on windows of T steps (`stage2_lstm.LSTMStage`).
5. Saves the RCNN (safetensors + JSON: architecture, normalization, preprocessing, camera,
   plan, history) at `options.out`.

Run directory ``<out>.run/``: ``plan.json`` (resolved plan, split, normalizer), per stage a
model checkpoint and an optimizer state (``cnn.*``, ``cnn_state.*``, ``lstm.*``,
``lstm_state.*``), ``history.json``, ``ranks/rank<r>.json`` and, unless `cache_dir` is given,
``cache/``.

Determinism and resuming. The data order of epoch e of a stage is drawn from
``(seed, stage, e)``, and before every optimizer step torch's generator (dropout) is reseeded
from ``(seed, stage, step, rank)``. A checkpoint therefore needs only the weights, the
optimizer state and the step counter: ``resume=True`` continues from the last checkpoint and
ends with the same weights as an uninterrupted run.

Data parallel. Under ``torchrun`` (WORLD_SIZE > 1) every process trains a
DistributedDataParallel replica (gloo on the CPU, nccl on CUDA) on its share of each epoch's
batches: batch sizes are per process, the effective batch is WORLD_SIZE times larger, and an
epoch takes 1/WORLD_SIZE of the steps. Rank 0 scores the held-out set and writes the files.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import json
import math
import os
import random
import shutil
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np
import numpy.typing as npt
import torch
import torch.distributed as dist
from torch import Tensor, nn
from tqdm import tqdm

from estimator.checkpoint import (
    load_model,
    load_training_state,
    read_model_header,
    save_model,
    save_training_state,
    signals_deferred,
)
from estimator.checks import check_out_dir, out_dir_problem
from estimator.data.episode_file import (
    Episode,
    common_frame_size,
    episode_info,
    list_episodes,
    read_episode,
)
from estimator.data.sequence_dataset import SequenceDataset, window_starts
from estimator.data.splits import split_by_episode
from estimator.data.stored_scenario import tissue_texture
from estimator.estimators.armax import ArmaxModel, ArmaxOrders
from estimator.estimators.rcnn import SignalScaling
from estimator.exceptions import ModelFileError
from estimator.model_info import CASE_ESTIMATORS, CheckpointFiles, checkpoint_files, run_dir_of
from estimator.models.rcnn import RCNN, tool_inputs
from estimator.models.vgg16 import VGG16Regressor, load_torchvision_weights
from estimator.normalization import Normalizer
from estimator.preprocessing import PAPER_K, PreprocessConfig
from estimator.signal_metrics import summary
from estimator.torch_device import check_device
from estimator.training.cnn_reuse import CNNSource, check_reusable, read_cnn_source
from estimator.training.features import MODES, Mode, cached_features, cached_frames, state_digest
from estimator.training.presets import (
    CNNStageConfig,
    LSTMStageConfig,
    TrainingPlan,
    resolve_plan,
    total_iterations,
)
from estimator.training.stage1_cnn import CNNStage, FrameEpisode
from estimator.training.stage2_lstm import FeatureEpisode, LSTMStage, phi_position_per_m

#: The paper's space-time spacing is 15 frames at this rate; other rates keep its 0.3 s.
PAPER_FPS = 50.0
_STAGE_INDEX = {"cnn": 1, "lstm": 2}
_DIST_TIMEOUT = timedelta(hours=4)  # caching a paper-size dataset keeps ranks waiting


# --------------------------------------------------------------------------- distributed


@dataclass(frozen=True)
class DistContext:
    """This process's place in a (possibly single-process) training run.

    Attributes:
        rank: Global rank (0 alone).
        world_size: Number of processes.
        local_rank: Rank on this host (picks the CUDA device).
        device: Where this process trains.
    """

    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        """Whether this process logs and writes files (rank 0)."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        """Whether a process group is in use."""
        return self.world_size > 1

    def barrier(self) -> None:
        """Wait for every process (no-op alone)."""
        if self.distributed:
            dist.barrier()


def init_distributed(device: str = "cpu") -> DistContext:
    """Join the torchrun process group when WORLD_SIZE > 1 (gloo on CPU, nccl on CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    dev = torch.device(device)
    if dev.type == "cuda" and dev.index is None:
        dev = torch.device("cuda", local_rank)
    if world > 1:
        local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // local_world))
        if not dist.is_initialized():
            backend = "nccl" if dev.type == "cuda" else "gloo"
            dist.init_process_group(backend, timeout=_DIST_TIMEOUT)
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
    return DistContext(rank, world, local_rank, dev)


def shutdown_distributed(ctx: DistContext) -> None:
    """Leave the process group, if any."""
    if ctx.distributed and dist.is_initialized():
        dist.destroy_process_group()


# --------------------------------------------------------------------------- stage loop


class Stage(Protocol):
    """What `run_stage` needs of a stage (see `CNNStage`, `LSTMStage`)."""

    name: str
    unit: str  # what a window item counts, for the throughput log ("frames", "windows")
    windows: SequenceDataset  # training windows, stride 1
    window_stride: int  # steps between window starts visited in one epoch
    windows_per_batch: int
    items_per_window: int

    def collate(self, indices: Iterable[int]) -> Any: ...

    def begin_epoch(self, epoch: int, seed: int) -> None: ...  # before the epoch's refresh

    def refresh(self, model: nn.Module) -> None: ...  # at every epoch start (stored states)

    def loss(self, model: nn.Module, batch: Any) -> Tensor: ...

    def evaluate(self, model: nn.Module) -> dict[str, Any]: ...


class TrainingInterrupted(Exception):
    """The step budget of this invocation (`TrainOptions.stop_after`) ran out."""


class StepBudget:
    """Counts optimizer steps of one invocation; None means unlimited."""

    def __init__(self, steps: int | None) -> None:
        self.left = steps

    @property
    def exhausted(self) -> bool:
        """Whether no step is left."""
        return self.left is not None and self.left <= 0

    def spend(self) -> bool:
        """Count one step; True when the budget is used up."""
        if self.left is not None:
            self.left -= 1
        return self.exhausted


def windows_per_episode(ds: SequenceDataset) -> list[int]:
    """Stride-1 window count of each episode of `ds`."""
    return [len(window_starts(s.n_samples, ds.window)) for s in ds.sources]


def iterations_per_epoch(stage: Stage, world_size: int = 1) -> int:
    """Optimizer steps per epoch and process (drops the remainder windows).

    Raises:
        ValueError: The training set holds fewer windows than one step needs.
    """
    return _steps_per_epoch(
        stage.name,
        windows_per_episode(stage.windows),
        stage.windows.window,
        stage.window_stride,
        stage.windows_per_batch,
        world_size,
    )


def _steps_per_epoch(
    name: str, windows: Sequence[int], window: int, stride: int, batch: int, world_size: int
) -> int:
    """Optimizer steps per epoch from each episode's stride-1 window count (see
    `iterations_per_epoch`)."""
    n = sum(w // stride for w in windows)
    steps = n // batch // world_size
    if steps < 1:
        raise ValueError(
            f"{name}: {n} training windows of {window} steps (stride {stride}) cannot fill "
            f"one batch of {batch} on {world_size} process(es); use more or longer episodes "
            "or a smaller batch"
        )
    return steps


def check_lstm_fits(
    lengths: Sequence[int], time_steps: int, config: LSTMStageConfig, world_size: int = 1
) -> None:
    """Refuse, before any training, a stage 2 whose training episodes (of `lengths` steps)
    cannot fill one batch of windows (what `iterations_per_epoch` would find after stage 1).

    Raises:
        ValueError: Too few windows, naming the counts.
    """
    windows = [len(window_starts(n, time_steps)) for n in lengths]
    _steps_per_epoch(
        "lstm", windows, time_steps, config.window_stride, config.batch_windows, world_size
    )


def epoch_batches(
    stage: Stage, epoch: int, seed: int, rank: int = 0, world_size: int = 1
) -> list[npt.NDArray[np.int64]]:
    """This process's batches of window indices for `epoch`: the same for a seed, any run.

    Each episode gets a random phase in [0, stride); its windows start at phase + j * stride.
    Windows are shuffled across episodes and cut to a count that does not depend on the phases,
    then dealt out batch by batch to the processes.
    """
    rng = np.random.default_rng([seed, _STAGE_INDEX.get(stage.name, 0), epoch])
    stride = stage.window_stride
    counts = windows_per_episode(stage.windows)
    picks: list[npt.NDArray[np.int64]] = []
    base = 0
    for n in counts:
        if n:
            picks.append(base + np.arange(int(rng.integers(stride)), n, stride, dtype=np.int64))
        base += n
    order = rng.permutation(np.concatenate(picks)) if picks else np.empty(0, np.int64)
    ipe = iterations_per_epoch(stage, world_size)
    per = stage.windows_per_batch
    order = order[: ipe * world_size * per].reshape(ipe * world_size, per)
    return list(order[rank::world_size])


def _step_seed(seed: int, stage: str, step: int, rank: int) -> int:
    ss = np.random.SeedSequence([seed, _STAGE_INDEX.get(stage, 0), step, rank])
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


class StageFiles(NamedTuple):
    """The checkpoint pair and optimizer-state pair of one stage, and the weights its stored
    states were last computed from (`LSTMStageConfig.stored_state` only)."""

    model: CheckpointFiles
    state: CheckpointFiles
    refresh: CheckpointFiles

    @classmethod
    def in_dir(cls, run_dir: Path, name: str) -> StageFiles:
        """``<run_dir>/<name>.*``, ``<run_dir>/<name>_state.*``, ``<run_dir>/<name>_refresh.*``."""
        return cls(
            checkpoint_files(run_dir / name),
            checkpoint_files(run_dir / f"{name}_state"),
            checkpoint_files(run_dir / f"{name}_refresh"),
        )

    def exist(self) -> bool:
        """Whether a complete checkpoint is there."""
        return all(f.is_file() for f in (*self.model, *self.state))

    def remove(self) -> None:
        """Delete every pair."""
        for f in (*self.model, *self.state, *self.refresh):
            f.unlink(missing_ok=True)


class StageResult(NamedTuple):
    """What a finished stage leaves.

    Attributes:
        history: One record per epoch (train loss, held-out metrics, throughput).
        iterations: Optimizer steps taken in total.
    """

    history: list[dict[str, Any]]
    iterations: int


def _epoch_record(
    stage: Stage,
    epoch: int,
    step: int,
    loss: float,
    train_s: float,
    items: int,
    held: dict[str, Any],
) -> dict[str, Any]:
    return {
        "epoch": epoch,
        "iteration": step,
        "train_loss": loss,
        "train_s": round(train_s, 3),
        "throughput_per_s": round(items / train_s, 1) if train_s > 0 else None,
        "throughput_unit": stage.unit,
        "heldout": held,
    }


def run_stage(
    stage: Stage,
    module: nn.Module,
    config: CNNStageConfig | LSTMStageConfig,
    files: StageFiles,
    ctx: DistContext,
    seed: int,
    budget: StepBudget,
    progress: bool = True,
) -> StageResult:
    """Train `module` for the stage's budget, checkpointing, resuming from `files` if present.

    Raises:
        TrainingInterrupted: `budget` ran out (a checkpoint was written first).
        ModelFileError: The checkpoint in `files` does not fit this stage or is inconsistent.
    """
    ipe = iterations_per_epoch(stage, ctx.world_size)
    total = total_iterations(config, ipe)
    module.to(ctx.device)
    optimizer = torch.optim.RMSprop(
        module.parameters(),
        lr=config.learning_rate,
        alpha=config.rmsprop_decay,
        eps=config.rmsprop_eps,
    )
    step, loss_sum, loss_n, train_s = 0, 0.0, 0, 0.0
    history: list[dict[str, Any]] = []
    if files.exist():
        step, loss_sum, loss_n, train_s, history, finished = _load_stage(
            files, module, optimizer, total, ipe
        )
        if ctx.is_main:
            tqdm.write(
                f"{stage.name}: finished in the run resumed (step {step} of {total})"
                if finished
                else f"{stage.name}: resuming at step {step} of {total} (epoch {step // ipe})"
            )
        if finished:
            return StageResult(history, step)
    if budget.exhausted:  # the previous stage used it up and saved its checkpoint
        raise TrainingInterrupted(f"{stage.name}: not started, the step budget is used up")
    stored_state = bool(getattr(config, "stored_state", False))
    refreshed_from: nn.Module | None = None
    epoch = step // ipe
    net: nn.Module = module
    if ctx.distributed:
        ids = [ctx.device.index] if ctx.device.type == "cuda" else None
        net = nn.parallel.DistributedDataParallel(module, device_ids=ids)

    def checkpoint(finished: bool = False) -> None:
        if ctx.is_main:
            counters = {
                "iteration": step,
                "total_iterations": total,
                "iterations_per_epoch": ipe,
                "loss_sum": loss_sum,
                "loss_count": loss_n,
                "train_s": train_s,
                "finished": int(finished),
            }
            meta = {"stage": stage.name, "iteration": step}
            with signals_deferred():  # Ctrl-C lands after the whole checkpoint, not inside it
                if refreshed_from is not None:  # before the pair that marks the checkpoint whole
                    save_model(files.refresh.config, refreshed_from, extra_meta={"epoch": epoch})
                save_model(files.model.config, module, extra_meta=meta)
                save_training_state(files.state.config, optimizer, counters, {"history": history})
        ctx.barrier()

    def refresh(epoch: int, first: int) -> nn.Module | None:
        """The stage's per-epoch refresh (stored states) from the weights the epoch started
        with: the module's at the epoch's first step, else (resumed inside an epoch) the
        copy saved with the checkpoint."""
        if not stored_state:
            return None
        if first == 0:
            source = copy.deepcopy(module)
        else:
            saved = read_model_header(files.refresh.config).get("meta", {}).get("epoch")
            if saved != epoch:
                raise ModelFileError(
                    f"{files.refresh.config}: stored-state weights of epoch {saved}, the "
                    f"checkpoint is in epoch {epoch}; delete {files.model.config.name} to "
                    "restart the stage"
                )
            source = load_model(files.refresh.tensors).model.to(ctx.device)
        stage.refresh(source)
        return source

    bar = tqdm(
        total=total,
        initial=step,
        desc=stage.name,
        unit="it",
        disable=not (progress and ctx.is_main),
    )
    items_per_step = stage.windows_per_batch * stage.items_per_window * ctx.world_size
    module.train()
    try:
        while step < total:
            epoch, first = divmod(step, ipe)
            batches = epoch_batches(stage, epoch, seed, ctx.rank, ctx.world_size)
            stage.begin_epoch(epoch, seed)
            refreshed_from = refresh(epoch, first)
            t0 = time.perf_counter()
            for b in range(first, ipe):
                torch.manual_seed(_step_seed(seed, stage.name, step, ctx.rank))
                for group in optimizer.param_groups:  # a pure function of step: resumable
                    group["lr"] = config.learning_rate_at(step, total)
                loss = stage.loss(net, stage.collate(batches[b]))
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if config.grad_clip_norm is not None:
                    nn.utils.clip_grad_norm_(module.parameters(), config.grad_clip_norm)
                optimizer.step()
                step += 1
                loss_sum += float(loss.detach())
                loss_n += 1
                bar.update(1)
                bar.set_postfix(loss=f"{loss_sum / loss_n:.4f}", epoch=epoch)
                if step >= total or b == ipe - 1:
                    break
                if budget.spend():
                    train_s += time.perf_counter() - t0
                    checkpoint()
                    raise TrainingInterrupted(f"{stage.name}: stopped after step {step}")
                if step % config.checkpoint_every == 0:
                    train_s += time.perf_counter() - t0
                    t0 = time.perf_counter()
                    checkpoint()
            train_s += time.perf_counter() - t0
            # End of an epoch (or of the budget): score the held-out set, log, checkpoint.
            mean_loss = _mean_across(loss_sum, loss_n, ctx)
            held = stage.evaluate(module) if ctx.is_main else {}
            items = (step - epoch * ipe) * items_per_step
            record = _epoch_record(stage, epoch, step, mean_loss, train_s, items, held)
            if ctx.is_main:
                history.append(record)
                bar.write(_epoch_line(stage.name, record))
            loss_sum, loss_n, train_s = 0.0, 0, 0.0
            done = step >= total
            exhausted = budget.spend()
            checkpoint(finished=done)
            if exhausted and not done:
                raise TrainingInterrupted(f"{stage.name}: stopped after step {step}")
    finally:
        bar.close()
    if ctx.distributed:  # every rank returns rank 0's history
        box: list[Any] = [history]
        dist.broadcast_object_list(box, src=0)
        history = box[0]
    return StageResult(history, step)


def _mean_across(total: float, count: int, ctx: DistContext) -> float:
    if ctx.distributed:
        t = torch.tensor([total, float(count)], dtype=torch.float64, device=ctx.device)
        dist.all_reduce(t)
        total, count = float(t[0]), int(t[1])
    return total / count if count else math.nan


def _epoch_line(name: str, r: dict[str, Any]) -> str:
    held = r.get("heldout") or {}
    rmse, pcc = held.get("rmse_normalized_mean"), held.get("pcc_mean")
    parts = [f"{name} epoch {r['epoch']} (step {r['iteration']}): train loss {r['train_loss']:.4f}"]
    if rmse is not None:
        parts.append(f"held-out RMSE {rmse:.3f} (+/-5 scale)")
    if pcc is not None:
        parts.append(f"PCC {pcc:.3f}")
    if r.get("throughput_per_s"):
        parts.append(f"{r['throughput_per_s']:.0f} {r['throughput_unit']}/s")
    return ", ".join(parts)


def _load_stage(
    files: StageFiles, module: nn.Module, optimizer: torch.optim.Optimizer, total: int, ipe: int
) -> tuple[int, float, int, float, list[dict[str, Any]], bool]:
    loaded = load_model(files.model.tensors)
    if type(loaded.model) is not type(module):
        raise ModelFileError(f"{files.model.config}: holds a {type(loaded.model).__name__}")
    try:
        module.load_state_dict(loaded.model.state_dict())
    except RuntimeError as exc:
        raise ModelFileError(f"{files.model.tensors}: does not fit this stage ({exc})") from exc
    state = load_training_state(files.state.tensors, optimizer)
    c = state.counters
    saved_step = read_model_header(files.model.config).get("meta", {}).get("iteration")
    if saved_step != c.get("iteration"):
        raise ModelFileError(
            f"{files.state.config}: step {c.get('iteration')} but {files.model.config.name} "
            f"is at step {saved_step} (interrupted while saving?); delete both to restart the stage"
        )
    if c.get("total_iterations") != total or c.get("iterations_per_epoch") != ipe:
        raise ModelFileError(
            f"{files.state.config}: saved for {c.get('total_iterations')} steps of "
            f"{c.get('iterations_per_epoch')} per epoch, this run has {total} of {ipe}"
        )
    return (
        int(c["iteration"]),
        float(c["loss_sum"]),
        int(c["loss_count"]),
        float(c["train_s"]),
        list(state.meta.get("history", [])),
        bool(c.get("finished", 0)),
    )


# --------------------------------------------------------------------------- orchestration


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


def _run_has_checkpoint(run_dir: Path) -> bool:
    """Whether `run_dir` holds a whole checkpoint of a stage."""
    return any(StageFiles.in_dir(run_dir, n).exist() for n in _STAGE_INDEX)


def _run_started(run_dir: Path) -> bool:
    """Whether `run_dir` holds a plan or a stage checkpoint of an earlier run."""
    return (run_dir / "plan.json").is_file() or _run_has_checkpoint(run_dir)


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
    if not armax and _run_started(run_dir):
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


@contextlib.contextmanager
def _discarded_if_failed_early(run_dir: Path, created: bool) -> Iterator[None]:
    """Remove `run_dir` (plan, caches) when the code inside fails before the run's first
    checkpoint, if this invocation `created` it: so a run that failed at once (damaged
    frames, say) does not block its corrected rerun as "an earlier run". An interruption
    (Ctrl-C) is not a failure: its run stays, for --resume to use its caches."""
    try:
        yield
    except Exception:
        if created and run_dir.is_dir() and not _run_has_checkpoint(run_dir):
            shutil.rmtree(run_dir, ignore_errors=True)
        raise


def _limit(paths: Sequence[Path], n: int | None, seed: int) -> list[Path]:
    """At most `n` episodes, alternating tasks, chosen by a seeded shuffle."""
    paths = list(paths)
    if n is None or len(paths) <= n:
        return paths
    by_task: dict[str, list[Path]] = {}
    for p in paths:
        by_task.setdefault(read_episode(p).meta.task, []).append(p)
    rng = random.Random(seed)
    for group in by_task.values():
        rng.shuffle(group)
    picked: list[Path] = []
    while len(picked) < n:
        for task in sorted(by_task):
            if by_task[task] and len(picked) < n:
                picked.append(by_task[task].pop())
    return sorted(picked)


def _space_time_k(fps: float) -> int:
    return max(1, round(PAPER_K * fps / PAPER_FPS))


def _init_backbone(backbone: nn.Module, path: Path) -> str:
    if path.suffix == ".pth":
        if not isinstance(backbone, VGG16Regressor):
            raise ModelFileError(f"{path}: torchvision .pth weights fit only the vgg16 backbone")
        report = load_torchvision_weights(backbone, path)
        return f"torchvision {path.name} ({len(report.loaded)} tensors; FC8 re-initialized)"
    source = load_model(path).model
    if isinstance(source, RCNN):
        if source.backbone is None:
            raise ModelFileError(f"{path}: a case I model has no CNN to initialize from")
        source = source.backbone
    if type(source) is not type(backbone):
        raise ModelFileError(
            f"{path}: holds a {type(source).__name__}, this run trains a {type(backbone).__name__}"
        )
    try:
        backbone.load_state_dict(source.state_dict())
    except RuntimeError as exc:
        raise ModelFileError(f"{path}: CNN weights do not fit ({exc})") from exc
    return f"checkpoint {path}"


def _cnn_source(opts: TrainOptions, plan: TrainingPlan) -> CNNSource | None:
    if opts.reuse_cnn is None:
        return None
    if plan.cnn is None:
        raise ValueError(f"reuse_cnn: case {plan.case} has no CNN")
    if opts.init_weights is not None:
        raise ValueError("give init_weights or reuse_cnn, not both")
    return read_cnn_source(opts.reuse_cnn)


def _diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out: list[str] = []
        for k in sorted(set(a) | set(b)):
            out += _diff_keys(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]


def _prepare_run_dir(run_dir: Path, record: dict[str, Any], opts: TrainOptions) -> None:
    plan_file = run_dir / "plan.json"
    stages = [StageFiles.in_dir(run_dir, n) for n in _STAGE_INDEX]
    started = _run_started(run_dir)
    if opts.resume:
        if not plan_file.is_file():
            raise ValueError(f"{run_dir}: nothing to resume (no plan.json); drop --resume")
        saved = json.loads(plan_file.read_text())
        diff = _diff_keys(saved, record)
        if diff:
            top = sorted({k.split(".")[0] for k in diff})
            raise ValueError(
                f"{plan_file}: this run differs from the one to resume in {', '.join(top)} "
                f"({', '.join(diff[:6])}{', ...' if len(diff) > 6 else ''}); resume with the "
                "same options, or start afresh with --overwrite"
            )
        return
    if started and not opts.overwrite:
        raise ValueError(
            f"{run_dir}: holds an earlier run; pass --resume to continue it or --overwrite"
        )
    for s in stages:
        s.remove()
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "plan.json").write_text(json.dumps(record, indent=2) + "\n")


def _each_rank(
    ctx: DistContext, paths: Sequence[Path], work: Callable[[Path], object], desc: str, show: bool
) -> None:
    """Run `work` on every path, split over the ranks, then wait for all of them."""
    mine = [p for i, p in enumerate(paths) if i % ctx.world_size == ctx.rank]
    for p in tqdm(mine, desc=desc, unit="episode", disable=not (show and ctx.is_main)):
        work(p)
    ctx.barrier()


class PreparedData(NamedTuple):
    """The split episodes and the normalization fitted on the training ones.

    Attributes:
        train: Training episode files.
        heldout: Held-out episode files.
        episodes: Their time series, by file.
        fps: The common camera rate [Hz].
        normalizer: Fitted on `train` only.
        scaling: The same maps as offsets and scales.
        frame_size: (width, height) [px] of the camera's frames in every episode; None when
            the model reads no video (not checked then).
    """

    train: list[Path]
    heldout: list[Path]
    episodes: dict[Path, Episode]
    fps: float
    normalizer: Normalizer
    scaling: SignalScaling
    frame_size: tuple[int, int] | None = None

    def describe(self, opts: TrainOptions) -> dict[str, Any]:
        """JSON-able record of the data a run used."""
        return {
            "dir": str(Path(opts.data_dir).resolve()),
            "train": [self.episodes[p].meta.episode_id for p in self.train],
            "heldout": [self.episodes[p].meta.episode_id for p in self.heldout],
            "fps": self.fps,
            "camera": opts.camera,
            # what the frames showed (docs/dataset.md, "The tissue's look")
            "tissue_textures": sorted(
                {
                    t
                    for p in self.train
                    if (t := tissue_texture(self.episodes[p].meta.scenario_toml)) is not None
                }
            ),
        }


def prepare_data(
    opts: TrainOptions,
    max_train: int | None = None,
    max_heldout: int | None = None,
    video: bool = True,
) -> PreparedData:
    """Split the episodes of `opts.data_dir` by episode and fit the normalizer on training data.

    Args:
        opts: The run's options (data_dir, camera, split).
        max_train: At most this many training episodes.
        max_heldout: At most this many held-out episodes.
        video: The model reads frames: every episode's camera must have one frame size.

    Raises:
        ValueError: Fewer than 2 episodes, an empty side of the split, mixed frame rates or a
            camera the episodes lack.
        DatasetError: With `video`, frames of two sizes (read from the files' metadata).
    """
    paths = list_episodes(opts.data_dir)
    if len(paths) < 2:
        raise ValueError(
            f"{opts.data_dir}: needs at least 2 episodes (one held out), has {len(paths)}"
        )
    # Every episode of the folder, not only those the split and limits pick: a mixed folder
    # is refused whatever the seed.
    size = common_frame_size([episode_info(p) for p in paths], opts.camera) if video else None
    split = split_by_episode(paths, opts.test_fraction, test=opts.test_episodes, seed=opts.seed)
    if not split.train or not split.test:
        raise ValueError(f"{opts.data_dir}: the split left no training or no held-out episode")
    train_paths = _limit(split.train, max_train, opts.seed)
    held_paths = _limit(split.test, max_heldout, opts.seed)
    episodes: dict[Path, Episode] = {p: read_episode(p) for p in (*train_paths, *held_paths)}
    fps = {e.meta.fps for e in episodes.values()}
    if len(fps) != 1:
        raise ValueError(f"{opts.data_dir}: episodes have different frame rates {sorted(fps)}")
    for e in episodes.values():
        if not 0 <= opts.camera < len(e.meta.camera_names):
            raise ValueError(f"{e.path}: no camera {opts.camera} (cameras {e.meta.camera_names})")
    train_eps = [episodes[p] for p in train_paths]
    normalizer = Normalizer.fit([e.x_tool for e in train_eps], [e.wrench for e in train_eps])
    scaling = SignalScaling.from_normalizer(normalizer)
    return PreparedData(train_paths, held_paths, episodes, fps.pop(), normalizer, scaling, size)


def train(opts: TrainOptions) -> TrainResult:
    """Run both stages (or resume them) and save the RCNN; see the module docstring.

    Raises:
        ValueError: Bad options (`check_train_options`, before anything is read or written),
            too little data, or a resume that does not match the run.
        DatasetError: A corrupt episode file or damaged frames.
        ModelFileError: Unusable initial weights or checkpoints.
    """
    check_train_options(opts)
    ctx = init_distributed(opts.device)
    if opts.threads is not None:
        torch.set_num_threads(opts.threads)
    try:
        return _train(opts, ctx)
    finally:
        shutdown_distributed(ctx)


def _train(opts: TrainOptions, ctx: DistContext) -> TrainResult:
    if opts.preprocessing not in MODES:
        raise ValueError(f"preprocessing must be one of {MODES}, got {opts.preprocessing!r}")
    plan = resolve_plan(opts.preset, opts.case, opts.loss, opts.backbone).with_budget(
        opts.cnn_epochs, opts.cnn_iterations, opts.lstm_epochs, opts.lstm_iterations
    )
    if opts.cell is not None:
        plan = plan.with_cell(opts.cell)
    if opts.video_dropout is not None:
        plan = plan.with_video_dropout(opts.video_dropout)
    if opts.tool_position_jitter_m is not None:
        plan = plan.with_tool_position_jitter(opts.tool_position_jitter_m)
    if opts.time_steps is not None:
        plan = plan.with_time_steps(opts.time_steps)
    if opts.tool_readout is not None:
        plan = plan.with_tool_readout(opts.tool_readout)
    if opts.stored_state is not None or opts.stored_state_share is not None:
        plan = plan.with_stored_state(
            plan.lstm.stored_state if opts.stored_state is None else opts.stored_state,
            opts.stored_state_share,
        )
        if opts.stored_state_share is not None and not plan.lstm.stored_state:
            raise ValueError("--stored-state-share needs --stored-state (the preset has it off)")
    plan = plan.with_episode_limits(opts.max_train_episodes, opts.max_heldout_episodes)
    source = _cnn_source(opts, plan)
    if source is not None and source.plan.get("cnn"):
        # The plan records how the CNN this model carries was trained.
        plan = dataclasses.replace(plan, cnn=CNNStageConfig(**source.plan["cnn"]))
    prep = prepare_data(
        opts, plan.max_train_episodes, plan.max_heldout_episodes, plan.model.uses_video
    )
    preprocess = PreprocessConfig(k=_space_time_k(prep.fps), out_size=plan.model.input_size_px)
    # stage 2's windows are known from the episode lengths: refuse too few before stage 1
    check_lstm_fits(
        [len(prep.episodes[p].x_tool) for p in prep.train],
        plan.model.time_steps,
        plan.lstm,
        ctx.world_size,
    )
    if source is not None:
        check_reusable(
            source, plan.model, preprocess, opts.preprocessing, prep.describe(opts), prep.frame_size
        )
        if source.frame_size is None and prep.frame_size is not None and ctx.is_main:
            print(
                f"estimator train: note: {source.path} does not record the frame size its CNN "
                f"learnt from (a run checkpoint, or a model from before it was recorded): not "
                f"checked against this data's {prep.frame_size[0]}x{prep.frame_size[1]}, and "
                "the new model records none",
                file=sys.stderr,
            )

    run_dir = run_dir_of(opts.out)
    plan_record = plan.to_dict()
    if not plan.lstm.stored_state:  # absent when off, so runs from before the option resume
        plan_record["lstm"].pop("stored_state", None)
        plan_record["lstm"].pop("stored_state_share", None)
    if not plan.lstm.tool_position_jitter_m:  # the same: absent when off
        plan_record["lstm"].pop("tool_position_jitter_m", None)
    if not plan.model.tool_readout:  # the same: absent when off
        plan_record["model"].pop("tool_readout", None)
    record = {
        "plan": plan_record,
        "seed": opts.seed,
        "data": prep.describe(opts),
        "preprocessing": preprocess.to_dict(),
        "normalizer": prep.normalizer.to_dict(),
        "training_preprocessing": opts.preprocessing,
        "init_weights": str(opts.init_weights) if opts.init_weights else None,
        "world_size": ctx.world_size,
    }
    if source is not None:  # absent otherwise, so runs from before the option still resume
        record["reuse_cnn"] = str(source.path)
    created = ctx.is_main and not run_dir.exists()
    if ctx.is_main:
        _prepare_run_dir(run_dir, record, opts)
    ctx.barrier()
    if opts.resume and ctx.is_main and not _run_has_checkpoint(run_dir):
        tqdm.write(f"{run_dir}: no checkpoint yet; the run starts at step 0 (caches kept)")
    with _discarded_if_failed_early(run_dir, created):
        return _train_stages(opts, ctx, plan, prep, preprocess, source, record)


def _train_stages(
    opts: TrainOptions,
    ctx: DistContext,
    plan: TrainingPlan,
    prep: PreparedData,
    preprocess: PreprocessConfig,
    source: CNNSource | None,
    record: dict[str, Any],
) -> TrainResult:
    """Stages 1 and 2 in the prepared run directory, then the model file."""
    train_paths, held_paths, episodes = prep.train, prep.heldout, prep.episodes
    normalizer, scaling = prep.normalizer, prep.scaling
    out_files = checkpoint_files(opts.out)
    run_dir = run_dir_of(opts.out)
    cache_dir = Path(opts.cache_dir) if opts.cache_dir else run_dir / "cache"
    data = record["data"]
    torch.manual_seed(opts.seed)  # the same initial weights on every rank
    rcnn = RCNN(plan.model)
    budget = StepBudget(opts.stop_after)
    history: dict[str, list[dict[str, Any]]] = {}
    init_note = "random"
    wrench = {p: scaling.normalize_wrench(e.wrench).astype(np.float32) for p, e in episodes.items()}
    video: dict[Path, npt.NDArray[Any]] = {}
    try:
        if plan.cnn is not None:
            assert rcnn.backbone is not None
            if opts.init_weights is not None:
                init_note = _init_backbone(rcnn.backbone, Path(opts.init_weights))
            if source is not None:
                init_note = f"stage 1 reused from {_init_backbone(rcnn.backbone, source.path)}"

            def frames(p: Path) -> npt.NDArray[Any]:
                return cached_frames(cache_dir, p, preprocess, opts.camera, opts.preprocessing)

            _each_rank(ctx, list(episodes), frames, "space-time frames", opts.progress)
            if source is None:
                stage1 = CNNStage(
                    [FrameEpisode(frames(p), wrench[p]) for p in train_paths],
                    [FrameEpisode(frames(p), wrench[p]) for p in held_paths],
                    plan.cnn,
                    ctx.device,
                )
                files = StageFiles.in_dir(run_dir, "cnn")
                result = run_stage(
                    stage1, rcnn.backbone, plan.cnn, files, ctx, opts.seed, budget, opts.progress
                )
                history["cnn"] = result.history
            else:
                history["cnn"] = source.history
            weights = state_digest(rcnn.backbone)

            def features(p: Path) -> npt.NDArray[Any]:
                assert rcnn.backbone is not None
                return cached_features(
                    cache_dir,
                    p,
                    rcnn.backbone,
                    preprocess,
                    opts.camera,
                    opts.preprocessing,
                    ctx.device,
                    weights,
                )

            _each_rank(ctx, list(episodes), features, "features", opts.progress)
            video = {p: features(p) for p in episodes}

        def feature_episode(p: Path) -> FeatureEpisode:
            tool = tool_inputs(scaling.normalize_tool(episodes[p].x_tool), plan.model)
            return FeatureEpisode(
                video.get(p) if plan.model.uses_video else None,
                tool if plan.model.uses_tool else None,
                wrench[p],
            )

        stage2 = LSTMStage(
            [feature_episode(p) for p in train_paths],
            [feature_episode(p) for p in held_paths],
            plan.lstm,
            plan.model.time_steps,
            ctx.device,
            phi_position_per_m(normalizer, plan.model),
        )
        files = StageFiles.in_dir(run_dir, "lstm")
        result = run_stage(
            stage2, rcnn.recurrent, plan.lstm, files, ctx, opts.seed, budget, opts.progress
        )
        history["lstm"] = result.history
    except TrainingInterrupted:
        return TrainResult(out_files, run_dir, plan, history, completed=False)

    # The trained net with the signal scales in its config (no second build: VGG16 is 134 M).
    final = rcnn.cpu()
    final.config = dataclasses.replace(plan.model, normalization=scaling.to_mapping())
    meta = {
        "estimator": CASE_ESTIMATORS[plan.case],
        "preprocessing": preprocess.to_dict(),
        "camera": opts.camera,
        # (width, height) [px] of the frames it learned from; not in plan.json (`data`), so
        # runs started before it was recorded still resume
        "frame_size": list(frame_size) if (frame_size := _learnt_size(prep, source)) else None,
        "normalizer": normalizer.to_dict(),
        "data": data,
        "training": {
            "preset": plan.preset,
            "case": plan.case,
            "loss": plan.loss,
            "fidelity": plan.fidelity,
            "label": plan.label,
            "seed": opts.seed,
            "world_size": ctx.world_size,
            "init_weights": init_note if plan.cnn is not None else None,
            "cnn_reused_from": str(source.path) if source is not None else None,
            "preprocessing": opts.preprocessing if plan.cnn else None,
            "plan": plan.to_dict(),
            "history": history,
        },
    }
    if ctx.is_main:
        save_model(out_files.config, final, extra_meta=meta)
        (run_dir / "history.json").write_text(json.dumps(history, indent=2) + "\n")
    _write_rank_file(run_dir, ctx, final, history)
    ctx.barrier()
    return TrainResult(out_files, run_dir, plan, history, completed=True)


def _write_rank_file(
    run_dir: Path, ctx: DistContext, model: nn.Module, history: dict[str, list[dict[str, Any]]]
) -> None:
    """``ranks/rank<r>.json``: proof that each process ran, and a checksum of its parameters.

    Parameters only: batch-norm running statistics are each replica's own after the last
    forward pass (DDP broadcasts rank 0's before every pass; the saved model has rank 0's).
    """
    total = sum(float(t.detach().sum(dtype=torch.float64)) for t in model.parameters())
    steps = {k: (v[-1]["iteration"] if v else 0) for k, v in history.items()}
    path = run_dir / "ranks" / f"rank{ctx.rank}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    info = {
        "rank": ctx.rank,
        "world_size": ctx.world_size,
        "pid": os.getpid(),
        "steps": steps,
        "parameters_sum": total,
    }
    path.write_text(json.dumps(info) + "\n")


def _learnt_size(prep: PreparedData, source: CNNSource | None) -> tuple[int, int] | None:
    """The frame size [px] the model's CNN learnt from: this data's, or with a reused CNN
    the size it records (None when it does not; `check_reusable` refused a different one)."""
    return prep.frame_size if source is None else source.frame_size


def train_armax(opts: TrainOptions, orders: ArmaxOrders | None = None) -> Path:
    """Fit the ARMAX baseline (§4.4) on the training episodes; write ``<out>.json``.

    The split and normalizer are made as for the RCNN (same seed, same held-out episodes), and
    the model's held-out metrics (simulation mode, normalized scale) go into its meta.

    With `opts.overwrite` it replaces a model at `opts.out`; an RCNN's ``<out>.safetensors``
    there goes, so that no tensors are left beside a JSON they do not belong to.

    Returns:
        The JSON file written.

    Raises:
        ValueError: Bad options (`check_train_options`), a model at `opts.out` without
            `opts.overwrite`, or too little data.
        DatasetError: A corrupt episode file.
    """
    check_train_options(dataclasses.replace(opts, case="armax"))
    prep = prepare_data(opts, video=False)
    o = orders or ArmaxOrders()
    s = prep.scaling

    def signals(p: Path) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        e = prep.episodes[p]
        return s.normalize_tool(e.x_tool), s.normalize_wrench(e.wrench)

    train_sig = [signals(p) for p in prep.train]
    model = ArmaxModel.fit([u for u, _ in train_sig], [y for _, y in train_sig], s, o)
    held_sig = [signals(p) for p in prep.heldout]
    y = np.concatenate([y for _, y in held_sig])
    y_hat = np.concatenate([model.simulate(u) for u, _ in held_sig])
    label = f"ARMAX(na={o.na}, nb={o.nb}, nc={o.nc}, nk={o.nk}) on normalized tool data"
    meta = {
        "label": label,
        "method": "Hannan-Rissanen least squares; simulation mode at run time",
        "seed": opts.seed,
        "data": prep.describe(opts),
        "normalizer": prep.normalizer.to_dict(),
        "heldout_metrics": summary(y, y_hat),
    }
    files = checkpoint_files(opts.out)
    written = model.save(files.config, meta)
    files.tensors.unlink(missing_ok=True)  # an RCNN's tensors, orphaned by the new JSON
    return written

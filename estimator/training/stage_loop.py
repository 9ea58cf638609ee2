"""The loop shared by both training stages: seeded epochs of batches, a step budget, per-stage
checkpoints (weights, optimizer state, step counter) and resuming to the same weights."""

from __future__ import annotations

import copy
import time
from collections.abc import Iterable, Sequence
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
)
from estimator.data.sequence_dataset import SequenceDataset, window_starts
from estimator.exceptions import ModelFileError
from estimator.model_info import CheckpointFiles, checkpoint_files
from estimator.stop_signals import signals_deferred
from estimator.training.distributed import DistContext, mean_across
from estimator.training.presets import (
    CNNStageConfig,
    LSTMStageConfig,
    total_iterations,
)

STAGE_INDEX = {"cnn": 1, "lstm": 2}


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
    rng = np.random.default_rng([seed, STAGE_INDEX.get(stage.name, 0), epoch])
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
    ss = np.random.SeedSequence([seed, STAGE_INDEX.get(stage, 0), step, rank])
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
            mean_loss = mean_across(loss_sum, loss_n, ctx)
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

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

This module orchestrates; the parts are beside it: `options` (TrainOptions and their checks),
`stage_loop` (epochs, step budget, checkpoints, resuming), `run_folder`, `distributed`
(torchrun), `armax_fit` (the ARMAX baseline).
"""

from __future__ import annotations

import dataclasses
import json
import os
import random
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt
import torch
from torch import nn
from tqdm import tqdm

from estimator.checkpoint import (
    load_model,
    save_model,
)
from estimator.data.episode_file import (
    Episode,
    common_frame_size,
    episode_info,
    list_episodes,
    read_episode,
)
from estimator.data.splits import split_by_episode
from estimator.data.stored_scenario import tissue_texture
from estimator.estimators.rcnn import SignalScaling
from estimator.exceptions import ModelFileError
from estimator.model_info import CASE_ESTIMATORS, checkpoint_files, run_dir_of
from estimator.models.rcnn import RCNN, tool_inputs
from estimator.models.vgg16 import VGG16Regressor, load_torchvision_weights
from estimator.normalization import Normalizer
from estimator.preprocessing import PAPER_K, PreprocessConfig
from estimator.training.cnn_reuse import CNNSource, check_reusable, read_cnn_source
from estimator.training.distributed import DistContext, init_distributed, shutdown_distributed
from estimator.training.features import MODES, cached_features, cached_frames, state_digest
from estimator.training.options import TrainOptions, TrainResult, check_train_options
from estimator.training.presets import (
    CNNStageConfig,
    TrainingPlan,
    resolve_plan,
)
from estimator.training.run_folder import (
    discarded_if_failed_early,
    prepare_run_dir,
    run_has_checkpoint,
)
from estimator.training.stage1_cnn import CNNStage, FrameEpisode
from estimator.training.stage2_lstm import FeatureEpisode, LSTMStage, phi_position_per_m
from estimator.training.stage_loop import (
    StageFiles,
    StepBudget,
    TrainingInterrupted,
    check_lstm_fits,
    run_stage,
)

#: The paper's space-time spacing is 15 frames at this rate; other rates keep its 0.3 s.
PAPER_FPS = 50.0


# --------------------------------------------------------------------------- distributed


# --------------------------------------------------------------------------- stage loop


# --------------------------------------------------------------------------- orchestration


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
        plan = plan.with_cell(opts.cell)  # the GRU drops the preset's peepholes
    if opts.peephole is not None:
        if opts.peephole and plan.model.cell == "gru":
            raise ValueError("--peephole: the GRU cell has no peepholes; use --cell cifg or lstm")
        plan = plan.with_peephole(opts.peephole)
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
        prepare_run_dir(run_dir, record, opts)
    ctx.barrier()
    if opts.resume and ctx.is_main and not run_has_checkpoint(run_dir):
        tqdm.write(f"{run_dir}: no checkpoint yet; the run starts at step 0 (caches kept)")
    with discarded_if_failed_early(run_dir, created):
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

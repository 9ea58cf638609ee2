"""Evaluate a trained estimator on episode files: metrics.json and the paper's figures 10-11.

Two modes (the paper's robustness experiment, §4.3):

- ``realtime`` (default): every episode is streamed observation by observation through the
  registered causal estimator (`rcnn`, `tool-lstm`, `video-lstm`, `armax`): running mean of
  past frames, causal space-time frames, recurrent state carried from step to step.
- ``offline``: the paper's training-time preprocessing (mean of the whole sequence, frames
  t - k, t, t + k), then the RCNN over the whole sequence. Not causal; for comparison only.

Metrics per group "push", "pull" and "all" are computed over all samples of the group's
episodes concatenated: PCC (6), RMSE (6) in N and N m, RMSE on the paper's normalized +/-5
scale (6) and MRE (normalized, delta = 1e-3), see `signal_metrics`.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import torch
from tqdm import tqdm

from estimator.base import Estimator
from estimator.checks import check_out_dir
from estimator.data.episode_file import Episode, list_episodes, read_episode
from estimator.data.stored_scenario import tissue_texture
from estimator.estimators.armax import ArmaxEstimator
from estimator.estimators.rcnn import LoadedRCNN, RCNNEstimator, load_rcnn
from estimator.evaluation.bootstrap import MIN_EPISODES, episode_moments, pcc_interval, pooled_pcc
from estimator.evaluation.plots import WRENCH_UNITS, plot_output_vs_target, plot_traces
from estimator.exceptions import ModelFileError
from estimator.json_file import read_json_object
from estimator.model_info import (
    ModelInfo,
    describe_model,
    scene_mismatch,
    size_mismatch,
)
from estimator.models.rcnn import tool_inputs
from estimator.observation import WRENCH_COMPONENTS, FloatArray, Observation
from estimator.preprocessing import preprocess_offline
from estimator.registry import create
from estimator.resources import paper_tables as shipped_paper_tables
from estimator.signal_metrics import (
    PAPER_MRE_DELTA,
    json_floats,
    json_safe,
    mre,
    pcc,
    rmse,
    summary,
)
from estimator.torch_device import check_device
from estimator.training.features import extract_features

EvalMode = Literal["realtime", "offline"]
EVAL_MODES: tuple[EvalMode, ...] = ("realtime", "offline")
Selection = Literal["auto", "test", "all"]
SELECTIONS: tuple[Selection, ...] = ("auto", "test", "all")
GROUPS = ("push", "pull", "all")


def select_episodes(
    data_dir: str | os.PathLike[str], info: ModelInfo, selection: Selection = "auto"
) -> tuple[list[Path], str]:
    """The episodes to evaluate and why: "test" = the model's held-out ones, "all" = every one,
    "auto" = the held-out ones when the directory has them, else every one.

    Raises:
        ValueError: No episodes, or "test" when the directory has none of the held-out ones.
    """
    paths = list_episodes(data_dir)
    if not paths:
        raise ValueError(f"{data_dir}: no episode files")
    ids = {p: read_episode(p).meta.episode_id for p in paths}
    held = [p for p in paths if ids[p] in set(info.heldout)]
    if selection == "all" or (selection == "auto" and not held):
        reason = "all episodes of the directory"
        if selection == "auto":
            reason += " (none of the model's held-out episodes is there)"
        return paths, reason
    if not held:
        raise ValueError(f"{data_dir}: none of the model's held-out episodes {info.heldout}")
    return held, "the model's held-out episodes (never seen in training)"


class EpisodePrediction(NamedTuple):
    """Target and estimate of one episode.

    Attributes:
        episode_id: Its id.
        task: "push" or "pull".
        time_s: Sample times [s], (N,).
        target: True wrench [N, N m], (N, 6).
        estimate: Estimated wrench [N, N m], (N, 6).
        target_norm: True wrench on the +/-5 scale, (N, 6).
        estimate_norm: Estimate on the +/-5 scale, (N, 6).
    """

    episode_id: str
    task: str
    time_s: FloatArray
    target: FloatArray
    estimate: FloatArray
    target_norm: FloatArray
    estimate_norm: FloatArray


@contextlib.contextmanager
def _frame_sources(ep: Episode, use_video: bool) -> Iterator[list[Any]]:
    with contextlib.ExitStack() as stack:
        if not use_video:
            yield []
            return
        yield [stack.enter_context(ep.open_frames(i)) for i in range(len(ep.meta.camera_names))]


def observations(ep: Episode, use_video: bool = True) -> Iterator[Observation]:
    """The episode's samples as estimator observations, in order (frames only if `use_video`)."""
    with _frame_sources(ep, use_video) as cams:
        for t in range(ep.n_samples):
            yield Observation(
                seq=t,
                sim_time_s=float(ep.sim_time_s[t]),
                wall_time_s=float(ep.wall_time_s[t]),
                frames=[np.asarray(c[t]) for c in cams],
                x_tool=ep.x_tool[t],
                q=ep.q[t],
                dq=ep.dq[t],
                tau=ep.tau[t],
                true_wrench=ep.wrench[t],
                task=ep.meta.task,
            )


def predict_streaming(estimator: Estimator, ep: Episode, use_video: bool = True) -> FloatArray:
    """`reset()`, then `update` per observation: the estimated wrench [N, N m], (N, 6)."""
    estimator.reset()
    return np.stack([estimator.update(obs) for obs in observations(ep, use_video)])


@torch.inference_mode()
def predict_offline(loaded: LoadedRCNN, ep: Episode, device: str = "cpu") -> FloatArray:
    """The RCNN on offline-preprocessed frames of the whole episode, [N, N m], (N, 6)."""
    model = loaded.model.to(device).eval()
    cfg = model.config
    parts = []
    if cfg.uses_video:
        assert model.backbone is not None
        with ep.open_frames(loaded.camera) as ds:
            frames = preprocess_offline(ds, loaded.preprocess)  # (N, 3, S, S)
        parts.append(extract_features(model.backbone, frames, device))
    if cfg.uses_tool:
        parts.append(tool_inputs(loaded.scaling.normalize_tool(ep.x_tool), cfg))
    phi = torch.from_numpy(np.concatenate(parts, axis=1)).to(device)[None]  # (1, N, D)
    y = model.recurrent(phi)[0].cpu().numpy().astype(np.float64)  # (N, 6) normalized
    return loaded.scaling.denormalize_wrench(y)


def group_metrics(preds: Sequence[EpisodePrediction]) -> dict[str, Any]:
    """Metrics of the concatenated samples of `preds` (physical and normalized RMSE),
    `pcc_episode_mean`: the mean over episodes of each episode's PCC (episodes where a
    component is constant are left out of that component's mean), and `pcc_ci95`: per
    component the 95 % episode-bootstrap interval of the pooled PCC (evaluation.bootstrap), null
    for a group of fewer than `bootstrap.MIN_EPISODES` episodes."""
    if not preds:
        return {"n_episodes": 0, "n_samples": 0}
    y = np.concatenate([p.target for p in preds])
    yh = np.concatenate([p.estimate for p in preds])
    yn = np.concatenate([p.target_norm for p in preds])
    yhn = np.concatenate([p.estimate_norm for p in preds])
    out: dict[str, Any] = {"n_episodes": len(preds), "n_samples": int(len(y))}
    norm = summary(yn, yhn)
    out["pcc"] = json_floats(pcc(y, yh))
    out["pcc_mean"] = norm["pcc_mean"]
    # Each episode's own PCC, averaged: blind to how well the amplitude of one episode is
    # guessed against another's (with the tissue stiffness unseen, it cannot be; docs/results.md).
    moments = [episode_moments(p.target, p.estimate) for p in preds]
    per = pooled_pcc(moments, np.eye(len(moments)))  # (E, 6): each episode alone; NaN: constant
    counted = np.isfinite(per).sum(axis=0)
    sums = np.where(np.isfinite(per), per, 0.0).sum(axis=0)
    out["pcc_episode_mean"] = json_floats(
        np.where(counted > 0, sums / np.maximum(counted, 1), np.nan)
    )
    # How much the pooled PCC depends on which episodes were drawn (evaluation.bootstrap);
    # with fewer than MIN_EPISODES there is nothing to resample: null, as in `compare`.
    if len(moments) >= MIN_EPISODES:
        out["pcc_ci95"] = [json_floats(row) for row in pcc_interval(moments)]
    else:
        out["pcc_ci95"] = [[None, None] for _ in WRENCH_COMPONENTS]
    out["rmse"] = json_floats(rmse(y, yh))
    out["rmse_normalized"] = norm["rmse_normalized"]
    out["rmse_normalized_mean"] = norm["rmse_normalized_mean"]
    out["mre"] = norm["mre"]
    return out


def paper_reference(tables: dict[str, Any], info: ModelInfo, mode: EvalMode) -> dict[str, Any]:
    """The paper's numbers for the same case and loss, from paper/tables.json."""
    ref: dict[str, Any] = {
        "_note": "Marban et al. 2019 on their data (normalized +/-5 scale unless units given); "
        "not our data: compare trends, not digits"
    }
    key = f"{info.case}-{info.loss}"
    stats = tables.get("table4_metric_statistics", {})
    if info.kind == "rcnn" and key in stats.get("pcc", {}).get("push", {}):
        ref["table4_max_min_mean"] = {
            metric: {task: stats[metric][task][key] for task in ("push", "pull")}
            for metric in ("pcc", "rmse")
        }
    t7 = tables.get("table7_rcnn_vs_armax_pcc", {})
    column = "ARMAX" if info.kind == "armax" else ("RCNN_IIIA" if key == "III-A" else None)
    if column and t7:
        ref["table7_pcc"] = {task: t7[task][column] for task in ("push", "pull")}
    if key == "III-A":
        ref["table5_rmse_physical"] = tables.get("table5_case_IIIA_rmse_physical_units")
        t6 = tables.get("table6_offline_vs_realtime", {})
        if t6:
            ref["table6_" + mode] = {
                task: {m: t6[task][m][mode] for m in ("pcc", "rmse")} for task in ("push", "pull")
            }
    return ref


def read_paper_tables(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The paper's tables (``tables.json``) at `path`.

    Raises:
        ValueError: Naming the file: missing, not JSON, or not the paper's tables.
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: paper tables not found")
    return read_json_object(p)


def preprocessing_mismatch(info: ModelInfo, mode: str) -> str | None:
    """Why the scores of `info`'s model evaluated in `mode` are not its own, or None: a CNN
    that learned from one kind of space-time frames and is shown the other (their means and
    frame offsets differ, and the scores measure that difference too)."""
    if not info.uses_video or info.trained_on not in EVAL_MODES or info.trained_on == mode:
        return None
    other = "--realtime" if info.trained_on == "realtime" else "--offline"
    return (
        f"the model learned from {info.trained_on} space-time frames and is evaluated on "
        f"{mode} ones: its scores include that mismatch ({other} shows it what it learned from)"
    )


def evaluate(
    model: str | os.PathLike[str],
    data_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    mode: EvalMode = "realtime",
    selection: Selection = "auto",
    device: str = "cpu",
    paper_tables: str | os.PathLike[str] | None = None,
    progress: bool = True,
    plots: bool = True,
) -> dict[str, Any]:
    """Evaluate `model` on the episodes of `data_dir`; write metrics.json and PNGs to `out_dir`.

    Returns:
        The metrics document (also written to ``<out_dir>/metrics.json``).

    Raises:
        ModelFileError: The model file is missing or invalid.
        DatasetError: An episode file is corrupt or its frames are damaged.
        ValueError: Bad mode, selection or device, an `out_dir` that cannot be made, or no
            episodes to evaluate; all but the last before any episode is read.
    """
    if mode not in EVAL_MODES:
        raise ValueError(f"mode must be one of {EVAL_MODES}, got {mode!r}")
    if selection not in SELECTIONS:
        raise ValueError(f"selection must be one of {SELECTIONS}, got {selection!r}")
    check_device(device)
    check_out_dir(out_dir, "out_dir")
    info = describe_model(model)
    offline = mode == "offline" and info.kind == "rcnn"
    mode_name: EvalMode = "offline" if offline else "realtime"
    paper: dict[str, Any] | None = None
    tables_path = Path(paper_tables) if paper_tables else shipped_paper_tables()
    if tables_path is not None:  # read before any scoring, so a bad file costs nothing
        try:
            paper = paper_reference(read_paper_tables(tables_path), info, mode_name)
        except (KeyError, TypeError, AttributeError) as exc:
            raise ValueError(f"{tables_path}: paper tables of another layout ({exc!r})") from None
    paths, reason = select_episodes(data_dir, info, selection)
    estimator = create(info.estimator, model=str(model), device=device)
    if not isinstance(estimator, RCNNEstimator | ArmaxEstimator):
        raise ModelFileError(f"{model}: {info.estimator!r} is not an RCNN or ARMAX estimator")
    scaling = estimator.scaling
    loaded = load_rcnn(model) if offline else None
    preds: list[EpisodePrediction] = []
    textures: set[str | None] = set()
    sizes: set[tuple[int, int]] = set()
    for path in tqdm(paths, desc=f"evaluate ({mode})", unit="episode", disable=not progress):
        ep = read_episode(path)
        textures.add(tissue_texture(ep.meta.scenario_toml))
        if info.uses_video and info.camera < len(ep.frame_shapes):
            h, w, _ = ep.frame_shapes[info.camera]
            sizes.add((w, h))
        if loaded is not None:
            est = predict_offline(loaded, ep, device)
        else:
            est = predict_streaming(estimator, ep, info.uses_video)
        preds.append(
            EpisodePrediction(
                ep.meta.episode_id,
                ep.meta.task,
                ep.sim_time_s - ep.sim_time_s[0],
                ep.wrench,
                est,
                scaling.normalize_wrench(ep.wrench),
                scaling.normalize_wrench(est),
            )
        )
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if info.kind == "armax":
        preprocessing = "none: ARMAX reads tool data only (simulation from a zero state)"
    elif offline:
        preprocessing = "offline: mean of the whole sequence, space-time frames (t-k, t, t+k)"
    else:
        preprocessing = "realtime: causal, running mean of past frames, frames (t-2k, t-k, t)"
    doc: dict[str, Any] = {
        "model": str(model),
        "estimator": info.estimator,
        "case": info.case,
        "loss": info.loss,
        "label": info.label,
        "fidelity": info.fidelity,
        "mode": mode_name,
        "preprocessing": preprocessing,
        "episodes": {"selection": reason, "ids": [p.episode_id for p in preds]},
        "components": list(WRENCH_COMPONENTS),
        "units": {"rmse": list(WRENCH_UNITS), "rmse_normalized": "paper's +/-5 scale"},
        "mre_delta": PAPER_MRE_DELTA,
        "preprocessing_mismatch": preprocessing_mismatch(info, mode_name),
        "scene_mismatch": scene_mismatch(info, textures),
        "frame_size_mismatch": size_mismatch(info, sizes),
    }
    for group in GROUPS:
        doc[group] = group_metrics([p for p in preds if group == "all" or p.task == group])
    doc["per_episode"] = [
        {
            "episode_id": p.episode_id,
            "task": p.task,
            "n_samples": int(len(p.target)),
            "pcc": json_floats(pcc(p.target, p.estimate)),
            "rmse": json_floats(rmse(p.target, p.estimate)),
            "rmse_normalized": json_floats(rmse(p.target_norm, p.estimate_norm)),
            "mre": mre(p.target_norm, p.estimate_norm),
            "moments": episode_moments(p.target, p.estimate).to_dict(),
        }
        for p in preds
    ]
    if paper is not None:
        doc["paper"] = paper
    # an earlier metrics.json would stand beside this run's plots if it stopped now
    (out / "metrics.json").unlink(missing_ok=True)
    doc["plots"] = _plots(preds, out, info, doc["mode"]) if plots else []
    # a non-finite estimate leaves NaN in per-episode numbers: null, as in the groups
    text = json.dumps(json_safe(doc), indent=2, allow_nan=False) + "\n"
    tmp = out / "metrics.json.tmp"
    tmp.write_text(text)
    os.replace(tmp, out / "metrics.json")  # whole or not at all
    return doc


def _plots(preds: Sequence[EpisodePrediction], out: Path, info: ModelInfo, mode: str) -> list[str]:
    name = f"{info.estimator} ({info.label})" if info.label else info.estimator
    files = []
    for group in GROUPS:
        members = [p for p in preds if group == "all" or p.task == group]
        if not members:
            continue
        y = np.concatenate([p.target for p in members])
        yh = np.concatenate([p.estimate for p in members])
        title = f"{name}\n{group}: {len(members)} episode(s), {mode} preprocessing"
        files.append(plot_output_vs_target(y, yh, out / f"output_vs_target_{group}.png", title))
    for task in ("push", "pull"):
        first = next((p for p in preds if p.task == task), None)
        if first is None:
            continue
        title = f"{name}\n{task} episode {first.episode_id}, {mode} preprocessing"
        path = out / f"traces_{task}_{_safe(first.episode_id)}.png"
        files.append(plot_traces(first.time_s, first.target, first.estimate, path, title))
    return [str(f.relative_to(out)) for f in files]


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)

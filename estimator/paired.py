"""Paired episode sets: what one drawn parameter does to the inputs, the truth and a model.

Two folders recorded with the same seed, one of them with a parameter drawn otherwise (e.g.
``teleop record ... --test-set`` and the same with ``--inside youngs_modulus_Pa``), hold the
same episodes but for that parameter. Per pair this measures how far the model's inputs moved
(the tip path, the camera's pixels) and how the true and the estimated force's spread moved
(from the per-episode moments of `estimator evaluate`'s metrics.json on each folder): a
parameter the inputs do not show moves the truth and leaves the estimate where it was.
`estimator paired` prints it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from estimator.dataset import DatasetError, list_episodes, read_episode, stored_draw
from estimator.metrics_file import read_metrics
from estimator.observation import WRENCH_COMPONENTS


@dataclass(frozen=True)
class Pair:
    """One episode recorded twice.

    Attributes:
        episode_id: The id both files carry.
        value_a, value_b: The parameter's drawn value in A and in B.
        tool_dx_max_m: Largest distance between the two tip paths [m] (common samples).
        frame_abs_diff: Mean absolute pixel difference of the camera's frames [0-255].
        true_std_ratio: Standard deviation of the true component in B over that in A.
        estimate_std_ratio: The same for the model's estimate.
    """

    episode_id: str
    value_a: float
    value_b: float
    tool_dx_max_m: float
    frame_abs_diff: float
    true_std_ratio: float
    estimate_std_ratio: float

    @property
    def value_ratio(self) -> float:
        return self.value_b / self.value_a


def _drawn(path: Path, scenario_toml: str, key: str) -> float:
    draw = stored_draw(scenario_toml)
    if draw is None or not isinstance(draw.get(key), int | float):
        raise DatasetError(f"{path}: no drawn {key!r} in its stored scenario")
    return float(draw[key])


def _std(moments: Mapping[str, Any], which: str, c: int) -> float:
    return math.sqrt(float(moments[which][c]) / int(moments["n"]))


def _per_episode(doc: Mapping[str, Any]) -> dict[str, Mapping[str, Any]]:
    return {str(e.get("episode_id")): e for e in doc["per_episode"]}


def pair_episodes(
    dir_a: Path,
    dir_b: Path,
    metrics_a: str | Path,
    metrics_b: str | Path,
    key: str,
    component: str = "Fz",
    camera: int = 0,
) -> list[Pair]:
    """The pairs of `dir_a` and `dir_b` (by episode id), each with both metrics.json's moments.

    Raises:
        ValueError: The folders do not hold the same episode ids, a metrics.json lacks one of
            them or its moments, `component` is not a wrench component, or an episode has
            no camera `camera`.
        DatasetError: An episode file is damaged or has no drawn `key`.
    """
    if component not in WRENCH_COMPONENTS:
        raise ValueError(f"component {component!r}: one of {', '.join(WRENCH_COMPONENTS)}")
    c = WRENCH_COMPONENTS.index(component)
    files_a = {read_episode(p).meta.episode_id: p for p in list_episodes(dir_a)}
    files_b = {read_episode(p).meta.episode_id: p for p in list_episodes(dir_b)}
    if not files_a:
        raise ValueError(f"{dir_a}: no episode files")
    if set(files_a) != set(files_b):
        only = sorted(set(files_a) ^ set(files_b))
        raise ValueError(
            f"{dir_a} and {dir_b} hold different episodes ({', '.join(only[:3])} in one only): "
            "record both with the same scenarios, --episodes and --seed"
        )
    docs = [read_metrics(metrics_a), read_metrics(metrics_b)]
    per = [_per_episode(d) for d in docs]
    pairs = []
    for eid in sorted(files_a):
        for d, p in zip(docs, per, strict=True):
            if eid not in p or "moments" not in p[eid]:
                raise ValueError(f"{d['_file']}: no moments of episode {eid}")
        ea, eb = read_episode(files_a[eid]), read_episode(files_b[eid])
        n = min(ea.n_samples, eb.n_samples)
        dx = np.linalg.norm(ea.x_tool[:n, :3] - eb.x_tool[:n, :3], axis=1).max()
        try:
            fa = ea.read_frames(camera)[:n].astype(np.int16)
            fb = eb.read_frames(camera)[:n].astype(np.int16)
        except KeyError as e:  # no such camera: the message names the file
            raise ValueError(e.args[0] if e.args else str(e)) from None
        if fa.shape != fb.shape:
            raise ValueError(
                f"{eid}: frames of {fa.shape[1:]} in {dir_a}, {fb.shape[1:]} in {dir_b}"
            )
        ma, mb = per[0][eid]["moments"], per[1][eid]["moments"]
        pairs.append(
            Pair(
                episode_id=eid,
                value_a=_drawn(files_a[eid], ea.meta.scenario_toml, key),
                value_b=_drawn(files_b[eid], eb.meta.scenario_toml, key),
                tool_dx_max_m=float(dx),
                frame_abs_diff=float(np.abs(fa - fb).mean()),
                true_std_ratio=_std(mb, "m2_target", c) / _std(ma, "m2_target", c),
                estimate_std_ratio=_std(mb, "m2_estimate", c) / _std(ma, "m2_estimate", c),
            )
        )
    return pairs


def _log_corr(x: Sequence[float], y: Sequence[float]) -> float | None:
    lx, ly = np.log(np.asarray(x, float)), np.log(np.asarray(y, float))
    if len(lx) < 2 or np.ptp(lx) == 0 or np.ptp(ly) == 0:
        return None
    return float(np.corrcoef(lx, ly)[0, 1])


def summarize(pairs: Sequence[Pair]) -> dict[str, Any]:
    """Medians and ranges of the ratios, and how the log ratios follow the parameter's."""
    if not pairs:
        raise ValueError("no pairs")
    v = [p.value_ratio for p in pairs]
    t = [p.true_std_ratio for p in pairs]
    e = [p.estimate_std_ratio for p in pairs]
    return {
        "pairs": len(pairs),
        "value_ratio_range": [min(v), max(v)],
        "true_std_ratio_range": [min(t), max(t)],
        "estimate_std_ratio_range": [min(e), max(e)],
        "log_corr_true": _log_corr(v, t),
        "log_corr_estimate": _log_corr(v, e),
        "tool_dx_max_m": max(p.tool_dx_max_m for p in pairs),
        "frame_abs_diff_mean": float(np.mean([p.frame_abs_diff for p in pairs])),
        "per_pair": [asdict(p) for p in pairs],
    }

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

from estimator.data.episode_file import Episode, episode_info, list_episodes, read_episode
from estimator.data.stored_scenario import stored_draw
from estimator.evaluation.bootstrap import EpisodeMoments
from estimator.evaluation.metrics_file import read_metrics
from estimator.exceptions import DatasetError
from estimator.observation import WRENCH_COMPONENTS


@dataclass(frozen=True)
class Pair:
    """One episode recorded twice.

    Attributes:
        episode_id: The id both files carry.
        value_a, value_b: The parameter's drawn value in A and in B.
        tool_dx_max_m: Largest distance between the two tip paths [m] (common samples).
        frame_abs_diff: Mean absolute pixel difference of the camera's frames [0-255].
        true_std_ratio: Standard deviation of the true component in B over that in A (None
            when A's is 0: no ratio).
        estimate_std_ratio: The same for the model's estimate.
        samples_a, samples_b: Samples of the episode in A and in B (the tip paths and frames
            are compared over the common ones).
    """

    episode_id: str
    value_a: float
    value_b: float
    tool_dx_max_m: float
    frame_abs_diff: float
    true_std_ratio: float | None
    estimate_std_ratio: float | None
    samples_a: int = 0
    samples_b: int = 0

    @property
    def value_ratio(self) -> float | None:
        return _ratio(self.value_b, self.value_a)


def _ratio(b: float, a: float) -> float | None:
    """b / a, None when that is not a finite positive number (a log ratio needs one)."""
    if a == 0.0:
        return None
    r = b / a
    return r if math.isfinite(r) and r > 0.0 else None


def _drawn(path: Path, scenario_toml: str, key: str) -> float:
    draw = stored_draw(scenario_toml)
    if draw is None or not isinstance(draw.get(key), int | float):
        raise DatasetError(f"{path}: no drawn {key!r} in its stored scenario")
    return float(draw[key])


#: Relative tolerance of a metrics.json's target moments against the episode file's wrench.
MOMENT_RTOL = 1e-6


def _moments(doc: Mapping[str, Any], eid: str, ep: Episode, c: int) -> EpisodeMoments:
    """Episode `eid`'s moments in `doc`, checked against the file they should describe.

    Raises:
        ValueError: Missing or malformed, or of another episode (sample count or the true
            component's mean and spread differ from the file's wrench): the metrics.json of
            another folder, or the two --metrics swapped.
    """
    where = f"{doc['_file']}: episode {eid}"
    entry = next((e for e in doc["per_episode"] if str(e.get("episode_id")) == eid), None)
    if entry is None or not isinstance(entry.get("moments"), Mapping):
        raise ValueError(f"{where}: no moments")
    try:
        m = EpisodeMoments.from_dict(entry["moments"])
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
    if not 0 <= c < len(m.mean_y):
        raise ValueError(f"{where}: moments of {len(m.mean_y)} components")
    y = ep.wrench[:, c].astype(np.float64)
    m2 = float(((y - y.mean()) ** 2).sum())
    same = m.n == len(y) and math.isclose(m.mean_y[c], y.mean(), rel_tol=MOMENT_RTOL, abs_tol=1e-9)
    if not same or not math.isclose(m.m2_y[c], m2, rel_tol=MOMENT_RTOL, abs_tol=1e-9):
        raise ValueError(
            f"{where}: its moments are not of {ep.path} ({m.n} samples, mean "
            f"{m.mean_y[c]:.6g}, sum of squares {m.m2_y[c]:.6g} against the file's {len(y)}, "
            f"{y.mean():.6g} and {m2:.6g}): give each folder's own metrics.json, A's first"
        )
    return m


def _std_ratio(a: EpisodeMoments, b: EpisodeMoments, which: str, c: int) -> float | None:
    sa = math.sqrt(float(getattr(a, which)[c]) / a.n)
    sb = math.sqrt(float(getattr(b, which)[c]) / b.n)
    return _ratio(sb, sa) if sb > 0.0 else None


def _by_id(directory: Path) -> dict[str, Path]:
    """Episode files of `directory` by id; two files of one id are refused."""
    out: dict[str, Path] = {}
    for p in list_episodes(directory):
        eid = episode_info(p).meta.episode_id  # metadata only: the series are read per pair
        if eid in out:
            raise ValueError(f"{out[eid]} and {p} hold the same episode {eid}: keep one")
        out[eid] = p
    return out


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
    files_a, files_b = _by_id(dir_a), _by_id(dir_b)
    if not files_a:
        raise ValueError(f"{dir_a}: no episode files")
    if set(files_a) != set(files_b):
        only = sorted(set(files_a) ^ set(files_b))
        raise ValueError(
            f"{dir_a} and {dir_b} hold different episodes ({', '.join(only[:3])} in one only): "
            "record both with the same scenarios, --episodes and --seed"
        )
    doc_a, doc_b = read_metrics(metrics_a), read_metrics(metrics_b)
    pairs = []
    for eid in sorted(files_a):
        ea, eb = read_episode(files_a[eid]), read_episode(files_b[eid])
        ma, mb = _moments(doc_a, eid, ea, c), _moments(doc_b, eid, eb, c)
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
        pairs.append(
            Pair(
                episode_id=eid,
                value_a=_drawn(files_a[eid], ea.meta.scenario_toml, key),
                value_b=_drawn(files_b[eid], eb.meta.scenario_toml, key),
                tool_dx_max_m=float(dx),
                frame_abs_diff=float(np.abs(fa - fb).mean()),
                true_std_ratio=_std_ratio(ma, mb, "m2_y", c),
                estimate_std_ratio=_std_ratio(ma, mb, "m2_h", c),
                samples_a=ea.n_samples,
                samples_b=eb.n_samples,
            )
        )
    return pairs


def _log_corr(x: Sequence[float | None], y: Sequence[float | None]) -> float | None:
    """Correlation of log x and log y over the pairs where both are given (None: fewer than
    two, or one side constant)."""
    xy = [(a, b) for a, b in zip(x, y, strict=True) if a is not None and b is not None]
    if len(xy) < 2:
        return None
    lx, ly = np.log(np.array(xy, float)).T
    if np.ptp(lx) == 0 or np.ptp(ly) == 0:
        return None
    return float(np.corrcoef(lx, ly)[0, 1])


def _range(values: Sequence[float | None]) -> list[float] | None:
    given = [v for v in values if v is not None]
    return [min(given), max(given)] if given else None


def summarize(pairs: Sequence[Pair]) -> dict[str, Any]:
    """Ranges of the ratios (None where no pair has one), and how the log ratios follow the
    parameter's."""
    if not pairs:
        raise ValueError("no pairs")
    v = [p.value_ratio for p in pairs]
    t = [p.true_std_ratio for p in pairs]
    e = [p.estimate_std_ratio for p in pairs]
    return {
        "pairs": len(pairs),
        "value_ratio_range": _range(v),
        "true_std_ratio_range": _range(t),
        "estimate_std_ratio_range": _range(e),
        "log_corr_true": _log_corr(v, t),
        "log_corr_estimate": _log_corr(v, e),
        "tool_dx_max_m": max(p.tool_dx_max_m for p in pairs),
        "frame_abs_diff_mean": float(np.mean([p.frame_abs_diff for p in pairs])),
        "unequal_lengths": [p.episode_id for p in pairs if p.samples_a != p.samples_b],
        "per_pair": [asdict(p) for p in pairs],
    }

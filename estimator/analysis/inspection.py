"""Dataset inspection: statistics of a directory of episodes and a figure of its video inputs.

- `dataset_stats` counts episodes, samples, duration (N / fps, as in the paper's table 1) and
  frames per camera, and gives min/max/mean/std of every wrench component, per task and over
  all episodes (no train/test split). `DatasetStats.to_dict` is the JSON of ``stats.json``;
  `DatasetStats.format` is the printed table.
- `episode_panels` gives, at a few instants of one episode, what the paper's fig. 4 shows: the
  region of interest cut from the raw, the mean-normalized and the space-time frame. It uses
  the offline preprocessing of training (estimator/preprocessing): the whole episode's mean
  frame, windows tracked over the whole episode, channels (t - k, t, t + k). Frames are read
  twice (mean, then windows), one at a time, so memory does not grow with the episode.
- `render_figure` draws those panels, one block of rows per task, into a PNG.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
import numpy.typing as npt
from tqdm import tqdm

from estimator.data.episode_file import TASKS, Episode, PathLike
from estimator.observation import WRENCH_COMPONENTS, FloatArray
from estimator.preprocessing import PreprocessConfig, Roi, RoiTracker, aspect_crop
from estimator.preprocessing.spacetime import spacetime_indices_offline

#: Unit of each wrench component, as printed and stored in stats.json.
WRENCH_UNITS = {"Fx": "N", "Fy": "N", "Fz": "N", "Tx": "N·m", "Ty": "N·m", "Tz": "N·m"}
#: Progress bars appear only once reading has taken this long [s].
PROGRESS_DELAY_S = 1.0


# -- statistics -----------------------------------------------------------------------------


class ComponentStats(NamedTuple):
    """Range of one wrench component over a set of samples [N or N·m]; std is ddof = 0."""

    min: float
    max: float
    mean: float
    std: float


@dataclass(frozen=True)
class GroupStats:
    """Counts and wrench statistics of a group of episodes (one task, or all).

    Attributes:
        n_episodes: Episodes in the group.
        n_samples: Samples (camera frames per camera) in the group.
        duration_s: Sum of N / fps over the episodes [s].
        wrench: Component name (Fx..Tz) -> its statistics over all samples of the group.
    """

    n_episodes: int
    n_samples: int
    duration_s: float
    wrench: Mapping[str, ComponentStats]

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict."""
        return {
            "n_episodes": self.n_episodes,
            "n_samples": self.n_samples,
            "duration_s": self.duration_s,
            "wrench": {k: v._asdict() for k, v in self.wrench.items()},
        }


class CameraStats(NamedTuple):
    """Frames of one camera (by name) over all episodes that have it."""

    name: str
    n_frames: int
    resolutions_hw: tuple[tuple[int, int], ...]  # distinct (height, width) [px]


class EpisodeSummary(NamedTuple):
    """One line per episode file."""

    file: str
    episode_id: str
    task: str
    n_samples: int
    fps: float  # [Hz]
    duration_s: float  # N / fps [s]


@dataclass(frozen=True)
class DatasetStats:
    """Statistics of a directory of episodes.

    Attributes:
        directory: Where the episodes are.
        tasks: Task -> its statistics, for the tasks present, in `dataset.TASKS` order.
        total: All episodes together.
        cameras: Per camera name, in order of first appearance.
        episodes: One summary per episode file, in the order given.
    """

    directory: Path
    tasks: Mapping[str, GroupStats]
    total: GroupStats
    cameras: tuple[CameraStats, ...]
    episodes: tuple[EpisodeSummary, ...]

    def to_dict(self) -> dict[str, Any]:
        """The JSON written to stats.json."""
        return {
            "directory": str(self.directory),
            "wrench_units": dict(WRENCH_UNITS),
            "tasks": {task: g.to_dict() for task, g in self.tasks.items()},
            "total": self.total.to_dict(),
            "cameras": {
                c.name: {
                    "n_frames": c.n_frames,
                    "resolutions_hw": [list(r) for r in c.resolutions_hw],
                }
                for c in self.cameras
            },
            "episodes": [e._asdict() for e in self.episodes],
        }

    def format(self) -> str:
        """Human-readable tables: counts per task, cameras, wrench ranges."""
        groups = [*self.tasks.items(), ("total", self.total)]
        lines = [f"dataset {self.directory}", ""]
        lines.append(f"{'task':<8}{'episodes':>10}{'samples':>10}{'duration [s]':>14}")
        for name, g in groups:
            lines.append(f"{name:<8}{g.n_episodes:>10}{g.n_samples:>10}{g.duration_s:>14.2f}")
        lines += ["", f"{'camera':<16}{'frames':>10}  resolution (H x W) [px]"]
        for c in self.cameras:
            res = ", ".join(f"{h} x {w}" for h, w in c.resolutions_hw)
            lines.append(f"{c.name:<16}{c.n_frames:>10}  {res}")
        header = f"{'task':<8}{'':<4}{'unit':<6}" + "".join(
            f"{s:>11}" for s in ComponentStats._fields
        )
        lines += ["", "wrench [N, N·m]", header]
        for name, g in groups:
            for comp, s in g.wrench.items():
                values = "".join(f"{v:>11.4g}" for v in s)
                lines.append(f"{name:<8}{comp:<4}{WRENCH_UNITS[comp]:<6}{values}")
        return "\n".join(lines)


def _group(episodes: Sequence[Episode]) -> GroupStats:
    wrench = np.concatenate([ep.wrench for ep in episodes])  # (sum N, 6)
    comps = {
        name: ComponentStats(
            float(col.min()), float(col.max()), float(col.mean()), float(col.std())
        )
        for name, col in zip(WRENCH_COMPONENTS, wrench.T, strict=True)
    }
    return GroupStats(
        n_episodes=len(episodes),
        n_samples=int(wrench.shape[0]),
        duration_s=float(sum(ep.n_samples / ep.meta.fps for ep in episodes)),
        wrench=comps,
    )


def dataset_stats(directory: PathLike, episodes: Sequence[Episode]) -> DatasetStats:
    """Statistics of `episodes` (read with `dataset.read_episode`), at least one."""
    if not episodes:
        raise ValueError("dataset_stats needs at least one episode")
    by_task = {t: [ep for ep in episodes if ep.meta.task == t] for t in TASKS}
    cameras: dict[str, tuple[int, list[tuple[int, int]]]] = {}
    for ep in episodes:
        for name, (h, w, _) in zip(ep.meta.camera_names, ep.frame_shapes, strict=True):
            n, res = cameras.get(name, (0, []))
            if (h, w) not in res:
                res.append((h, w))
            cameras[name] = (n + ep.n_samples, res)
    return DatasetStats(
        directory=Path(directory),
        tasks={t: _group(eps) for t, eps in by_task.items() if eps},
        total=_group(episodes),
        cameras=tuple(CameraStats(name, n, tuple(res)) for name, (n, res) in cameras.items()),
        episodes=tuple(
            EpisodeSummary(
                ep.path.name,
                ep.meta.episode_id,
                ep.meta.task,
                ep.n_samples,
                ep.meta.fps,
                ep.n_samples / ep.meta.fps,
            )
            for ep in episodes
        ),
    )


# -- preprocessed frames --------------------------------------------------------------------


class InstantPanels(NamedTuple):
    """The region of interest of one instant, as the three rows of the paper's fig. 4 show it."""

    t: int  # sample index
    time_s: float  # simulated time [s]
    wrench: FloatArray  # true wrench [N, N·m], (6,)
    roi: Roi  # window [px of the frame]
    raw: npt.NDArray[np.uint8]  # RGB crop, (h, w, 3)
    mean_normalized: npt.NDArray[np.float32]  # pixel_scale * (gray - mean), (h, w)
    spacetime: npt.NDArray[np.float32]  # channels (t - k, t, t + k) mean-normalized, (3, h, w)


def pick_instants(n_samples: int, k: int, count: int) -> list[int]:
    """`count` sample indices spread evenly inside an episode, away from its ends.

    They lie strictly inside [k, N - 1 - k] where the episode is long enough, so their
    space-time frames need no clamping; duplicates (short episodes) are dropped.
    """
    if n_samples < 1 or count < 1:
        raise ValueError(f"need n_samples >= 1 and count >= 1, got {n_samples}, {count}")
    lo, hi = (k, n_samples - 1 - k) if n_samples - 1 - k > k else (0, n_samples - 1)
    inner = np.linspace(lo, hi, count + 2)[1:-1]
    return sorted({int(round(x)) for x in inner})


def _gray(rgb: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    return np.asarray(cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2GRAY), np.uint8)


def episode_panels(
    episode: Episode,
    camera: int | str,
    instants: Sequence[int],
    config: PreprocessConfig | None = None,
    progress: bool = False,
) -> list[InstantPanels]:
    """Raw, mean-normalized and space-time regions of interest at `instants` of an episode.

    Mean frame, windows and space-time channels are those of `preprocess_offline`, so the
    space-time panel's centred square, resized, is the CNN's training input at that instant.

    Raises:
        KeyError: The episode has no such camera.
        DatasetError: Its frames cannot be read (the message names the file).
    """
    c = config or PreprocessConfig()
    i_cam = episode.camera_index(camera)
    n = episode.n_samples
    h, w = episode.frame_shapes[i_cam][:2]
    if any(not 0 <= t < n for t in instants):
        raise ValueError(f"{episode.path}: instants {list(instants)} outside 0..{n - 1}")
    scale = np.float32(c.pixel_scale)
    bar = tqdm(
        total=2 * n,
        desc=f"{episode.meta.task} {episode.meta.episode_id}",
        unit="frame",
        delay=PROGRESS_DELAY_S,
        disable=not progress,
    )
    try:
        with episode.open_frames(i_cam) as ds:
            total = np.zeros((h, w), np.float64)
            for t in range(n):
                total += _gray(ds[t])
                bar.update()
            mean = (total / n).astype(np.float32)
            tracker = RoiTracker(c.roi, c.pixel_scale)
            targets = []
            for t in range(n):
                g = _gray(ds[t])
                targets.append(tracker.measure(g, np.subtract(g, mean, dtype=np.float32) * scale))
                bar.update()
            rois = tracker.smooth_offline(targets, (h, w))
            panels = []
            for t in instants:
                roi = rois[t]
                idx = spacetime_indices_offline(t, n, c.k)
                st = np.stack(
                    [
                        np.subtract(roi.crop(_gray(ds[j])), roi.crop(mean), dtype=np.float32)
                        for j in idx
                    ]
                )
                st *= scale
                panels.append(
                    InstantPanels(
                        t=t,
                        time_s=float(episode.sim_time_s[t]),
                        wrench=episode.wrench[t].copy(),
                        roi=roi,
                        raw=np.ascontiguousarray(roi.crop(np.asarray(ds[t], np.uint8))),
                        mean_normalized=st[1].copy(),
                        spacetime=st,
                    )
                )
    finally:
        bar.close()
    return panels


# -- figure ---------------------------------------------------------------------------------


class TaskPanels(NamedTuple):
    """What the figure shows of one task: which episode and camera, and its panels."""

    episode: Episode
    camera: int  # camera index
    panels: list[InstantPanels]


def _symmetric_limit(panels: Sequence[InstantPanels]) -> float:
    """A shared colour scale +/-a for a task's mean-normalized panels (99.5th percentile)."""
    values = np.concatenate([np.abs(p.spacetime).ravel() for p in panels])
    a = float(np.percentile(values, 99.5)) if values.size else 0.0
    return a if a > 1e-6 else 1.0


def render_figure(tasks: Mapping[str, TaskPanels], path: PathLike, k: int) -> None:
    """Write a PNG: per task, rows raw / mean-normalized / space-time ROI, one column per instant.

    Args:
        tasks: Task -> its episode and panels (at least one task with one panel).
        path: The PNG to write.
        k: Spacing of the space-time channels [frames], for the labels.
    """
    # no pyplot: no global state, no display needed
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    if not tasks or not any(tp.panels for tp in tasks.values()):
        raise ValueError("render_figure needs at least one task with one instant")
    n_cols = max(len(tp.panels) for tp in tasks.values())
    roi = next(iter(tasks.values())).panels[0].roi
    aspect = roi.width / roi.height
    panel_w = 2.6  # [in]
    block_h = 3 * (panel_w / aspect + 0.25) + 1.3  # three rows, titles of the first [in]
    width = max(1.2 + panel_w * n_cols, 8.0)  # [in]; narrower would clip the titles
    fig = Figure(figsize=(width, 0.8 + block_h * len(tasks)), dpi=110, layout="constrained")
    fig.suptitle(
        "Regions of interest of raw, mean-normalized and space-time frames\n"
        "(cf. Marban et al. 2019, fig. 4)",
        fontsize=13,
        fontweight="bold",
    )
    subfigs = fig.subfigures(len(tasks), 1, squeeze=False)[:, 0]
    for sub, (task, tp) in zip(subfigs, tasks.items(), strict=True):
        ep = tp.episode
        a = _symmetric_limit(tp.panels)
        sub.suptitle(
            f"{task.upper()} task: episode {ep.meta.episode_id} ({ep.path.name})\n"
            f"camera {ep.meta.camera_names[tp.camera]}, k = {k} frames "
            f"({k / ep.meta.fps:.2f} s at {ep.meta.fps:g} fps)",
            fontsize=11,
        )
        axes = sub.subplots(3, n_cols, squeeze=False)
        labels = (
            "raw ROI",
            f"mean-normalized ROI\nblack −{a:.2f} … white +{a:.2f}",
            "space-time ROI\nR: t−k, G: t, B: t+k\n(dashed: CNN input square)",
        )
        for col in range(n_cols):
            for row in range(3):
                ax = axes[row, col]
                ax.set_xticks([])
                ax.set_yticks([])
                if col == 0:
                    ax.set_ylabel(labels[row], fontsize=10)
                if col >= len(tp.panels):
                    ax.set_axis_off()
            if col >= len(tp.panels):
                continue
            p = tp.panels[col]
            f = p.wrench[:3]
            axes[0, col].set_title(
                f"t = {p.time_s:.2f} s (sample {p.t})\n"
                f"F = [{f[0]:+.2f}, {f[1]:+.2f}, {f[2]:+.2f}] N\n|F| = {math.hypot(*f):.2f} N",
                fontsize=9,
            )
            axes[0, col].imshow(p.raw, interpolation="nearest")
            axes[1, col].imshow(
                p.mean_normalized, cmap="gray", vmin=-a, vmax=a, interpolation="nearest"
            )
            rgb = np.clip(0.5 + 0.5 * np.moveaxis(p.spacetime, 0, -1) / a, 0.0, 1.0)
            axes[2, col].imshow(rgb, interpolation="nearest")
            # dashed: the centred square that is resized into the CNN input
            y0, x0, sh, sw = aspect_crop(p.roi.height, p.roi.width, (1, 1))
            square = Rectangle(
                (x0 - 0.5, y0 - 0.5), sw, sh, fill=False, edgecolor="white", linestyle="--"
            )
            axes[2, col].add_patch(square)
    fig.savefig(path)

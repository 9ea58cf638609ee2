"""The report's PNG figures, after the paper's figures 9-12, from the results document.

- `plot_cases` (figure 9): PCC and RMSE per wrench component of the six cases, push and pull;
  the paper's III-A PCC (its table 7) drawn beside ours.
- `plot_noise` (figure 12): case III-A's PCC and RMSE per component as Gaussian noise of
  growing sigma is added to its tool data; the tool-only models' means for contrast.
- `plot_cells`: learning curves of LSTM-CIFG, vanilla LSTM and GRU (§5.3).

Figures 10 and 11 (output vs target, traces) are `estimator.evaluation.plots`'. Drawn with
matplotlib's object API on an Agg canvas, like `estimator.evaluation.plots`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from estimator.evaluation.evaluate import EpisodePrediction
from estimator.evaluation.plots import plot_output_vs_target, plot_traces
from estimator.experiments.config import CASES, CELLS
from estimator.observation import WRENCH_COMPONENTS
from estimator.training.presets import CELL_NAMES

_DPI = 100
#: The paper's colours (figure 9): case I blue, II green, III red; loss B darker and dotted.
_CASE_STYLE = {
    "I-A": ("tab:blue", "-"),
    "I-B": ("navy", ":"),
    "II-A": ("tab:green", "-"),
    "II-B": ("darkgreen", ":"),
    "III-A": ("tab:red", "-"),
    "III-B": ("darkred", ":"),
}
_COMPONENT_COLOURS = ("tab:red", "tab:green", "tab:blue", "tab:orange", "tab:purple", "tab:brown")


def _save(fig: Figure, path: str | os.PathLike[str]) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(p, dpi=_DPI)
    return p


def _values(v: Sequence[float | None]) -> np.ndarray:
    return np.array([np.nan if x is None else x for x in v], np.float64)


def plot_cases(
    metrics: Mapping[str, Any],
    paper: Mapping[str, Any],
    path: str | os.PathLike[str],
    title: str,
    split: str = "test",
) -> Path:
    """Figure 9: per component PCC (top) and RMSE on the +/-5 scale (bottom), push | pull.

    Args:
        metrics: results["metrics"]: key -> split -> task -> `group_metrics` output.
        paper: The paper's tables (for table 7's III-A PCC).
        path: PNG to write.
        title: Figure title.
        split: Which episodes ("test" or "heldout").
    """
    fig = Figure(figsize=(12, 7.5))
    fig.subplots_adjust(left=0.07, right=0.83, bottom=0.08, top=0.9, wspace=0.25, hspace=0.3)
    axes = fig.subplots(2, 2)
    x = np.arange(len(WRENCH_COMPONENTS))
    t7 = paper.get("table7_rcnn_vs_armax_pcc", {})
    for col, task in enumerate(("push", "pull")):
        for row, (metric, name) in enumerate((("pcc", "PCC"), ("rmse_normalized", "RMSE (+/-5)"))):
            ax = axes[row, col]
            for case, loss in CASES:
                key = f"{case}-{loss}"
                m = metrics.get(key, {}).get(split, {}).get(task, {})
                if metric not in m:
                    continue
                colour, style = _CASE_STYLE[key]
                ax.plot(x, _values(m[metric]), style, color=colour, marker="o", ms=4, label=key)
            if metric == "pcc" and task in t7:
                ax.plot(
                    x, t7[task]["RCNN_IIIA"], "x", color="black", ms=8, mew=2, label="paper III-A"
                )
            ax.set_xticks(x, WRENCH_COMPONENTS)
            ax.set_title(f"{task}: {name}")
            ax.grid(True, alpha=0.3)
            if metric == "pcc":
                low = min([-0.4] + [v for line in ax.get_lines() for v in line.get_ydata()
                                    if np.isfinite(v)])  # fmt: skip
                ax.set_ylim(low - 0.05, 1.02)
    axes[0, 1].legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=9)
    fig.suptitle(title)
    return _save(fig, path)


def plot_noise(noise: Mapping[str, Any], path: str | os.PathLike[str], title: str) -> Path:
    """Figure 12: III-A's PCC and RMSE per component against the tool-noise sigma.

    Args:
        noise: results["noise"]: "sigmas" and per model a list (per sigma) of task metrics.
        path: PNG to write.
        title: Figure title.
    """
    sigmas = list(noise["sigmas"])
    x = np.arange(len(sigmas))
    fig = Figure(figsize=(12, 7.5))
    fig.subplots_adjust(left=0.07, right=0.83, bottom=0.09, top=0.9, wspace=0.25, hspace=0.35)
    axes = fig.subplots(2, 2)
    models = noise["models"]
    for col, task in enumerate(("push", "pull")):
        for row, (metric, name) in enumerate((("pcc", "PCC"), ("rmse_normalized", "RMSE (+/-5)"))):
            ax = axes[row, col]
            per = np.array([_values(s[task][metric]) for s in models["III-A"]])  # (S, 6)
            for j, comp in enumerate(WRENCH_COMPONENTS):
                ax.plot(
                    x, per[:, j], "-o", ms=3, color=_COMPONENT_COLOURS[j], label=f"III-A {comp}"
                )
            top = float(np.nanmax(per)) if np.isfinite(per).any() else 1.0
            off_scale = []
            for key, style in (("I-A", "--"), ("armax", ":")):
                if key not in models:
                    continue
                mean = np.array([np.nanmean(_values(s[task][metric])) for s in models[key]])
                if metric != "pcc" and np.nanmax(mean) > 3.0 * top:
                    # A diverging baseline would flatten III-A's curves: name it, do not draw it.
                    off_scale.append(f"{key}: {np.nanmin(mean):.3g} to {np.nanmax(mean):.3g}")
                    continue
                ax.plot(x, mean, style, color="black", lw=1.5, label=f"{key}, mean of 6")
                top = max(top, float(np.nanmax(mean)))
            if metric != "pcc":
                ax.set_ylim(0.0, 1.15 * top)
            if off_scale:
                note = "off scale (mean of 6): " + "; ".join(off_scale)
                ax.text(0.02, 0.97, note, transform=ax.transAxes, va="top", fontsize=8)
            ax.set_xticks(x, [f"{s:g}" for s in sigmas])
            ax.set_xlabel("noise sigma on normalized tool data (position spans +/-1)")
            ax.set_title(f"{task}: {name}")
            ax.grid(True, alpha=0.3)
    axes[0, 1].legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
    fig.suptitle(title)
    return _save(fig, path)


def plot_cells(models: Mapping[str, Any], path: str | os.PathLike[str], title: str) -> Path:
    """Stage-2 learning curves of case III-A per cell: training loss, held-out RMSE and PCC.

    Args:
        models: results["models"] (keys "III-A", "III-A lstm", "III-A gru").
        path: PNG to write.
        title: Figure title.
    """
    fig = Figure(figsize=(13, 4.2))
    fig.subplots_adjust(left=0.06, right=0.98, bottom=0.14, top=0.84, wspace=0.28)
    axes = fig.subplots(1, 3)
    for cell, colour in zip(CELLS, ("tab:red", "tab:blue", "tab:gray"), strict=True):
        key = "III-A" if cell == "cifg" else f"III-A {cell}"
        history = ((models.get(key) or {}).get("history") or {}).get("lstm") or []
        if not history:
            continue
        epochs = [r["epoch"] + 1 for r in history]
        held = [r.get("heldout") or {} for r in history]
        label = CELL_NAMES[cell]
        axes[0].plot(epochs, [r["train_loss"] for r in history], "-o", ms=3, color=colour,
                     label=label)  # fmt: skip
        axes[1].plot(epochs, [h.get("rmse_normalized_mean") for h in held], "-o", ms=3,
                     color=colour, label=label)  # fmt: skip
        axes[2].plot(epochs, [h.get("pcc_mean") for h in held], "-o", ms=3, color=colour,
                     label=label)  # fmt: skip
    for ax, name in zip(
        axes,
        ("training loss (loss A)", "held-out RMSE (+/-5), mean of 6", "held-out PCC, mean of 6"),
        strict=True,
    ):
        ax.set_xlabel("epoch")
        ax.set_title(name)
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=9)
    fig.suptitle(title)
    return _save(fig, path)


def write_figures(
    results: Mapping[str, Any],
    predictions: Mapping[str, Sequence[EpisodePrediction]],
    paper: Mapping[str, Any],
    out_dir: str | os.PathLike[str],
) -> list[Path]:
    """Every figure of the report (`report.FIGURES` names) into `out_dir`.

    Args:
        results: The results document.
        predictions: Per model key, its test-episode predictions (figures 10, 11 use III-A's).
        paper: The paper's tables.
        out_dir: Where the PNGs go.
    """
    from estimator.experiments.report import FIGURES  # the report owns the file names

    out = Path(out_dir)
    quick = " [QUICK RUN, synthetic data]" if results["budget"]["name"] == "quick" else ""
    files = [
        plot_cases(
            results["metrics"],
            paper,
            out / FIGURES["cases"],
            f"Figure 9: the six cases on the test episodes{quick}",
        ),
        plot_cases(
            results["metrics"],
            paper,
            out / FIGURES["cases_heldout"],
            f"Figure 9 on the held-out split of the training data{quick}",
            split="heldout",
        ),
        plot_noise(
            results["noise"],
            out / FIGURES["noise"],
            f"Figure 12: case III-A with Gaussian noise on its tool data{quick}",
        ),
        plot_cells(
            results["models"],
            out / FIGURES["cells"],
            f"Case III-A, stage 2 per recurrent cell (held-out split){quick}",
        ),
    ]
    label = results["models"]["III-A"]["label"]
    for task in ("push", "pull"):
        preds = [p for p in predictions["III-A"] if p.task == task]
        if not preds:
            continue
        y = np.concatenate([p.target for p in preds])
        yh = np.concatenate([p.estimate for p in preds])
        title = f"Figure 10: III-A, {task}, {len(preds)} test episode(s){quick}\n{label}"
        files.append(plot_output_vs_target(y, yh, out / FIGURES[f"output_vs_target_{task}"], title))
        first = preds[0]
        title = f"Figure 11: III-A, {task} test episode {first.episode_id}{quick}\n{label}"
        files.append(
            plot_traces(
                first.time_s,
                first.target_norm,
                first.estimate_norm,
                out / FIGURES[f"traces_{task}"],
                title,
                units=("+/-5",) * 6,
            )
        )
    return files

"""PNG figures of estimation quality, after the paper's figures 10 and 11.

- `plot_output_vs_target`: per wrench component, estimate against target, points coloured by
  their error (blue low, red high), the least-squares line (magenta), the ideal y = x (dotted
  dark blue) and Pearson's r in the panel title (paper figure 10).
- `plot_traces`: per component, target and estimate against time (paper figure 11).

Figures are drawn with matplotlib's object API on an Agg canvas: no pyplot state, no display.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from estimator.observation import WRENCH_COMPONENTS
from estimator.signal_metrics import pcc

#: Units of the wrench components in physical terms.
WRENCH_UNITS = ("N", "N", "N", "N m", "N m", "N m")
_MAX_POINTS = 20_000  # scatter points drawn per panel (evenly subsampled beyond)


def _save(fig: Figure, path: str | os.PathLike[str]) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(p, dpi=110)
    return p


def plot_output_vs_target(
    target: npt.ArrayLike,
    estimate: npt.ArrayLike,
    path: str | os.PathLike[str],
    title: str,
    units: Sequence[str] = WRENCH_UNITS,
    names: Sequence[str] = WRENCH_COMPONENTS,
) -> Path:
    """Estimate vs target scatter per component with fitted and ideal lines.

    Args:
        target: True wrenches, (M, 6).
        estimate: Estimated wrenches, (M, 6).
        path: PNG file to write.
        title: Figure title (model, data, mode).
        units: Unit per component (axis labels).
        names: Component names.

    Returns:
        The path written.
    """
    y = np.asarray(target, np.float64)
    y_hat = np.asarray(estimate, np.float64)
    r = pcc(y, y_hat)
    step = max(1, len(y) // _MAX_POINTS)
    ys, yhs = y[::step], y_hat[::step]
    fig = Figure(figsize=(13, 8))
    fig.subplots_adjust(left=0.06, right=0.95, bottom=0.07, top=0.88, wspace=0.45, hspace=0.35)
    axes = fig.subplots(2, 3)
    for j, ax in enumerate(axes.flat):
        err = np.abs(yhs[:, j] - ys[:, j])
        vmax = float(np.percentile(err, 99)) if len(err) else 1.0
        sc = ax.scatter(
            ys[:, j],
            yhs[:, j],
            c=err,
            cmap="coolwarm",
            vmin=0.0,
            vmax=vmax or 1.0,
            s=4,
            alpha=0.6,
            linewidths=0,
        )
        lo = float(min(ys[:, j].min(), yhs[:, j].min())) if len(ys) else -1.0
        hi = float(max(ys[:, j].max(), yhs[:, j].max())) if len(ys) else 1.0
        grid = np.array([lo, hi])
        ax.plot(grid, grid, ":", color="darkblue", lw=1.5, label="ideal y = x")
        if len(ys) > 1 and np.ptp(ys[:, j]) > 0:
            slope, icept = np.polyfit(ys[:, j], yhs[:, j], 1)
            ax.plot(
                grid,
                slope * grid + icept,
                "-",
                color="magenta",
                lw=1.5,
                label=f"fit: y = {slope:.2f} x {icept:+.2f}",
            )
        r_text = "n/a" if not np.isfinite(r[j]) else f"{r[j]:.3f}"
        ax.set_title(f"{names[j]}: r = {r_text}")
        ax.set_xlabel(f"target {names[j]} [{units[j]}]")
        ax.set_ylabel(f"estimate {names[j]} [{units[j]}]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
        fig.colorbar(sc, ax=ax, label=f"|error| [{units[j]}]")
    fig.suptitle(title)
    return _save(fig, path)


def plot_traces(
    time_s: npt.ArrayLike,
    target: npt.ArrayLike,
    estimate: npt.ArrayLike,
    path: str | os.PathLike[str],
    title: str,
    units: Sequence[str] = WRENCH_UNITS,
    names: Sequence[str] = WRENCH_COMPONENTS,
) -> Path:
    """True and estimated wrench against time, one panel per component.

    Args:
        time_s: Sample times [s], (M,).
        target: True wrenches, (M, 6).
        estimate: Estimated wrenches, (M, 6).
        path: PNG file to write.
        title: Figure title (episode, model, mode).
        units: Unit per component.
        names: Component names.

    Returns:
        The path written.
    """
    t = np.asarray(time_s, np.float64)
    y = np.asarray(target, np.float64)
    y_hat = np.asarray(estimate, np.float64)
    fig = Figure(figsize=(12, 11))
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.05, top=0.93, hspace=0.15)
    axes = fig.subplots(6, 1, sharex=True)
    for j, ax in enumerate(axes):
        ax.plot(t, y[:, j], color="black", lw=1.2, label="true (sensor)")
        ax.plot(t, y_hat[:, j], color="tab:red", lw=1.0, label="estimate")
        ax.set_ylabel(f"{names[j]} [{units[j]}]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=9)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(title)
    return _save(fig, path)

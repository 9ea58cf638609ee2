"""Closed-loop study: every estimator on every scenario over seeds, aggregated.

Each run is a real `teleop run` (estimator in its own zenoh process) into
OUT/runs/<scenario>/<estimator>/seed<k>/; OUT/study.json and OUT/study.md hold mean and
spread over seeds, and OUT/study_*.png the plots.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from estimator.atomic import atomic_write  # noqa: E402
from robots.config import ConfigError  # noqa: E402
from teleop.report import save_figure  # noqa: E402
from teleop.session import RunRequest, check_out_dir, prepare, run_scenario  # noqa: E402

#: (report section, key, label, unit) of the study's columns.
COLUMNS: tuple[tuple[str, str, str, str], ...] = (
    ("transparency", "force_nrmse", "force NRMSE", ""),
    ("transparency", "force_pcc", "force PCC", ""),
    ("transparency", "lag_ms", "lag", "ms"),
    ("transparency", "position_rmse_m", "position RMSE", "m"),
    ("stability", "passive", "passive", ""),
    ("stability", "min_energy_J", "min energy", "J"),
    ("stability", "oscillation_index", "oscillation", ""),
    ("stability", "pc_active_fraction", "PC active", ""),
    ("timing", "estimate_latency_p50_ms", "latency p50", "ms"),
    ("ground_truth", "peak_force_N", "peak tissue force", "N"),
)


@dataclass
class StudyRequest:
    scenarios: list[str]
    estimators: list[str]
    seeds: int
    out: Path
    models: dict[str, str]
    overrides: list[str]
    progress: bool = True


def _stat(values: list[Any]) -> dict[str, Any]:
    nums = [
        float(v)
        for v in values
        if isinstance(v, int | float) and v is not None and math.isfinite(float(v))
    ]
    if not nums:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(np.mean(nums)), "std": float(np.std(nums)), "n": len(nums)}


def run_request(req: StudyRequest, scenario: str, estimator: str, seed: int) -> RunRequest:
    """The `teleop run` of one cell and seed, into OUT/runs/<scenario>/<estimator>/seed<k>."""
    return RunRequest(
        scenario=scenario,
        out=req.out / "runs" / Path(scenario).stem / estimator / f"seed{seed}",
        estimator=estimator,
        model=req.models.get(estimator),
        seed=seed,
        overrides=list(req.overrides),
        progress=req.progress,
    )


def check_study(req: StudyRequest) -> None:
    """Check every run of the grid as far as that is possible without running it (each
    scenario with the overrides, estimator name, model file, output folder: see
    `teleop.session.prepare`), so a bad cell stops the study before its first run.

    Raises:
        ConfigError: Also for two scenarios of one file stem or an estimator named twice
            (runs, rows and study.json are keyed by them).
        FileNotFoundError, UnknownEstimatorError: as `prepare` does.
    """
    if len(set(req.estimators)) != len(req.estimators):
        raise ConfigError("--estimators", ",".join(req.estimators), "names one twice")
    by_stem: dict[str, str] = {}
    for scenario in req.scenarios:
        other = by_stem.setdefault(Path(scenario).stem, scenario)
        if other != scenario:
            raise ConfigError(
                "scenarios",
                f"{other} and {scenario}",
                f"share the name {Path(scenario).stem!r}, which keys their runs and rows: give "
                "each scenario once, under a name of its own",
            )
    check_out_dir(req.out)
    for scenario in req.scenarios:
        for est in req.estimators:
            for seed in range(req.seeds):
                prepare(run_request(req, scenario, est, seed), say=False)  # runs say it


#: What a study writes into OUT when it has run every cell (removed when one starts).
STUDY_OUTPUTS = ("study.json", "study.md", "study_nrmse.png", "study_energy.png")


def run_study(req: StudyRequest) -> dict[str, Any]:
    """Check the grid (`check_study`), run it and write study.json, study.md and plots;
    returns the study dict."""
    check_study(req)
    # an earlier study's summary would describe runs this one overwrites: gone until the end
    for name in STUDY_OUTPUTS:
        (req.out / name).unlink(missing_ok=True)
    results: dict[str, dict[str, Any]] = {}
    t0 = time.perf_counter()
    n_total = len(req.scenarios) * len(req.estimators) * req.seeds
    done = 0
    for scenario in req.scenarios:
        name = Path(scenario).stem
        results[name] = {}
        for est in req.estimators:
            reports = []
            for seed in range(req.seeds):
                done += 1
                print(f"[{done}/{n_total}] {name} / {est} / seed {seed}", flush=True)
                reports.append(run_scenario(run_request(req, scenario, est, seed)))
            cell: dict[str, Any] = {}
            for sec, key, _, _ in COLUMNS:
                vals = [r[sec][key] for r in reports]
                if key == "passive":
                    cell[key] = {
                        "all": all(bool(v) for v in vals),
                        "fraction": float(np.mean([bool(v) for v in vals])),
                    }
                else:
                    cell[key] = _stat(vals)
            cell["runs"] = [str(run_request(req, scenario, est, s).out) for s in range(req.seeds)]
            results[name][est] = cell
    study = {
        "scenarios": [Path(s).stem for s in req.scenarios],
        "estimators": req.estimators,
        "seeds": req.seeds,
        "models": req.models,
        "overrides": req.overrides,
        "wall_s": time.perf_counter() - t0,
        "results": results,
    }
    req.out.mkdir(parents=True, exist_ok=True)
    try:  # study.json last and whole: a folder with one holds the whole summary
        plot_study(study, req.out)
        (req.out / "study.md").write_text(study_markdown(study))
        text = json.dumps(study, indent=2) + "\n"
        atomic_write(req.out / "study.json", lambda tmp: tmp.write_text(text))
    except BaseException:  # an error, Ctrl-C or SIGTERM: no summary without its plots
        for name in STUDY_OUTPUTS:
            (req.out / name).unlink(missing_ok=True)
        raise
    return study


def _fmt(cell: dict[str, Any], key: str, scale: float = 1.0, digits: int = 3) -> str:
    if key == "passive":
        c = cell[key]
        return f"{c['fraction'] * 100:.0f} %"
    c = cell[key]
    if c["mean"] is None:
        return "n/a"
    m, s = c["mean"] * scale, c["std"] * scale
    return f"{m:.{digits}f} ± {s:.{digits}f}" if c["n"] > 1 else f"{m:.{digits}f}"


def study_markdown(study: dict[str, Any]) -> str:
    """The study table (mean ± std over seeds) as Markdown."""
    lines = [
        "# Closed-loop study",
        "",
        f"Estimators on each scenario, {study['seeds']} seed(s) each, mean ± std over seeds; "
        "`passive`: share of runs passive. Force NRMSE: displayed vs ideal k_f·R·F_e "
        "(zero feedback = 1). Definitions: docs/metrics.md.",
        "",
    ]
    if study["overrides"]:
        lines += [f"Overrides: `{' '.join(study['overrides'])}`", ""]
    head = (
        "| scenario | estimator | force NRMSE | force PCC | lag [ms] | position RMSE [mm] | "
        "passive | min E [mJ] | oscillation | PC active | latency p50 [ms] | "
        "peak F_e [N] |"
    )
    lines += [head, "|" + "---|" * 12]
    for scen, by_est in study["results"].items():
        for est, cell in by_est.items():
            lines.append(
                f"| {scen} | {est} | {_fmt(cell, 'force_nrmse')} | {_fmt(cell, 'force_pcc')} | "
                f"{_fmt(cell, 'lag_ms', digits=0)} | "
                f"{_fmt(cell, 'position_rmse_m', 1e3, 2)} | {_fmt(cell, 'passive')} | "
                f"{_fmt(cell, 'min_energy_J', 1e3, 2)} | {_fmt(cell, 'oscillation_index')} | "
                f"{_fmt(cell, 'pc_active_fraction', 100.0, 1)} % | "
                f"{_fmt(cell, 'estimate_latency_p50_ms', digits=2)} | "
                f"{_fmt(cell, 'peak_force_N', digits=2)} |"
            )
    lines += ["", f"Wall time of the study: {study['wall_s']:.0f} s.", ""]
    return "\n".join(lines)


def plot_study(study: dict[str, Any], out: Path) -> None:
    """Bar charts of force NRMSE and minimum energy per scenario and estimator."""
    scen = list(study["results"])
    ests = study["estimators"]
    for key, label, scale, fname in (
        ("force_nrmse", "force NRMSE (zero feedback = 1)", 1.0, "study_nrmse.png"),
        ("min_energy_J", "minimum energy E(n) [mJ]", 1e3, "study_energy.png"),
    ):
        fig, ax = plt.subplots(figsize=(max(6, 1.6 * len(scen) * max(1, len(ests)) / 3), 4))
        w = 0.8 / max(1, len(ests))
        x = np.arange(len(scen))
        for i, est in enumerate(ests):
            m = [study["results"][s][est][key]["mean"] for s in scen]
            sd = [study["results"][s][est][key]["std"] for s in scen]
            mv = np.array([np.nan if v is None else v * scale for v in m])
            sv = np.array([0.0 if v is None else v * scale for v in sd])
            xs = x + (i - (len(ests) - 1) / 2) * w
            ax.bar(xs, mv, w, yerr=sv, label=est, capsize=2)
            for xi in xs[np.isnan(mv)]:  # undefined (no contact: no NRMSE), not zero
                ax.text(xi, 0.0, "n/a", ha="center", va="bottom", fontsize=7, rotation=90)
        ax.set_xticks(x, scen)
        ax.set_xlim(-0.5, len(scen) - 0.5)  # all-undefined scenarios keep their room
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
        # Outside the axes: inside, "best" still covered bars of a six-estimator study.
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
        ax.set_title(f"closed-loop study: {label}")
        fig.tight_layout()
        save_figure(fig, out / fname)

"""Bilateral passivity against delay: every (scenario, estimator, latency, passivity mode)
cell run in-process in lockstep, scored as `teleop run` scores it (min two-port energy,
force NRMSE, slave drift, retract drag), and `teleop study`'s delay figure of min energy and
force NRMSE against delay (study_delay_<scenario>.png: a line per estimator, a column per
mode).

    python bench/passivity_sweep.py [--scenarios push,pull,...] [--estimators ...]
        [--latencies-ms 0,50,100,200,400] [--modes off,master,bilateral,bilateral+true_force]
        [--seed 0]
        [--set KEY=VALUE ...] [--jobs 2] [--out out/passivity_sweep]

The same cells as `teleop study SCENARIOS --estimators ... --set clock.latency_ms=...
--set feedback.passivity=off,master,bilateral --in-process`, without the per-run plots and
processes (a cell is one `simulate` + `build_report`), so the 375 cells fit in under an hour
on two cores. Each cell sets `feedback.max_age_s` to the latency plus 0.1 s (at least the
default 0.1 s), so estimates that late are applied rather than refused as stale. Prints a
table per scenario and, as its last line, one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

# this folder's estimator.py would shadow the `estimator` package (in the workers too)
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
ROOT = Path(__file__).resolve().parents[1]
PASSIVE_J = -1e-3  # the bar: two-port energy never below -1 mJ


def _num(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def _mode_overrides(mode: str) -> list[str]:
    """`--modes` entries: off, master, bilateral, or bilateral+OBSERVER (the slave observer)."""
    base, _, observer = mode.partition("+")
    out = [f"feedback.passivity={base}"]
    if observer:
        out.append(f'feedback.passivity.slave_observer="{observer}"')
    return out


def run_cell(args: tuple[str, str, float, str, int, tuple[str, ...]]) -> dict[str, Any]:
    """One cell: the report's figures that the sweep needs."""
    scenario, estimator, latency_ms, mode, seed, extra = args
    from teleop.report import build_report
    from teleop.session import RunRequest, resolve, simulate

    req = RunRequest(
        scenario=str(ROOT / "scenarios" / f"{scenario}.toml"),
        out=Path("/nonexistent"),
        estimator=estimator,
        seed=seed,
        overrides=[
            f"clock.latency_ms={latency_ms}",
            # estimates this late must not be refused as stale (the default max age is 0.1 s)
            f"feedback.max_age_s={max(0.1, latency_ms * 1e-3 + 0.1)}",
            *_mode_overrides(mode),
            *extra,
        ],
        in_process=True,
        progress=False,
    )
    scn = resolve(req, say=False)
    t0 = time.perf_counter()
    log, info = simulate(scn, in_process=True)
    rep = build_report(scn, log, estimator_info=info, clock=scn.clock.kind, seed=seed)
    tr, st = rep["transparency"], rep["stability"]
    return {
        "scenario": scenario,
        "estimator": estimator,
        "latency_ms": latency_ms,
        "mode": mode,
        "min_energy_J": st["min_energy_J"],
        "force_nrmse": tr["force_nrmse"],
        "position_rmse_m": tr["position_rmse_m"],
        "position_drift_m": tr["position_drift_m"],
        "retract_drag_N": tr["retract_drag_N"],
        "pc_active_fraction": st["pc_active_fraction"],
        "slave_pc_active_fraction": st["slave_pc_active_fraction"],
        "wall_s": time.perf_counter() - t0,
    }


def figure(cells: list[dict[str, Any]], out: Path) -> list[Path]:
    """`teleop study`'s delay figures (`teleop.study.plot_delay`, OUT/study_delay_<scenario>.png)
    of the cells: min energy and force NRMSE against latency, a line per estimator, a column
    per passivity mode."""
    from teleop.study import DELAY_COLUMN_KEY, DELAY_KEY, plot_delay

    def stat(v: float | None) -> dict[str, Any]:
        return {"mean": v, "std": 0.0 if v is not None else None, "n": int(v is not None)}

    study = {
        "scenarios": list(dict.fromkeys(c["scenario"] for c in cells)),
        "estimators": list(dict.fromkeys(c["estimator"] for c in cells)),
        "seeds": 1,
        "sweep": {
            DELAY_KEY: list(dict.fromkeys(c["latency_ms"] for c in cells)),
            DELAY_COLUMN_KEY: list(dict.fromkeys(c["mode"] for c in cells)),
        },
        "rows": [
            {
                "scenario": c["scenario"],
                "estimator": c["estimator"],
                "sweep": {DELAY_KEY: c["latency_ms"], DELAY_COLUMN_KEY: c["mode"]},
                "min_energy_J": stat(c["min_energy_J"]),
                "force_nrmse": stat(c["force_nrmse"]),
            }
            for c in cells
        ],
    }
    return plot_delay(study, out)


def drag_figure(cells: list[dict[str, Any]], latency_ms: float, path: Path) -> None:
    """Retract drag per scenario and estimator at one latency, a bar per passivity mode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows = [c for c in cells if c["latency_ms"] == latency_ms and c["retract_drag_N"] is not None]
    if not rows:
        return
    scens = list(dict.fromkeys(c["scenario"] for c in rows))
    ests = list(dict.fromkeys(c["estimator"] for c in rows))
    modes = list(dict.fromkeys(c["mode"] for c in rows))
    key = {(c["scenario"], c["estimator"], c["mode"]): c["retract_drag_N"] for c in rows}
    fig, axes = plt.subplots(1, len(scens), figsize=(3.4 * len(scens), 3.8), sharey=True)
    axes = np.atleast_1d(axes)
    width = 0.8 / len(modes)
    for ax, scn in zip(axes, scens, strict=True):
        x = np.arange(len(ests))
        for i, mode in enumerate(modes):
            ys = [key.get((scn, e, mode), np.nan) for e in ests]
            ax.bar(x + (i - (len(modes) - 1) / 2) * width, ys, width, label=mode)
        ax.set_xticks(x, ests, rotation=45, ha="right", fontsize=8)
        ax.set_title(scn)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("retract drag [N RMS]\n(display force against the hand leaving)")
    axes[-1].legend(title="passivity", fontsize=8)
    fig.suptitle(f"Drag on the last retract, latency {latency_ms:g} ms (lockstep, seed 0)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenarios", default="push,pull,palpate,stiff_contact,delay")
    ap.add_argument("--estimators", default="oracle,momentum,armax,tool-lstm,rcnn")
    ap.add_argument("--latencies-ms", default="0,50,100,200,400")
    ap.add_argument("--modes", default="off,master,bilateral")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "passivity_sweep")
    ap.add_argument(
        "--cells",
        type=Path,
        nargs="+",
        metavar="CELLS_JSON",
        help="run nothing: tabulate and draw the cells.json of earlier sweeps, together (a cell "
        "given twice keeps the last); the grid options then only select and order",
    )
    a = ap.parse_args(argv)
    try:
        lats = [float(v) for v in a.latencies_ms.split(",")]
    except ValueError:
        ap.error(f"--latencies-ms: numbers separated by commas, got {a.latencies_ms!r}")
    if a.jobs < 1:
        ap.error("--jobs must be >= 1")
    scens, ests, modes = (s.split(",") for s in (a.scenarios, a.estimators, a.modes))
    for s in scens:
        if not (ROOT / "scenarios" / f"{s}.toml").is_file():
            ap.error(f"--scenarios: no scenarios/{s}.toml")
    for m in modes:
        base, _, observer = m.partition("+")
        if base not in ("off", "master", "bilateral") or observer not in (
            "",
            "estimate",
            "true_force",
        ):
            ap.error(f"--modes: {m!r} is not off, master, bilateral or bilateral+OBSERVER")
    grid = [
        (s, e, lat, m, a.seed, tuple(a.set))
        for s in scens
        for e in ests
        for lat in lats
        for m in modes
    ]
    a.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cells: list[dict[str, Any]] = []
    if a.cells:
        merged: dict[tuple[Any, ...], dict[str, Any]] = {}
        for path in a.cells:
            try:
                for c in json.loads(path.read_text()):
                    merged[(c["scenario"], c["estimator"], c["latency_ms"], c["mode"])] = c
            except (OSError, ValueError, KeyError, TypeError) as e:
                ap.error(f"--cells {path}: not a sweep's cells.json ({e})")
        cells = [merged[k] for s_, e_, lat_, m_, *_ in grid if (k := (s_, e_, lat_, m_)) in merged]
        if len(cells) < len(grid):
            ap.error(f"--cells: {len(grid) - len(cells)} cells of the grid are missing")
        grid = []
    # cells of an interrupted sweep into the same OUT are kept and not run again
    done: dict[tuple[Any, ...], dict[str, Any]] = {}
    partial = a.out / "cells.partial.json"
    if not a.cells and partial.is_file():
        for c in json.loads(partial.read_text()):
            done[(c["scenario"], c["estimator"], c["latency_ms"], c["mode"])] = c
    todo = [g for g in grid if g[:4] not in done]
    with ProcessPoolExecutor(a.jobs) as pool:
        for i, cell in enumerate(pool.map(run_cell, todo), 1):
            done[(cell["scenario"], cell["estimator"], cell["latency_ms"], cell["mode"])] = cell
            partial.write_text(json.dumps(list(done.values())) + "\n")
            nrmse = cell["force_nrmse"]
            print(
                f"[{i}/{len(todo)}] {cell['scenario']} {cell['estimator']} "
                f"{cell['latency_ms']:g} ms {cell['mode']}: min E "
                f"{cell['min_energy_J'] * 1e3:.2f} mJ, NRMSE "
                + ("n/a" if nrmse is None else f"{nrmse:.3f}"),
                file=sys.stderr,
                flush=True,
            )
    if not a.cells:
        cells = [done[g[:4]] for g in grid]
    wall = time.perf_counter() - t0
    (a.out / "cells.json").write_text(json.dumps(cells, indent=1) + "\n")
    figure(cells, a.out)
    drag_figure(cells, lats[0], a.out / "retract_drag.png")
    key = {(c["scenario"], c["estimator"], c["latency_ms"], c["mode"]): c for c in cells}
    print(f"min two-port energy [mJ] / force NRMSE / slave drift [mm], seed {a.seed}, lockstep")
    for s in scens:
        print(f"\n{s}")
        print("| estimator | latency [ms] | " + " | ".join(modes) + " |")
        print("|---|---|" + "---|" * len(modes))
        for e in ests:
            for lat in lats:
                vals = []
                for m in modes:
                    c = key[(s, e, lat, m)]
                    mark = "" if c["min_energy_J"] >= PASSIVE_J else " ✗"
                    vals.append(
                        f"{c['min_energy_J'] * 1e3:.2f}{mark} / {_num(c['force_nrmse'])} / "
                        f"{c['position_drift_m'] * 1e3:.1f}"
                    )
                print(f"| {e} | {lat:g} | " + " | ".join(vals) + " |")
    summary: dict[str, Any] = {"cells": len(cells), "wall_s": round(wall, 1)}
    for m in modes:
        mine = [c for c in cells if c["mode"] == m]
        summary[f"passive_fraction_{m}"] = sum(c["min_energy_J"] >= PASSIVE_J for c in mine) / max(
            len(mine), 1
        )
        summary[f"worst_min_energy_mJ_{m}"] = min(c["min_energy_J"] for c in mine) * 1e3
    print(f"\nwall time {wall:.0f} s; figures and cells.json in {a.out}")
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

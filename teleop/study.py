"""Closed-loop study: every estimator on every scenario over seeds, aggregated.

Each run is a real `teleop run` (estimator in its own zenoh process, or in the loop's with
`in_process`) into OUT/runs/<scenario>/<estimator>/seed<k>/; OUT/study.json and OUT/study.md
hold mean and spread over seeds, and OUT/study_*.png the plots.

A `--set KEY=V1,V2,...` (commas at the top level of the value, not inside brackets, braces or
quotes) sweeps KEY over those values; several swept keys make a cross product. Each
combination is a cell of its own, run into OUT/runs/<scenario>/<estimator>/<tag>/seed<k>/
(`SweepPoint.tag`, e.g. ``clock.latency_ms=50,feedback.passivity.enabled=false``); a sweep
over ``clock.latency_ms`` also draws OUT/study_delay_<scenario>.png (`plot_delay`).
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import hashlib
import itertools
import json
import math
import re
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from estimator.atomic import atomic_write  # noqa: E402
from robots.config import ConfigError  # noqa: E402
from teleop.executors import LocalExecutor, RayExecutor, executor_problem  # noqa: E402
from teleop.report import save_figure  # noqa: E402
from teleop.scenario import parse_override  # noqa: E402
from teleop.session import (  # noqa: E402
    RunRequest,
    check_out_dir,
    prepare,
    run_in_scratch,
    run_scenario,
    write_run_outputs,
)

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
    """What `teleop study` was asked to do.

    Attributes:
        overrides: `--set KEY=VALUE` texts applied to every run; a VALUE with commas at its
            top level (``clock.latency_ms=0,50,100``) is a sweep (`sweep_points`).
        jobs: Runs at once: 1 runs them one after the other in this process; more starts
            each as a `teleop run` process of its own (same seeds, same results but for
            wall-clock timings such as the estimate latency).
        in_process: Each run's estimator in the loop's process instead of its own zenoh
            service (`RunRequest.in_process`).
        executor: "local" (this host: `jobs`) or "ray": each run a Ray task on the cluster at
            `ray_address` (None: a Ray instance of this process), its outputs written here
            (`teleop.executors`, docs/scaling.md).
        ray_address: The Ray cluster's HOST:PORT; only with executor "ray".
    """

    scenarios: list[str]
    estimators: list[str]
    seeds: int
    out: Path
    models: dict[str, str]
    overrides: list[str]
    progress: bool = True
    jobs: int = 1
    in_process: bool = False
    executor: str = "local"
    ray_address: str | None = None


# --- sweeps -----------------------------------------------------------------------------------

#: Characters a sweep tag keeps; any other becomes "_" (the tag names a folder).
_TAG_UNSAFE = re.compile(r"[^A-Za-z0-9._=,+-]")
#: Tags longer than this are cut and end in a hash of the whole (file names stop at 255 bytes).
_TAG_MAX = 120


def split_top_level(raw: str) -> list[str]:
    """`raw` split at its commas outside brackets, braces and TOML strings, each part
    stripped: ``0,50,100`` -> 3 parts, ``[0.5,0,0.1]`` and ``"a,b"`` -> 1."""
    parts, depth, start, quote, i = [], 0, 0, "", 0
    while i < len(raw):
        ch = raw[i]
        if quote:
            if ch == "\\" and quote == '"':
                i += 1  # an escaped character: a \" does not end the string
            elif ch == quote:
                quote = ""
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth = max(0, depth - 1)
        elif ch == "," and depth == 0:
            parts.append(raw[start:i].strip())
            start = i + 1
        i += 1
    parts.append(raw[start:].strip())
    return parts


def _key(text: str) -> str:
    return ".".join(p.strip() for p in text.strip().split("."))


def _json_value(value: Any) -> Any:
    """A parsed --set value as study.json can hold it (a TOML date as its text)."""
    if isinstance(value, dict):
        return {str(k): _json_value(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_value(v) for v in value]
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return str(value)


def _label(value: Any, raw: str) -> str:
    """How a swept value reads in a tag, a table and a legend: a string without its quotes,
    anything else as written."""
    return value if isinstance(value, str) else raw


@dataclass(frozen=True)
class SweepPoint:
    """One combination of the swept values: a cell of its own in every scenario x estimator.

    Attributes:
        overrides: The study's --set texts with each sweep replaced by its value here, in the
            order given (so a later --set still wins over an earlier one).
        values: Swept key -> its value here (parsed; what study.json rows carry).
        labels: Swept key -> its value as text (`_label`).
        tag: The folder of its runs, ``key=value,key=value`` with unsafe characters as "_";
            "" when nothing is swept (runs then lie where they always have).
    """

    overrides: tuple[str, ...]
    values: dict[str, Any] = field(default_factory=dict)
    labels: dict[str, str] = field(default_factory=dict)
    tag: str = ""


def sweep_axes(overrides: list[str]) -> dict[str, list[str]]:
    """Swept key -> its values as written (in --set order); {} when nothing is swept.

    Raises:
        ConfigError: A sweep with an empty value (``1,,2``, ``1,``), one value twice, or a
            swept key that is also set by another --set.
    """
    axes: dict[str, list[str]] = {}
    keys: list[str] = []
    for text in overrides:
        key, sep, raw = text.partition("=")
        if not sep or not key.strip():
            continue  # not KEY=VALUE: the scenario loader says so, as for a run
        k = _key(key)
        keys.append(k)
        values = split_top_level(raw)
        if len(values) < 2:
            continue
        if "" in values:
            raise ConfigError(
                "--set", k, f"the sweep {raw.strip()!r} has an empty value (a comma too many)"
            )
        twice = sorted({v for v in values if values.count(v) > 1})
        if twice:
            raise ConfigError("--set", k, f"the sweep {raw.strip()!r} names {twice[0]} twice")
        axes[k] = values
    for k in axes:
        if keys.count(k) > 1:
            raise ConfigError("--set", k, "is swept and set again by another --set: give it once")
    return axes


def _tag(labels: dict[str, str]) -> str:
    tag = _TAG_UNSAFE.sub("_", ",".join(f"{k}={v}" for k, v in labels.items()))
    if len(tag) > _TAG_MAX:
        tag = tag[: _TAG_MAX - 9] + "-" + hashlib.sha1(tag.encode()).hexdigest()[:8]
    return tag


def sweep_points(overrides: list[str]) -> list[SweepPoint]:
    """Every combination of the swept values (the cross product, the first swept key
    slowest), or one point with `overrides` as they are when nothing is swept.

    Raises:
        ConfigError: As `sweep_axes`; a swept value that is not TOML (naming its key); two
            combinations whose tags are one folder name.
    """
    axes = sweep_axes(overrides)
    if not axes:
        return [SweepPoint(tuple(overrides))]
    parsed: dict[str, list[tuple[str, Any]]] = {}
    for k, values in axes.items():
        parsed[k] = [(raw, parse_override(f"{k}={raw}", "--set")[1]) for raw in values]
    points: list[SweepPoint] = []
    for combo in itertools.product(*parsed.values()):
        chosen = dict(zip(axes, combo, strict=True))
        texts = []
        for text in overrides:
            key, sep, _ = text.partition("=")
            k = _key(key) if sep else ""
            texts.append(f"{k}={chosen[k][0]}" if k in chosen else text)
        labels = {k: _label(v, raw) for k, (raw, v) in chosen.items()}
        points.append(
            SweepPoint(
                tuple(texts),
                {k: _json_value(v) for k, (_, v) in chosen.items()},
                labels,
                _tag(labels),
            )
        )
    seen: dict[str, SweepPoint] = {}
    for p in points:
        other = seen.setdefault(p.tag, p)
        if other is not p:
            raise ConfigError(
                "--set",
                ", ".join(axes),
                f"{other.labels} and {p.labels} would run into one folder ({p.tag}): make "
                "the values differ in letters or digits",
            )
    return points


# --- the grid -----------------------------------------------------------------------------------


def _stat(values: list[Any]) -> dict[str, Any]:
    nums = [
        float(v)
        for v in values
        if isinstance(v, int | float) and v is not None and math.isfinite(float(v))
    ]
    if not nums:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(np.mean(nums)), "std": float(np.std(nums)), "n": len(nums)}


def run_request(
    req: StudyRequest, scenario: str, estimator: str, seed: int, point: SweepPoint | None = None
) -> RunRequest:
    """The `teleop run` of one cell and seed, into OUT/runs/<scenario>/<estimator>/seed<k>
    (OUT/runs/<scenario>/<estimator>/<point.tag>/seed<k> for a point of a sweep)."""
    folder = req.out / "runs" / Path(scenario).stem / estimator
    if point is not None and point.tag:
        folder = folder / point.tag
    return RunRequest(
        scenario=scenario,
        out=folder / f"seed{seed}",
        estimator=estimator,
        model=req.models.get(estimator),
        seed=seed,
        overrides=list(req.overrides if point is None else point.overrides),
        progress=req.progress,
        in_process=req.in_process,
    )


def check_study(req: StudyRequest) -> None:
    """Check every run of the grid as far as that is possible without running it (each
    scenario with the overrides of every sweep point, estimator name, model file, output
    folder: see `teleop.session.prepare`), so a bad cell stops the study before its first run.

    Raises:
        ConfigError: Also for two scenarios of one file stem or an estimator named twice
            (runs, rows and study.json are keyed by them), a bad sweep (`sweep_points`) and
            jobs below 1.
        FileNotFoundError, UnknownEstimatorError: as `prepare` does.
    """
    if req.jobs < 1:
        raise ConfigError("--jobs", str(req.jobs), "must be at least 1")
    why = executor_problem(req.executor, req.ray_address, req.jobs, "--jobs")
    if why is not None:
        raise ConfigError("--executor", req.executor, why)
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
    points = sweep_points(req.overrides)
    for scenario in req.scenarios:
        for est in req.estimators:
            for point in points:
                for seed in range(req.seeds):
                    prepare(run_request(req, scenario, est, seed, point), say=False)  # runs say it


#: What a study writes into OUT when it has run every cell (removed when one starts), besides
#: the delay figures of a latency sweep (DELAY_FIGURES).
STUDY_OUTPUTS = ("study.json", "study.md", "study_nrmse.png", "study_energy.png")
#: The delay figures' names (`plot_delay`), one per scenario.
DELAY_FIGURES = "study_delay_*.png"
#: The swept key that makes a study draw its delay figures.
DELAY_KEY = "clock.latency_ms"


def _clear_summary(out: Path) -> None:
    for name in STUDY_OUTPUTS:
        (out / name).unlink(missing_ok=True)
    if out.is_dir():
        for path in out.glob(DELAY_FIGURES):
            path.unlink(missing_ok=True)


class StudyRunError(RuntimeError):
    """A run started as its own `teleop run` process (jobs > 1) failed; `exit_code` is its."""

    def __init__(self, message: str, exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = exit_code


#: [s] How long the `teleop run` processes of a stopped study get to unwind after SIGTERM.
STOP_WAIT_S = 10.0
#: [s] How often the study looks at its `teleop run` processes.
_POLL_S = 0.05
#: `teleop run`'s exit code for a run that finished with the estimator lost (report written).
_EXIT_ESTIMATOR_LOST = 3


def run_argv(rr: RunRequest) -> list[str]:
    """The `teleop run` command line of `rr` (what a study with jobs > 1 starts)."""
    argv = [sys.executable, "-m", "teleop.cli", "run", str(rr.scenario), f"--out={rr.out}"]
    if rr.estimator:
        argv.append(f"--estimator={rr.estimator}")
    if rr.model:
        argv.append(f"--model={rr.model}")
    if rr.seed is not None:
        argv.append(f"--seed={rr.seed}")
    argv += [f"--set={text}" for text in rr.overrides]
    if rr.in_process:
        argv.append("--in-process")
    return [*argv, "--quiet"]  # its bar would garble the study's and the other runs'


def _finished(rr: RunRequest, code: int, log: IO[bytes]) -> dict[str, Any]:
    """The report of a `teleop run` process that exited with `code`, its output in `log`."""
    log.seek(0)
    text = log.read().decode(errors="replace")
    if code in (0, _EXIT_ESTIMATOR_LOST):
        for line in text.splitlines():  # its notes, as a run in this process prints them
            if line.startswith("teleop: "):
                tqdm.write(line, file=sys.stderr)
        report: dict[str, Any] = json.loads((rr.out / "report.json").read_text())
        return report
    how = f"killed by {signal.Signals(-code).name}" if code < 0 else f"exit code {code}"
    tail = "\n".join(text.splitlines()[-20:])
    raise StudyRunError(f"the run into {rr.out} failed ({how}); its output ends:\n{tail}", code)


def _stop(live: dict[int, tuple[subprocess.Popen[bytes], IO[bytes]]]) -> None:
    """SIGTERM the `teleop run` processes still running (each leaves no partial output and
    closes its estimator), then SIGKILL those still there after STOP_WAIT_S."""
    procs = [p for p, _ in live.values() if p.poll() is None]
    try:
        for p in procs:
            p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + STOP_WAIT_S
        for p in procs:
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
    finally:  # also after a second Ctrl-C
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        for _, log in live.values():
            log.close()


def _run_parallel(
    jobs: int, runs: list[RunRequest], started: Callable[[int], None], bar: tqdm[Any]
) -> list[dict[str, Any]]:
    """Run `runs` as `teleop run` processes, `jobs` at once; their reports in `runs`' order.
    An error, Ctrl-C or SIGTERM stops the others (`_stop`) before it propagates."""
    reports: list[dict[str, Any] | None] = [None] * len(runs)
    todo = collections.deque(range(len(runs)))
    live: dict[int, tuple[subprocess.Popen[bytes], IO[bytes]]] = {}
    try:
        while todo or live:
            while todo and len(live) < jobs:
                i = todo.popleft()
                started(i)
                log: IO[bytes] = tempfile.TemporaryFile()
                try:
                    proc = subprocess.Popen(
                        run_argv(runs[i]), stdin=subprocess.DEVNULL, stdout=log, stderr=log
                    )
                except BaseException:
                    log.close()
                    raise
                live[i] = (proc, log)
            time.sleep(_POLL_S)
            for i, (proc, out) in list(live.items()):
                code = proc.poll()
                if code is None:
                    continue
                del live[i]
                try:
                    reports[i] = _finished(runs[i], code, out)
                finally:
                    out.close()
                bar.update()
    finally:
        _stop(live)
    return [r for r in reports if r is not None]


def _run_on_ray(
    ray: RayExecutor, runs: list[RunRequest], labels: list[str], bar: tqdm[Any]
) -> list[dict[str, Any]]:
    """Run `runs` as Ray tasks (each its own `run_scenario` on its node, so its own estimator
    service there), writing each run's outputs into its folder here as it finishes; their
    reports in `runs`' order.

    Raises:
        TaskFailedError: Runs that failed twice, once every other run has finished (those
            are written, study.json is not).
    """
    quiet = [dataclasses.replace(rr, progress=False) for rr in runs]
    reports: list[dict[str, Any]] = [{} for _ in runs]
    results = ray.run(run_in_scratch, quiet, labels)
    with contextlib.closing(results):
        for k, (i, outputs) in enumerate(results, start=1):
            write_run_outputs(runs[i].out, outputs)
            reports[i] = outputs.report
            tqdm.write(f"[{k}/{len(runs)}] {labels[i]} (ran on {outputs.host})", file=sys.stdout)
            sys.stdout.flush()
            bar.update()
    return reports


def _cell(reports: list[dict[str, Any]], runs: list[RunRequest]) -> dict[str, Any]:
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
    cell["runs"] = [str(rr.out) for rr in runs]
    return cell


def run_study(req: StudyRequest) -> dict[str, Any]:
    """Check the grid (`check_study`), run it (`req.jobs` runs at once, or as Ray tasks with
    executor "ray") and write study.json, study.md and plots; returns the study dict.

    study.json holds `rows` (one per scenario x estimator x sweep point: `scenario`,
    `estimator`, `sweep` (swept key -> value, {} without a sweep), `tag` and the cell) and
    `results`, the same cells nested as scenario -> estimator -> cell, with a sweep
    scenario -> estimator -> tag -> cell.
    """
    check_study(req)
    with contextlib.ExitStack() as stack:
        ray = stack.enter_context(_ray_executor(req)) if req.executor == "ray" else None
        return _run_grid(req, ray)


def _ray_executor(req: StudyRequest) -> RayExecutor:
    """The study's Ray executor, connected (so a cluster that cannot run it stops the study
    before anything is written); its tasks read the scenario and model files.

    Raises:
        ExecutorError: As `RayExecutor.connect`.
    """
    models = [req.models[e] for e in req.estimators if e in req.models]
    ex = RayExecutor(req.ray_address, sorted({*req.scenarios, *models}))
    ex.connect()
    return ex


def _run_grid(req: StudyRequest, ray: RayExecutor | None) -> dict[str, Any]:
    """`run_study` once the grid is checked: on `ray` when given, else locally."""
    points = sweep_points(req.overrides)
    axes = sweep_axes(req.overrides)
    # an earlier study's summary would describe runs this one overwrites: gone until the end
    _clear_summary(req.out)
    grid = [
        (scenario, est, point)
        for scenario in req.scenarios
        for est in req.estimators
        for point in points
    ]
    runs = [
        run_request(req, scenario, est, seed, point)
        for scenario, est, point in grid
        for seed in range(req.seeds)
    ]
    t0 = time.perf_counter()
    bar = tqdm(
        total=len(runs),
        desc="study",
        unit="run",
        disable=not req.progress,
        file=sys.stderr,
        dynamic_ncols=True,
    )

    def where(i: int) -> str:
        scenario, est, point = grid[i // req.seeds]
        cell = " / ".join([Path(scenario).stem, est, *([point.tag] if point.tag else [])])
        return f"{cell} / seed {i % req.seeds}"

    labels = [where(i) for i in range(len(runs))]

    def started(i: int) -> None:
        tqdm.write(f"[{i + 1}/{len(runs)}] {labels[i]}", file=sys.stdout)
        sys.stdout.flush()

    try:
        if ray is not None:
            reports = _run_on_ray(ray, runs, labels, bar)
        elif req.jobs == 1:
            reports = []
            for _, report in LocalExecutor().run(run_scenario, runs, labels, started):
                reports.append(report)
                bar.update()
        else:
            reports = _run_parallel(req.jobs, runs, started, bar)
    finally:
        bar.close()
    results: dict[str, dict[str, Any]] = {}
    rows: list[dict[str, Any]] = []
    for g, (scenario, est, point) in enumerate(grid):
        span = slice(g * req.seeds, (g + 1) * req.seeds)
        cell = _cell(reports[span], runs[span])
        name = Path(scenario).stem
        by_est = results.setdefault(name, {})
        if point.tag:
            by_est.setdefault(est, {})[point.tag] = cell
        else:
            by_est[est] = cell
        rows.append(
            {"scenario": name, "estimator": est, "sweep": point.values, "tag": point.tag, **cell}
        )
    sweep = {k: _axis_values(k, raws) for k, raws in axes.items()}
    study: dict[str, Any] = {
        "scenarios": [Path(s).stem for s in req.scenarios],
        "estimators": req.estimators,
        "seeds": req.seeds,
        "models": req.models,
        "overrides": req.overrides,
        "sweep": sweep,
        "in_process": req.in_process,
        "wall_s": time.perf_counter() - t0,
        "results": results,
        "rows": rows,
    }
    req.out.mkdir(parents=True, exist_ok=True)
    try:  # study.json last and whole: a folder with one holds the whole summary
        plot_study(study, req.out)
        if DELAY_KEY in sweep:
            plot_delay(study, req.out)
        (req.out / "study.md").write_text(study_markdown(study))
        text = json.dumps(study, indent=2) + "\n"
        atomic_write(req.out / "study.json", lambda tmp: tmp.write_text(text))
    except BaseException:  # an error, Ctrl-C or SIGTERM: no summary without its plots
        _clear_summary(req.out)
        raise
    return study


def _axis_values(key: str, raws: list[str]) -> list[Any]:
    """The values of swept `key` (as study.json holds them), in the order given."""
    return [_json_value(parse_override(f"{key}={raw}", "--set")[1]) for raw in raws]


def value_text(value: Any) -> str:
    """A swept value as a table, a title and a legend show it: a string as it is, anything
    else as JSON (``50``, ``true``, ``[0.5, 0, 0.1]``); also what tells two values apart
    (1, true and "1" are three)."""
    return value if isinstance(value, str) else json.dumps(value)


def _fmt(cell: dict[str, Any], key: str, scale: float = 1.0, digits: int = 3) -> str:
    if key == "passive":
        c = cell[key]
        return f"{c['fraction'] * 100:.0f} %"
    c = cell[key]
    if c["mean"] is None:
        return "n/a"
    m, s = c["mean"] * scale, c["std"] * scale
    return f"{m:.{digits}f} ± {s:.{digits}f}" if c["n"] > 1 else f"{m:.{digits}f}"


def study_rows(study: dict[str, Any]) -> list[dict[str, Any]]:
    """The study's rows (`run_study`), also of a study dict that has `results` only (one
    without a sweep, as written before rows were)."""
    if "rows" in study:
        rows: list[dict[str, Any]] = study["rows"]
        return rows
    return [
        {"scenario": scen, "estimator": est, "sweep": {}, "tag": "", **cell}
        for scen, by_est in study["results"].items()
        for est, cell in by_est.items()
    ]


def study_markdown(study: dict[str, Any]) -> str:
    """The study table (mean ± std over seeds) as Markdown; a sweep's keys are columns after
    the estimator's."""
    swept = list(study.get("sweep") or {})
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
    if swept:
        lines += [f"Swept: {', '.join(f'`{k}`' for k in swept)} (every combination).", ""]
    head = (
        "| scenario | estimator | "
        + "".join(f"{k} | " for k in swept)
        + "force NRMSE | force PCC | lag [ms] | position RMSE [mm] | "
        "passive | min E [mJ] | oscillation | PC active | latency p50 [ms] | "
        "peak F_e [N] |"
    )
    lines += [head, "|" + "---|" * (12 + len(swept))]
    for row in study_rows(study):
        values = "".join(f"{value_text(row['sweep'][k])} | " for k in swept)
        lines.append(
            f"| {row['scenario']} | {row['estimator']} | {values}{_fmt(row, 'force_nrmse')} | "
            f"{_fmt(row, 'force_pcc')} | "
            f"{_fmt(row, 'lag_ms', digits=0)} | "
            f"{_fmt(row, 'position_rmse_m', 1e3, 2)} | {_fmt(row, 'passive')} | "
            f"{_fmt(row, 'min_energy_J', 1e3, 2)} | {_fmt(row, 'oscillation_index')} | "
            f"{_fmt(row, 'pc_active_fraction', 100.0, 1)} % | "
            f"{_fmt(row, 'estimate_latency_p50_ms', digits=2)} | "
            f"{_fmt(row, 'peak_force_N', digits=2)} |"
        )
    lines += ["", f"Wall time of the study: {study['wall_s']:.0f} s.", ""]
    return "\n".join(lines)


def _short_keys(keys: list[str]) -> dict[str, str]:
    """Each dotted key by its last part (``clock.latency_ms`` -> ``latency_ms``) where that
    names one key only, else whole."""
    last = [k.rsplit(".", 1)[-1] for k in keys]
    return {k: s if last.count(s) == 1 else k for k, s in zip(keys, last, strict=True)}


def _bar_panels(study: dict[str, Any]) -> list[tuple[str | None, list[str], list[dict[str, Any]]]]:
    """(title, group labels, per group estimator -> cell) of the bar charts: one panel with a
    group per scenario, or with a sweep a panel per scenario with a group per sweep point."""
    swept = list(study.get("sweep") or {})
    if not swept:
        scen = list(study["results"])
        return [(None, scen, [study["results"][s] for s in scen])]
    short = _short_keys(swept)
    panels: dict[str, tuple[list[str], dict[str, dict[str, Any]]]] = {}
    for row in study_rows(study):
        labels, groups = panels.setdefault(row["scenario"], ([], {}))
        if row["tag"] not in groups:
            labels.append("\n".join(f"{short[k]}={value_text(row['sweep'][k])}" for k in swept))
            groups[row["tag"]] = {}
        groups[row["tag"]][row["estimator"]] = row
    return [(scen, labels, list(groups.values())) for scen, (labels, groups) in panels.items()]


def plot_study(study: dict[str, Any], out: Path) -> None:
    """Bar charts of force NRMSE and minimum energy per scenario and estimator (with a sweep:
    a panel per scenario, a group of bars per sweep point)."""
    ests = study["estimators"]
    panels = _bar_panels(study)
    n_groups = max(len(labels) for _, labels, _ in panels)
    swept = bool(study.get("sweep"))
    for key, label, scale, fname in (
        ("force_nrmse", "force NRMSE (zero feedback = 1)", 1.0, "study_nrmse.png"),
        ("min_energy_J", "minimum energy E(n) [mJ]", 1e3, "study_energy.png"),
    ):
        width = min(24.0, max(6, 1.6 * n_groups * max(1, len(ests)) / 3))
        height = 4 if not swept else 1.0 + 3.2 * len(panels)
        fig, axs = plt.subplots(len(panels), 1, figsize=(width, height), squeeze=False)
        for ax, (title, groups, cells) in zip(axs[:, 0], panels, strict=True):
            w = 0.8 / max(1, len(ests))
            x = np.arange(len(groups))
            for i, est in enumerate(ests):
                m = [c[est][key]["mean"] for c in cells]
                sd = [c[est][key]["std"] for c in cells]
                mv = np.array([np.nan if v is None else v * scale for v in m])
                sv = np.array([0.0 if v is None else v * scale for v in sd])
                xs = x + (i - (len(ests) - 1) / 2) * w
                ax.bar(xs, mv, w, yerr=sv, label=est, capsize=2, color=f"C{i % 10}")
                for xi in xs[np.isnan(mv)]:  # undefined (no contact: no NRMSE), not zero
                    ax.text(xi, 0.0, "n/a", ha="center", va="bottom", fontsize=7, rotation=90)
            ax.set_xticks(x, groups, fontsize=8 if swept else None)
            ax.set_xlim(-0.5, len(groups) - 0.5)  # all-undefined scenarios keep their room
            ax.set_ylabel(label)
            ax.grid(axis="y", alpha=0.3)
            # Outside the axes: inside, "best" still covered bars of a six-estimator study.
            ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
            ax.set_title(f"closed-loop study: {label}" if title is None else f"{title}: {label}")
        fig.tight_layout()
        save_figure(fig, out / fname)


#: Swept key whose values are the delay figures' columns, when it is swept.
DELAY_COLUMN_KEY = "feedback.passivity.mode"
#: [mJ] The dashed line of the delay figures' energy row: ε's floor (docs/metrics.md).
DELAY_EPSILON_MJ = 1.0


def _same(a: Any, b: Any) -> bool:
    return bool(json.dumps(a) == json.dumps(b))  # 1, true and "1" differ


def _delay_layout(study: dict[str, Any]) -> tuple[str | None, list[str], list[tuple[Any, ...]]]:
    """(column key or None, the other swept keys, their combinations) of the delay figures:
    the columns are DELAY_COLUMN_KEY's values, else the first other swept key's; the keys
    left over each make a line style."""
    others = [k for k in study["sweep"] if k != DELAY_KEY]
    col = DELAY_COLUMN_KEY if DELAY_COLUMN_KEY in others else (others[0] if others else None)
    rest = [k for k in others if k != col]
    return col, rest, list(itertools.product(*(study["sweep"][k] for k in rest)))


def _delay_points(
    rows: list[dict[str, Any]], scen: str, est: str, where: dict[str, Any]
) -> list[dict[str, Any]]:
    """The rows of `scen` and `est` whose sweep has the values `where` gives, by latency."""
    pts = [
        row
        for row in rows
        if row["scenario"] == scen
        and row["estimator"] == est
        and all(_same(row["sweep"][k], v) for k, v in where.items())
        and isinstance(row["sweep"][DELAY_KEY], int | float)
    ]
    return sorted(pts, key=lambda row: float(row["sweep"][DELAY_KEY]))


def _mean_std(pts: list[dict[str, Any]], key: str, scale: float) -> tuple[Any, Any]:
    m = [np.nan if p[key]["mean"] is None else p[key]["mean"] * scale for p in pts]
    s = [0.0 if p[key]["std"] is None else p[key]["std"] * scale for p in pts]
    return np.array(m, dtype=float), np.array(s, dtype=float)


def plot_delay(study: dict[str, Any], out: Path) -> list[Path]:
    """One figure per scenario, OUT/study_delay_<scenario>.png, of a sweep over
    `clock.latency_ms`: minimum energy [mJ] (top, dashed at −1 mJ) and force NRMSE (bottom)
    against the latency, a column per value of DELAY_COLUMN_KEY (or of the other swept key,
    or one column), a line per estimator (one colour each throughout; a swept key beyond
    those: a line style per value), mean over seeds (± std shaded); returns the paths.
    """
    col, rest, combos = _delay_layout(study)
    cols: list[Any] = study["sweep"][col] if col else [None]
    short = _short_keys(list(study["sweep"]))
    ests = study["estimators"]
    seeds = study.get("seeds", 1)
    styles, markers = ("-", "--", ":", "-."), "osD^v<>p*h"
    rows = study_rows(study)
    written = []
    for scen in study["scenarios"]:
        fig, axs = plt.subplots(
            2,
            len(cols),
            figsize=(1.5 + 3.6 * len(cols), 6.6),
            sharex=True,
            sharey="row",
            squeeze=False,
            layout="constrained",
        )
        energy: list[float] = []
        xs: set[float] = set()
        for c, cv in enumerate(cols):
            for r, (key, scale) in enumerate((("min_energy_J", 1e3), ("force_nrmse", 1.0))):
                ax = axs[r][c]
                for (i, est), (j, combo) in itertools.product(enumerate(ests), enumerate(combos)):
                    where = dict(zip(rest, combo, strict=True))
                    if col is not None:
                        where[col] = cv
                    pts = _delay_points(rows, scen, est, where)
                    x = np.array([float(p["sweep"][DELAY_KEY]) for p in pts])
                    m, s = _mean_std(pts, key, scale)
                    xs.update(x.tolist())
                    if r == 0:
                        energy += [v for v in np.concatenate([m - s, m + s]) if np.isfinite(v)]
                    extra = ", ".join(
                        f"{short[k]}={value_text(v)}" for k, v in zip(rest, combo, strict=True)
                    )
                    ax.plot(
                        x,
                        m,
                        color=f"C{i % 10}",
                        ls=styles[j % len(styles)],
                        marker=markers[i % len(markers)],
                        ms=4,
                        lw=1.5,
                        label=f"{est} ({extra})" if extra else est,
                    )
                    if pts and max(p[key]["n"] for p in pts) > 1:
                        ax.fill_between(x, m - s, m + s, color=f"C{i % 10}", alpha=0.12, lw=0)
                if r == 0:
                    ax.axhline(
                        -DELAY_EPSILON_MJ,
                        color="k",
                        ls="--",
                        lw=1,
                        label=f"−{DELAY_EPSILON_MJ:g} mJ (ε's floor)",
                    )
                else:
                    ax.axhline(1.0, color="0.5", ls=":", lw=1, label="NRMSE 1: no feedback")
                    ax.set_xlabel("injected latency clock.latency_ms [ms]")
                what = "min energy E(n)" if r == 0 else "force NRMSE"
                ax.set_title(what if col is None else f"{what}, {short[col]} = {value_text(cv)}")
                ax.grid(alpha=0.3)
            axs[0][c].tick_params(labelbottom=True)
        if energy and max(abs(v) for v in energy) > 20 * DELAY_EPSILON_MJ:
            # an unstable run's −1 J would flatten the passive ones onto 0
            for ax in axs[0]:
                ax.set_yscale("symlog", linthresh=DELAY_EPSILON_MJ)
            axs[0][0].set_ylabel("min energy E(n) [mJ] (symlog)")
        else:
            axs[0][0].set_ylabel("min energy E(n) [mJ]")
        if xs:
            for ax in axs[1]:
                ax.set_xticks(sorted(xs))
        axs[1][0].set_ylabel("force NRMSE (zero feedback = 1)")
        spread = " ± std" if seeds > 1 else ""
        fig.suptitle(f"{scen}: delay sweep, mean over {seeds} seed(s){spread}")
        handles, labels = axs[0][0].get_legend_handles_labels()
        h2, l2 = axs[1][0].get_legend_handles_labels()
        fig.legend([*handles, h2[-1]], [*labels, l2[-1]], loc="outside right upper", fontsize=8)
        path = out / f"study_delay_{scen}.png"
        save_figure(fig, path)
        written.append(path)
    return written

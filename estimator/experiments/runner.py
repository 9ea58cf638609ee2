"""`run_experiments`: the paper's experiments (§5) trained, evaluated and written as a report.

What is trained, into ``<work>/models/`` (each a normal `estimator train` model):

- one compact CNN (stage 1), shared by cases II and III, or a trained one reused;
- the LSTM-CIFG of the six cases I-A ... III-B (stage 2 only for II and III);
- case III-A with a vanilla LSTM and with a GRU cell (§5.3); the vanilla LSTM has the
  preset's peepholes as the LSTM-CIFG has (`TrainingPlan.with_cell`), the GRU none;
- the ARMAX baseline on the same split (§4.4);
- a REDUCED VGG16 case III-A (the paper's backbone on a CPU budget).

Then every model is scored on the test episodes (``test_dir``, else the held-out split) and on
the held-out split of the training directory; case III-A also under Gaussian noise on its
tool data (figure 12), with offline and real-time preprocessing on one push and one pull test
episode (table 6), and streamed through the registered estimator once to check the batch
path. Frames per second are timed on the streaming estimators. `results.json`, the figures
and `report.md` go to ``out_dir`` (`figures`, `report`).

Re-running with the same work directory resumes: finished models are loaded, not retrained
(``fresh=True`` retrains them).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from estimator.checks import check_out_dir
from estimator.data.episode_file import Episode, episode_info, list_episodes, read_episode
from estimator.evaluation.evaluate import (
    GROUPS,
    EpisodePrediction,
    group_metrics,
    observations,
    read_paper_tables,
)
from estimator.exceptions import ModelFileError
from estimator.experiments.config import BUDGETS, CASES, CELLS, ExperimentBudget, ExperimentOptions
from estimator.experiments.predictions import (
    PAPER_TOOL_COLUMNS,
    ModelRunner,
    episode_prediction,
    feature_variation,
    streaming_difference,
    tool_noise,
)
from estimator.experiments.synthetic import write_synthetic_episodes
from estimator.model_info import checkpoint_files, describe_model, run_dir_of
from estimator.registry import create
from estimator.resources import paper_tables as shipped_paper_tables
from estimator.signal_metrics import json_floats, pcc, rmse
from estimator.torch_device import check_device
from estimator.training.armax_fit import train_armax
from estimator.training.cnn_reuse import read_cnn_source
from estimator.training.options import TrainOptions
from estimator.training.trainer import train

Log = Callable[[str], None]
#: The noise experiment's smoothed-derivative variant: the weight of the causal exponential
#: average the positions get before their difference (`predictions.smoothed_velocity`).
NOISE_VELOCITY_SMOOTHING = 0.25


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


class TrainedModel(NamedTuple):
    """A model of the study and how it was trained.

    Attributes:
        key: Its name in the report ("III-A", "III-A gru", "armax", "vgg16 III-A", ...).
        path: The model files' stem.
        meta: Its training record (plan, label, history) or the ARMAX meta.
        wall_s: Wall time this run spent on it (0 when loaded from an earlier run).
    """

    key: str
    path: Path
    meta: dict[str, Any]
    wall_s: float


class Clock:
    """Wall time per part of the study, in order."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.parts: dict[str, float] = {}
        self._t = self.start

    def lap(self, part: str) -> float:
        """Seconds since the previous lap, recorded under `part` (added up if repeated)."""
        now = time.perf_counter()
        dt = now - self._t
        self._t = now
        self.parts[part] = self.parts.get(part, 0.0) + dt
        return dt

    @property
    def total_s(self) -> float:
        """Seconds since the clock was made."""
        return time.perf_counter() - self.start


def _model_meta(path: Path) -> dict[str, Any]:
    """An `estimator train` model's training record (label, plan, history) from its JSON."""
    meta = json.loads(path.with_name(path.name + ".json").read_text()).get("meta") or {}
    return dict(meta.get("training") or meta)


class Study:
    """One run of the experiments: trains what is missing, evaluates, returns results.json."""

    def __init__(self, opts: ExperimentOptions, log: Log = _stderr) -> None:
        self.opts = opts
        self.log = log
        budget = BUDGETS["quick" if opts.quick else "full"]
        self.budget: ExperimentBudget = budget.with_overrides(
            opts.lstm_epochs, opts.vgg16_iterations
        )
        self.work = Path(opts.work_dir)
        self.cache = self.work / "cache"
        self.clock = Clock()
        self.models: dict[str, TrainedModel] = {}
        self.data_dir, self.test_dir = self._data_dirs()
        if self.test_dir is not None:  # before an hour of training: the report scores both
            tasks = {episode_info(p).meta.task for p in list_episodes(self.test_dir)}
            if not {"push", "pull"} <= tasks:
                raise ValueError(
                    f"--test-data {self.test_dir}: needs push and pull episodes (the report "
                    f"scores both tasks); it has {', '.join(sorted(tasks)) or 'none'}"
                )
        self.test_episodes: tuple[str, ...] | None = None
        self.cnn_from: Path | None = None
        if opts.reuse_cnn is not None:
            source = read_cnn_source(opts.reuse_cnn)
            # the files' stem, whichever form was given (`train --reuse-cnn` takes them all)
            self.cnn_from = checkpoint_files(opts.reuse_cnn).config.with_suffix("")
            if source.data.get("dir") == str(self.data_dir.resolve()):
                self.test_episodes = tuple(source.data.get("heldout", []))
            if _is_rcnn_iii(self.cnn_from):  # a trained III model: scored too, as "shipped"
                shipped = TrainedModel("shipped", self.cnn_from, _model_meta(self.cnn_from), 0.0)
                self.models["shipped"] = shipped

    # ------------------------------------------------------------------------------ data

    def _data_dirs(self) -> tuple[Path, Path | None]:
        opts = self.opts
        if opts.data_dir is not None:
            return Path(opts.data_dir), (Path(opts.test_dir) if opts.test_dir else None)
        if not opts.quick:
            raise ValueError("data_dir: needed unless quick (which writes synthetic episodes)")
        root = self.work / "synthetic"
        train_dir, test_dir = root / "train", root / "test"
        if not list(train_dir.glob("*.h5")):
            # 8 training episodes (4 push, 4 pull) and 4 test ones from another seed.
            write_synthetic_episodes(train_dir, n_episodes=8, n_samples=120, seed=0)
        if not list(test_dir.glob("*.h5")):
            write_synthetic_episodes(test_dir, n_episodes=4, n_samples=120, seed=7, id_prefix="t")
        return train_dir, (Path(opts.test_dir) if opts.test_dir else test_dir)

    # ------------------------------------------------------------------------------ training

    def _options(self, key: str, **changes: Any) -> TrainOptions:
        b = self.budget
        base = TrainOptions(
            data_dir=self.data_dir,
            out=self.work / "models" / key.replace(" ", "_"),
            preset=b.preset,
            seed=self.opts.seed,
            test_episodes=self.test_episodes,
            cnn_epochs=b.cnn_epochs,
            lstm_epochs=b.lstm_epochs,
            cache_dir=self.cache,
            device=self.opts.device,
            preprocessing=b.train_preprocessing,  # type: ignore[arg-type]
            progress=False,
        )
        return dataclasses.replace(base, **changes)

    def _train(self, key: str, **changes: Any) -> TrainedModel:
        opts = self._options(key, **changes)
        t0 = time.perf_counter()
        resumable = (run_dir_of(opts.out) / "plan.json").is_file() and not self.opts.fresh
        result = None
        if resumable:
            try:
                result = train(dataclasses.replace(opts, resume=True))
            except ValueError as exc:
                self.log(f"  {key}: not resumable ({exc}); training afresh")
        if result is None:
            result = train(dataclasses.replace(opts, overwrite=True))
        wall = time.perf_counter() - t0
        model = TrainedModel(key, Path(opts.out), _model_meta(Path(opts.out)), wall)
        self.models[key] = model
        self.log(f"  trained {key} in {wall:.0f} s: {model.meta.get('label', '')}")
        return model

    def train_all(self) -> None:
        """Stage 1 once, stage 2 per case, loss and cell, ARMAX, the REDUCED VGG16."""
        self.log(f"experiments ({self.budget.name}): training into {self.work / 'models'}")
        if self.cnn_from is None:
            first = self._train("III-A")  # trains the shared CNN (stage 1) and its LSTM
            self.cnn_from = first.path
            self.clock.lap("stage 1 + III-A")
        for case, loss in CASES:
            key = f"{case}-{loss}"
            if key in self.models:
                continue
            reuse = self.cnn_from if case != "I" else None
            self._train(key, case=case, loss=loss, reuse_cnn=reuse)
        self.clock.lap("six cases (stage 2)")
        for cell in CELLS[1:]:  # the preset's peepholes in "lstm" as in "cifg"; "gru" has none
            self._train(f"III-A {cell}", case="III", loss="A", cell=cell, reuse_cnn=self.cnn_from)
        self.clock.lap("cells")
        armax_opts = self._options("armax", case="armax", overwrite=True)  # refitted each run
        t0 = time.perf_counter()
        path = train_armax(armax_opts)
        meta = json.loads(path.read_text()).get("meta") or {}
        self.models["armax"] = TrainedModel("armax", path, meta, time.perf_counter() - t0)
        self.clock.lap("armax")
        b = self.budget
        self._train(
            "vgg16 III-A",
            case="III",
            loss="A",
            backbone="vgg16",
            cnn_epochs=None,
            cnn_iterations=b.vgg16_cnn_iterations,
            lstm_epochs=b.vgg16_lstm_epochs,
            max_train_episodes=b.vgg16_max_train_episodes,
            max_heldout_episodes=b.vgg16_max_heldout_episodes,
        )
        self.clock.lap("vgg16 (reduced)")

    # ------------------------------------------------------------------------------ evaluation

    def _episodes(self, directory: Path, ids: Sequence[str] | None = None) -> list[Episode]:
        eps = [read_episode(p) for p in list_episodes(directory)]
        if ids is not None:
            wanted = set(ids)
            eps = [e for e in eps if e.meta.episode_id in wanted]
        return sorted(eps, key=lambda e: (e.meta.task, e.meta.episode_id))

    def evaluate_all(self) -> dict[str, Any]:
        """Scores, noise sweep, offline vs real time, streaming check, frames per second."""
        ref = ModelRunner(self.models["III-A"].path, self.cache, self.opts.device)
        scaling = ref.scaling  # one normalization for every model's metrics
        split = (ref.rcnn.meta.get("data") if ref.rcnn else None) or {}
        heldout = self._episodes(self.data_dir, split.get("heldout", []))
        test = self._episodes(self.test_dir) if self.test_dir else heldout
        subset = _per_task(test, self.budget.vgg16_test_per_task)
        runners = {
            k: (ref if k == "III-A" else ModelRunner(m.path, self.cache, self.opts.device))
            for k, m in self.models.items()
        }
        metrics: dict[str, Any] = {}
        kept: dict[str, list[EpisodePrediction]] = {}
        for key, runner in runners.items():
            vgg = key.startswith("vgg16")
            sets = {
                "test": subset if vgg else test,
                "heldout": self._episodes(self.data_dir, _heldout_ids(runner)) if vgg else heldout,
            }
            if not vgg:
                sets["test_subset"] = subset
            metrics[key] = {}
            for name, eps in sets.items():
                if name == "test_subset":
                    ids = {e.meta.episode_id for e in eps}
                    preds = [p for p in kept[key] if p.episode_id in ids]
                else:
                    preds = [episode_prediction(e, runner.predict(e), scaling) for e in eps]
                if name == "test":
                    kept[key] = preds
                metrics[key][name] = {g: _group(preds, g) for g in GROUPS}
            self.log(f"  scored {key}: test mean PCC {_mean_pcc(metrics[key]['test'])}")
        self.clock.lap("evaluation")
        noise = self._noise(runners, test, scaling)
        self.clock.lap("noise sweep")
        offline = self._offline_vs_realtime(ref, test, scaling)
        self.clock.lap("offline vs real time")
        check = {
            "episode": test[0].meta.episode_id,
            "max_abs_difference_normalized": streaming_difference(ref, test[0]),
        }
        fps = {
            "compact": self._fps(self.models["III-A"].path, test[0]),
            "vgg16": self._fps(self.models["vgg16 III-A"].path, test[0]),
        }
        variation = {
            "compact": feature_variation(ref, test),
            "vgg16": feature_variation(runners["vgg16 III-A"], subset),
        }
        self.clock.lap("streaming check + fps")
        return {
            "metrics": metrics,
            "noise": noise,
            "offline_vs_realtime": offline,
            "streaming_check": check,
            "fps": fps,
            "feature_variation": variation,
            "episodes": {
                "test": [e.meta.episode_id for e in test],
                "heldout": [e.meta.episode_id for e in heldout],
                "vgg16_test_subset": [e.meta.episode_id for e in subset],
                "test_dir": str(self.test_dir) if self.test_dir else None,
            },
            "_predictions": kept,  # for the figures; not written to JSON
        }

    def _noise(
        self, runners: dict[str, ModelRunner], test: list[Episode], scaling: Any
    ) -> dict[str, Any]:
        out: dict[str, Any] = {
            "sigmas": list(self.budget.noise_sigmas),
            "columns": list(PAPER_TOOL_COLUMNS),
            "velocity_smoothing": NOISE_VELOCITY_SMOOTHING,
            "models": {},  # velocity inputs from the noisy positions, as in use
            "smoothed": {},  # the same noise, velocities from smoothed positions
        }
        for key in ("III-A", "I-A", "armax"):
            variants: list[tuple[str, float | None]] = [("models", None)]
            loaded = runners[key].rcnn
            if loaded is not None and loaded.model.config.tool_velocity_gain > 0:
                variants.append(("smoothed", NOISE_VELOCITY_SMOOTHING))
            for name, alpha in variants:
                per_sigma = []
                for sigma in self.budget.noise_sigmas:
                    preds = []
                    for i, e in enumerate(test):
                        noise = tool_noise(e.n_samples, sigma, self.opts.seed, i)
                        estimate = runners[key].predict(
                            e, tool_noise=noise, velocity_smoothing=alpha
                        )
                        preds.append(episode_prediction(e, estimate, scaling))
                    per_sigma.append({g: _group(preds, g) for g in ("push", "pull")})
                out[name][key] = per_sigma
        return out

    def _offline_vs_realtime(
        self, runner: ModelRunner, test: list[Episode], scaling: Any
    ) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for task in ("push", "pull"):
            ep = next((e for e in test if e.meta.task == task), None)
            if ep is None:
                continue
            y = scaling.normalize_wrench(ep.wrench)
            row: dict[str, Any] = {"episode": ep.meta.episode_id}
            for mode in ("offline", "realtime"):
                yh = scaling.normalize_wrench(runner.predict(ep, mode=mode))  # type: ignore[arg-type]
                row[mode] = {"pcc": json_floats(pcc(y, yh)), "rmse": json_floats(rmse(y, yh))}
            off, rt = row["offline"], row["realtime"]
            row["rel_error_pct"] = {  # positive: real time is worse (the paper's table 6)
                "pcc": relative_error_pct(off["pcc"], rt["pcc"], higher_is_better=True),
                "rmse": relative_error_pct(off["rmse"], rt["rmse"], higher_is_better=False),
            }
            out[task] = row
        return out

    def _fps(self, path: Path, episode: Episode, warmup: int = 2) -> dict[str, Any]:
        estimator = create("rcnn", model=str(path), device=self.opts.device)
        estimator.reset()
        n = self.budget.fps_frames
        times = []
        for k, obs in enumerate(observations(episode, True)):
            if k >= n + warmup:
                break
            t0 = time.perf_counter()
            estimator.update(obs)
            if k >= warmup:
                times.append(time.perf_counter() - t0)
        total = sum(times)
        return {
            "frames": len(times),
            "frames_per_s": len(times) / total if total > 0 else None,
            "ms_per_frame_median": 1e3 * float(np.median(times)) if times else None,
            "torch_threads": torch.get_num_threads(),
        }

    # ------------------------------------------------------------------------------ all

    def run(self) -> dict[str, Any]:
        """Train, evaluate, return the results document (with "_predictions" for figures)."""
        self.train_all()
        evaluation = self.evaluate_all()
        doc: dict[str, Any] = {
            "command": self.opts.command,
            "budget": self.budget.to_dict(),
            "data": _describe_data(self.data_dir, self.test_dir),
            "reuse_cnn": str(self.opts.reuse_cnn) if self.opts.reuse_cnn else None,
            "models": {
                k: {
                    "path": str(m.path),
                    "label": m.meta.get("label", ""),
                    "plan": m.meta.get("plan"),
                    "history": m.meta.get("history"),
                    "cnn_reused_from": m.meta.get("cnn_reused_from"),
                    "order_search": m.meta.get("order_search"),  # ARMAX only
                    "wall_s": round(m.wall_s, 1),
                }
                for k, m in self.models.items()
            },
            **evaluation,
            "code": _code_state(),
            "machine": {
                "python": platform.python_version(),
                "torch": torch.__version__,
                "torch_threads": torch.get_num_threads(),
                "cpus": os.cpu_count(),
                "load_average": list(os.getloadavg()),
            },
        }
        doc["timings_s"] = {k: round(v, 1) for k, v in self.clock.parts.items()}
        return doc


def _code_state() -> dict[str, Any]:
    """The repository's commit and its modified tracked files (read-only git), if any."""
    repo = Path(__file__).resolve().parents[2]

    def git(*args: str) -> str:
        done = subprocess.run(
            ["git", "-C", str(repo), *args], capture_output=True, text=True, timeout=20
        )
        return done.stdout if done.returncode == 0 else ""

    try:
        commit = git("rev-parse", "--short", "HEAD").strip()
        status = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return {}
    modified = sorted(line[3:] for line in status.splitlines() if line[3:])
    return {"commit": commit or None, "modified": modified}


def _per_task(episodes: list[Episode], n: int) -> list[Episode]:
    out = []
    for task in ("push", "pull"):
        out += [e for e in episodes if e.meta.task == task][:n]
    return out


def _heldout_ids(runner: ModelRunner) -> list[str]:
    return list(runner.info.heldout)


def _is_rcnn_iii(path: Path) -> bool:
    try:
        info = describe_model(path)
    except ModelFileError:  # e.g. a run's bare CNN checkpoint: nothing to score
        return False
    return info.kind == "rcnn" and info.case == "III"


def _group(preds: list[EpisodePrediction], group: str) -> dict[str, Any]:
    return group_metrics([p for p in preds if group == "all" or p.task == group])


def _mean_pcc(m: dict[str, Any]) -> str:
    v = m.get("all", {}).get("pcc_mean")
    return "n/a" if v is None else f"{v:.3f}"


def relative_error_pct(
    offline: Sequence[float | None], realtime: Sequence[float | None], higher_is_better: bool
) -> list[float | None]:
    """Per component 100 (offline - realtime) / |offline| for a metric where higher is better
    (PCC), 100 (realtime - offline) / |offline| where lower is (RMSE): positive when real time
    is worse, as the paper's table 6. None where |offline| < 0.01 (no meaningful ratio)."""
    out: list[float | None] = []
    for a, b in zip(offline, realtime, strict=True):
        if a is None or b is None or not math.isfinite(a) or abs(a) < 0.01:
            out.append(None)
            continue
        diff = (a - b) if higher_is_better else (b - a)
        out.append(100.0 * diff / abs(a))
    return out


def _describe_data(train_dir: Path, test_dir: Path | None) -> dict[str, Any]:
    def info(d: Path) -> dict[str, Any]:
        eps = [read_episode(p) for p in list_episodes(d)]
        per_task = {
            t: {
                "episodes": sum(e.meta.task == t for e in eps),
                "samples": int(sum(e.n_samples for e in eps if e.meta.task == t)),
            }
            for t in ("push", "pull")
        }
        shapes = sorted({e.frame_shapes[0][:2] for e in eps}) if eps else []
        return {
            "dir": str(d),
            "episodes": len(eps),
            "per_task": per_task,
            "fps": sorted({e.meta.fps for e in eps}),
            "frame_hw": [list(s) for s in shapes],
        }

    return {"train": info(train_dir), "test": info(test_dir) if test_dir else None}


def paper_tables(path: Path | None) -> tuple[dict[str, Any], Path]:
    """The paper's tables and where they were read from.

    Raises:
        ValueError: No file given or found, or it is not the tables' JSON.
    """
    p = Path(path) if path is not None else shipped_paper_tables()
    if p is None:
        raise ValueError(
            "paper tables: the shipped docs/paper_tables.json is missing (pass --paper-tables)"
        )
    data = read_paper_tables(p)
    if not isinstance(data.get("table4_metric_statistics"), dict):
        raise ValueError(f"{p}: not the paper's tables (no table4_metric_statistics)")
    return data, p


class ExperimentResult(NamedTuple):
    """What `run_experiments` wrote.

    Attributes:
        report: ``<out>/report.md``.
        results: ``<out>/results.json``.
        figures: The PNGs.
        total_s: Wall time of the whole run [s].
    """

    report: Path
    results: Path
    figures: list[Path]
    total_s: float


def _parameters(path: Path) -> int | None:
    """Values in a model's tensors (parameters and buffers), from its JSON; None for ARMAX."""
    header = path.with_name(path.name + ".json")
    tensors = json.loads(header.read_text()).get("tensors") if header.is_file() else None
    if not isinstance(tensors, dict):
        return None
    return int(sum(math.prod(t["shape"]) for t in tensors.values()))


def _finite(obj: Any) -> Any:
    """`obj` with NaN and infinities as None (JSON has neither)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


def _shown(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def run_experiments(opts: ExperimentOptions, log: Log = _stderr) -> ExperimentResult:
    """Train and evaluate everything (see the module docstring); write the report.

    Raises:
        ValueError: Bad options or data, or no paper tables.
        ModelFileError: An unusable `reuse_cnn`.
    """
    from estimator.experiments.figures import write_figures
    from estimator.experiments.report import render

    # fail before an hour of training
    if opts.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {opts.seed}")
    check_device(opts.device, "--device")
    check_out_dir(opts.out_dir, "--out")
    check_out_dir(opts.work_dir, "--work")
    tables, tables_path = paper_tables(opts.paper_tables)
    study = Study(opts, log)
    doc = study.run()
    predictions = doc.pop("_predictions")
    for key, entry in doc["models"].items():
        entry["parameters"] = _parameters(Path(entry["path"]))
        del key
    out = Path(opts.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures = write_figures(doc, predictions, tables, out)
    study.clock.lap("figures")
    doc["timings_s"] = {k: round(v, 1) for k, v in study.clock.parts.items()}
    doc["total_s"] = round(study.clock.total_s, 1)
    doc["paper_tables"] = _shown(tables_path)
    doc = _finite(doc)
    results = out / "results.json"
    results.write_text(json.dumps(doc, indent=1) + "\n")
    report = out / "report.md"
    report.write_text(render(doc, tables, _shown(tables_path)))
    log(f"experiments: wrote {report} and {len(figures)} figures in {doc['total_s']:.0f} s")
    return ExperimentResult(report, results, figures, float(doc["total_s"]))

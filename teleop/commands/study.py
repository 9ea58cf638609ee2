"""`teleop study`: estimators x scenarios (x swept --set values) x seeds, aggregated into
study.json / study.md."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from estimator.checks import path_arg
from estimator.resources import SHIPPED_MODEL_FILES, shipped_models_dir
from teleop.cli import EXIT_USAGE, UsageError, _dump, register_command  # noqa: F401
from teleop.commands.executor_options import add_executor_args, check_executor_args
from teleop.executors import ExecutorError, TaskFailedError
from teleop.scenario import find_scenario
from teleop.study import StudyRequest, StudyRunError, run_study


def _add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenarios", nargs="+", help="scenario TOML files")
    p.add_argument(
        "--estimators",
        default="oracle,zero,momentum",
        help="comma-separated estimator names (default: oracle,zero,momentum)",
    )
    p.add_argument(
        "--seeds",
        type=int,
        default=1,
        metavar="N",
        help="seeds per cell: each cell runs seeds 0..N-1 (default 1: seed 0 only)",
    )
    p.add_argument(
        "--out",
        required=True,
        type=path_arg,
        metavar="DIR",
        help="output folder: study.json, study.md, plots, and runs/<scenario>/<estimator>/"
        "seed<k>/ per run (runs/<scenario>/<estimator>/<sweep point>/seed<k>/ with a sweep)",
    )
    p.add_argument(
        "--models-dir",
        metavar="DIR",
        help="where learned estimators' models are looked up (default: models/ of the "
        "current folder if there is one, else the checkout's models/, where the shipped ones lie)",
    )
    p.add_argument(
        "--model-for",
        action="append",
        default=[],
        metavar="NAME=PATH",
        help="model file of one estimator, e.g. --model-for rcnn=models/x.json",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="scenario override applied to every run (repeatable); KEY=V1,V2,... (commas "
        "outside [...], {...} and quotes) sweeps KEY over those values, a cell per value, and "
        "several sweeps make every combination, e.g. --set clock.latency_ms=0,50,100,200,400 "
        "(which also draws study_delay_<scenario>.png) --set feedback.passivity.mode="
        "off,master,bilateral; offset_m=[0.5,0,0.1] stays one value",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=1,
        metavar="N",
        help="runs at once, each a `teleop run` process of its own (default 1: one after "
        "the other in this process); the results are the same, but for wall-clock timings "
        "(latency p50)",
    )
    p.add_argument(
        "--in-process",
        action="store_true",
        help="run each estimator inside its run's process instead of its own zenoh service "
        "(no service process started per run; default: zenoh, as the product runs it)",
    )
    add_executor_args(p, "run", "--jobs")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _run(args: argparse.Namespace) -> int:
    if args.seeds < 1:
        raise UsageError("--seeds must be at least 1")
    if args.jobs < 1:
        raise UsageError("--jobs must be at least 1")
    check_executor_args(args, "--jobs", args.jobs)
    estimators = [e.strip() for e in args.estimators.split(",") if e.strip()]
    if not estimators:
        raise UsageError("--estimators names none")
    models: dict[str, str] = {}
    if args.models_dir is None:
        args.models_dir = "models" if Path("models").is_dir() else str(shipped_models_dir())
    for name, fname in SHIPPED_MODEL_FILES.items():
        path = Path(args.models_dir) / fname
        if name in estimators and path.exists():
            models[name] = str(path)
    for item in args.model_for:
        name, sep, path = item.partition("=")
        if not sep:
            raise UsageError(f"--model-for expects NAME=PATH, got {item!r}")
        models[name.strip()] = path.strip()
    for name in estimators:
        if name in SHIPPED_MODEL_FILES and name not in models:
            raise UsageError(
                f"estimator {name!r} needs a model: put "
                f"{SHIPPED_MODEL_FILES[name]} in {args.models_dir} or pass "
                f"--model-for {name}=PATH"
            )
    try:
        args.scenarios = [str(find_scenario(s)) for s in args.scenarios]
    except FileNotFoundError as e:
        raise UsageError(str(e)) from None
    request = StudyRequest(
        scenarios=list(args.scenarios),
        estimators=estimators,
        seeds=args.seeds,
        out=Path(args.out),
        models=models,
        overrides=list(args.overrides),
        progress=not args.quiet,
        jobs=args.jobs,
        in_process=args.in_process,
        executor=args.executor,
        ray_address=args.ray_address,
    )
    try:
        study = run_study(request)
    except StudyRunError as e:  # a run of its own process (--jobs > 1) failed
        print(f"teleop study: error: {e}", file=sys.stderr)
        return EXIT_USAGE if e.exit_code == EXIT_USAGE else 1
    except ExecutorError as e:  # the Ray cluster cannot run it: nothing ran
        raise UsageError(str(e)) from None
    except TaskFailedError as e:  # runs that failed twice on the cluster; the others are written
        print(f"teleop study: error: {e}", file=sys.stderr)
        return 1
    print((Path(args.out) / "study.md").read_text())
    print(f"wrote {Path(args.out) / 'study.json'} in {study['wall_s']:.0f} s")
    return 0


register_command(
    "study",
    _add_args,
    _run,
    "run every estimator on every scenario over seeds (study.json, study.md)",
)

"""`teleop study`: estimators x scenarios x seeds, aggregated into study.json / study.md."""

from __future__ import annotations

import argparse
from pathlib import Path

from estimator.checks import path_arg
from estimator.resources import SHIPPED_MODEL_FILES, shipped_models_dir
from teleop.cli import UsageError, _dump, register_command  # noqa: F401
from teleop.scenario import find_scenario
from teleop.study import StudyRequest, run_study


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
        "seed<k>/ per run",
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
        help="scenario override applied to every run (repeatable)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _run(args: argparse.Namespace) -> int:
    if args.seeds < 1:
        raise UsageError("--seeds must be at least 1")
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
    study = run_study(
        StudyRequest(
            scenarios=list(args.scenarios),
            estimators=estimators,
            seeds=args.seeds,
            out=Path(args.out),
            models=models,
            overrides=list(args.overrides),
            progress=not args.quiet,
        )
    )
    print((Path(args.out) / "study.md").read_text())
    print(f"wrote {Path(args.out) / 'study.json'} in {study['wall_s']:.0f} s")
    return 0


register_command(
    "study",
    _add_args,
    _run,
    "run every estimator on every scenario over seeds (study.json, study.md)",
)

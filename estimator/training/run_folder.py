"""A training run's folder ``<out>.run/``: whether a run started there, and preparing it
(its plan.json must match the options of a resumed run)."""

from __future__ import annotations

import contextlib
import json
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from estimator.training.stage_loop import STAGE_INDEX, StageFiles

if TYPE_CHECKING:
    from estimator.training.options import TrainOptions


def run_has_checkpoint(run_dir: Path) -> bool:
    """Whether `run_dir` holds a whole checkpoint of a stage."""
    return any(StageFiles.in_dir(run_dir, n).exist() for n in STAGE_INDEX)


def run_started(run_dir: Path) -> bool:
    """Whether `run_dir` holds a plan or a stage checkpoint of an earlier run."""
    return (run_dir / "plan.json").is_file() or run_has_checkpoint(run_dir)


@contextlib.contextmanager
def discarded_if_failed_early(run_dir: Path, created: bool) -> Iterator[None]:
    """Remove `run_dir` (plan, caches) when the code inside fails before the run's first
    checkpoint, if this invocation `created` it: so a run that failed at once (damaged
    frames, say) does not block its corrected rerun as "an earlier run". An interruption
    (Ctrl-C) is not a failure: its run stays, for --resume to use its caches."""
    try:
        yield
    except Exception:
        if created and run_dir.is_dir() and not run_has_checkpoint(run_dir):
            shutil.rmtree(run_dir, ignore_errors=True)
        raise


def _diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out: list[str] = []
        for k in sorted(set(a) | set(b)):
            out += _diff_keys(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]


def prepare_run_dir(run_dir: Path, record: dict[str, Any], opts: TrainOptions) -> None:
    plan_file = run_dir / "plan.json"
    stages = [StageFiles.in_dir(run_dir, n) for n in STAGE_INDEX]
    started = run_started(run_dir)
    if opts.resume:
        if not plan_file.is_file():
            raise ValueError(f"{run_dir}: nothing to resume (no plan.json); drop --resume")
        saved = json.loads(plan_file.read_text())
        diff = _diff_keys(saved, record)
        if diff:
            top = sorted({k.split(".")[0] for k in diff})
            raise ValueError(
                f"{plan_file}: this run differs from the one to resume in {', '.join(top)} "
                f"({', '.join(diff[:6])}{', ...' if len(diff) > 6 else ''}); resume with the "
                "same options, or start afresh with --overwrite"
            )
        return
    if started and not opts.overwrite:
        raise ValueError(
            f"{run_dir}: holds an earlier run; pass --resume to continue it or --overwrite"
        )
    for s in stages:
        s.remove()
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "plan.json").write_text(json.dumps(record, indent=2) + "\n")

"""One run end to end: load the scenario, start the estimator, loop, write the outputs."""

from __future__ import annotations

import dataclasses
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from teleop.estimator_link import EstimatorLink, InProcessLink
from teleop.report import build_report, write_plots, write_report
from teleop.runner import RunLog, TeleopLoop, estimator_options
from teleop.scenario import Scenario, load_scenario


@dataclass
class RunRequest:
    """What `teleop run` was asked to do."""

    scenario: str | Path
    out: Path
    estimator: str | None = None
    model: str | None = None
    clock: str | None = None
    seed: int | None = None
    overrides: list[str] = dataclasses.field(default_factory=list)
    endpoint: str | None = None
    in_process: bool = False
    video: bool = False
    progress: bool = True


def resolve(req: RunRequest) -> Scenario:
    """The scenario with the command line applied (command-line flags win over --set)."""
    extra = list(req.overrides)
    if req.estimator:
        extra.append(f'estimator.name="{req.estimator}"')
    if req.model:
        extra.append(f'estimator.model="{Path(req.model).as_posix()}"')
    if req.clock:
        extra.append(f'clock.kind="{req.clock}"')
    if req.seed is not None:
        extra.append(f"seed={req.seed}")
    if req.endpoint:
        extra.append(f'estimator.endpoint="{req.endpoint}"')
    scn = load_scenario(req.scenario, extra)
    shipped = default_model(scn)
    if shipped is not None:
        print(
            f"teleop: {scn.estimator.name} uses {shipped} (the shipped model; --model picks "
            "another)",
            file=sys.stderr,
        )
        scn = load_scenario(req.scenario, [*extra, f'estimator.model="{shipped.as_posix()}"'])
    return scn


#: Shipped model files of the learned estimators, in `models/` (`teleop run` without --model)
#: or `teleop study --models-dir` (without --model-for).
DEFAULT_MODEL_FILES = {
    "rcnn": "rcnn_compact_IIIA.json",
    "tool-lstm": "tool_lstm_IA.json",
    "video-lstm": "video_lstm_IIA.json",
    "armax": "armax.json",
}


def default_model(scn: Scenario, models_dir: Path = Path("models")) -> Path | None:
    """The shipped model file of a learned estimator that names none, if it is there.

    None when the scenario names a model or an endpoint, or the estimator needs no model.
    """
    sel = scn.estimator
    if sel.model or sel.endpoint or sel.name not in DEFAULT_MODEL_FILES:
        return None
    path = models_dir / DEFAULT_MODEL_FILES[sel.name]
    return path if path.is_file() else None


def scene_mismatch(model: str, texture: str) -> str | None:
    """Whether a video model learned from another tissue look than the scenario draws
    (`estimator.evaluation.scene_mismatch` on the model's header; None for models that do not
    say, tool-only models and files that are not model files: loading the model reports
    those)."""
    from estimator.evaluation import describe_model
    from estimator.evaluation import scene_mismatch as mismatch
    from estimator.exceptions import ModelFileError

    try:
        info = describe_model(model)
    except ModelFileError:
        return None
    return mismatch(info, [texture])


def open_link(scn: Scenario, in_process: bool = False) -> tuple[EstimatorLink, dict[str, Any]]:
    """Start (or connect to) the estimator; returns the link and its description."""
    from estimator import registry

    sel = scn.estimator
    opts = estimator_options(scn)
    model = sel.model or None
    if model is not None and not Path(model).exists():
        raise FileNotFoundError(f"model file not found: {model}")
    info: dict[str, Any] = {"name": sel.name, "model": sel.model, "options": opts}
    info["scene_mismatch"] = scene_mismatch(model, scn.tissue.texture) if model else None
    if info["scene_mismatch"]:
        print(f"teleop: note: {info['scene_mismatch']}", file=sys.stderr)
    if in_process:
        kwargs = dict(opts)
        if model:
            kwargs["model"] = model
        link: EstimatorLink = InProcessLink(registry.create(sel.name, **kwargs))
        info.update(process="in-process", pid=os.getpid(), endpoint="")
        return link, info
    if sel.name not in registry.available() and not sel.endpoint:
        registry.create(sel.name)  # raises UnknownEstimatorError listing what exists
    from estimator.client import EstimatorClient

    if sel.endpoint:
        client = EstimatorClient.connect(sel.endpoint)
    else:
        client = EstimatorClient.spawn(sel.name, model_path=model, options=opts)
    info.update(
        process="zenoh",
        pid=client.pid,
        endpoint=client.endpoints[0] if client.endpoints else sel.endpoint,
        run_id=client.run_id,
    )
    return client, info


def simulate(
    scn: Scenario, in_process: bool = False, video: bool = False, progress: bool = False
) -> tuple[RunLog, dict[str, Any]]:
    """Start the estimator, run the loop on a resolved scenario; returns the log and the
    estimator's description. Writes nothing (tests and `run_scenario` build on it)."""
    link, info = open_link(scn, in_process)
    try:
        loop = TeleopLoop(scn, link, seed=scn.seed, record_video=video, progress=progress)
    except BaseException:
        link.close()
        raise
    try:
        log = loop.run()
    finally:
        loop.close()
    return log, info


def run_scenario(req: RunRequest) -> dict[str, Any]:
    """Run and write report.json, scenario.toml, plots (and video.mp4); return the report.

    Nothing is written before the run has finished, so a usage error (exit code 2) or a crash
    leaves no partial results behind.
    """
    scn = resolve(req)
    log, info = simulate(scn, req.in_process, video=req.video, progress=req.progress)
    req.out.mkdir(parents=True, exist_ok=True)
    (req.out / "scenario.toml").write_text(scn.to_toml())
    return finish(scn, log, info, req.out, video=req.video)


def finish(
    scn: Scenario, log: RunLog, info: dict[str, Any], out: Path, video: bool = False
) -> dict[str, Any]:
    """Write report.json, the plots (and video.mp4) of a finished run into `out`."""
    report = build_report(scn, log, estimator_info=info, clock=scn.clock.kind, seed=scn.seed)
    write_report(out, report)
    write_plots(out, log, scn, scn.estimator.name, report["stability"]["epsilon_J"])
    if video:
        from teleop.video import write_video

        cam = scn.cameras[scn.estimator.camera]
        write_video(
            out / "video.mp4",
            log,
            cam.fps,
            scn.scaling.force_scale,
            np.asarray(scn.scaling.rotation_slave_master, dtype=float),
        )
    return report

"""One run end to end: load the scenario, start the estimator, loop, write the outputs."""

from __future__ import annotations

import dataclasses
import os
import socket
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from estimator.atomic import atomic_write
from robots.config import ConfigError
from teleop.estimator_link import EstimatorLink, InProcessLink
from teleop.outside_master import OutsideMaster, ZenohMasterLink
from teleop.report import build_report, write_plots, write_report
from teleop.runner import RunLog, TeleopLoop, estimator_options
from teleop.scenario import Override, Scenario, load_scenario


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
    credentials: str | None = None  # --estimator-credentials
    tls: str | None = None  # --estimator-tls
    in_process: bool = False
    video: bool = False
    progress: bool = True
    master: str | None = None  # --master: scripted or zenoh
    master_endpoint: str | None = None


def resolve(req: RunRequest, say: bool = True) -> Scenario:
    """The scenario with the command line applied (command-line flags win over --set), parsed
    once; with `say`, a note on stderr when a learned estimator falls back to its shipped
    model. An error in a flag's value names the flag, not the scenario file."""
    extra: list[str | Override] = list(req.overrides)
    if req.estimator:
        extra.append(Override(["estimator", "name"], req.estimator, "--estimator"))
    if req.model:
        extra.append(Override(["estimator", "model"], Path(req.model).as_posix(), "--model"))
    if req.clock:
        extra.append(Override(["clock", "kind"], req.clock, "--clock"))
    if req.seed is not None:
        extra.append(Override(["seed"], req.seed, "--seed"))
    if req.endpoint:
        extra.append(Override(["estimator", "endpoint"], req.endpoint, "--estimator-endpoint"))
    if req.credentials:
        extra.append(
            Override(["estimator", "credentials"], req.credentials, "--estimator-credentials")
        )
    if req.tls:
        extra.append(Override(["estimator", "tls"], req.tls, "--estimator-tls"))
    if req.master:
        extra.append(Override(["master_link", "kind"], req.master, "--master"))
    if req.master_endpoint:
        extra.append(
            Override(["master_link", "endpoint"], req.master_endpoint, "--master-endpoint")
        )
    scn = load_scenario(req.scenario, extra)
    shipped = default_model(scn)
    if shipped is not None:
        if say:
            print(
                f"teleop: {scn.estimator.name} uses {shipped} (the shipped model; --model "
                "picks another)",
                file=sys.stderr,
            )
        scn.estimator = dataclasses.replace(scn.estimator, model=shipped.as_posix())
    return scn


#: The files a run writes into its output folder (video.mp4 with --video only). They, and
#: nothing else, are removed before a run writes, so a reused folder keeps no stale output.
RUN_OUTPUTS = (
    "report.json",
    "scenario.toml",
    "forces.png",
    "positions.png",
    "energy.png",
    "video.mp4",
)


def check_out_dir(out: Path, flag: str = "--out") -> None:
    """Refuse an output folder that cannot be made or written, before anything runs.

    Raises:
        ConfigError: `out` exists and is not a folder, or the nearest part of it that exists
            is a file or cannot be written.
    """
    from estimator.checks import out_dir_problem

    why = out_dir_problem(out)
    if why is not None:
        raise ConfigError(flag, str(out), why)


def check_run_outputs(out: Path, flag: str = "--out") -> None:
    """Refuse an output folder where a RUN_OUTPUTS name is taken by something that is not a
    file (which the run could neither remove nor write), before anything runs.

    Raises:
        ConfigError: Naming the path in the way.
    """
    for name in RUN_OUTPUTS:
        path = out / name
        if path.exists() and not (path.is_file() or path.is_symlink()):
            raise ConfigError(flag, str(path), "is in the way: the run writes a file of that name")


def clear_outputs(out: Path) -> list[Path]:
    """Remove the RUN_OUTPUTS files in `out` (no other file); returns those removed.

    All of them go, not just those this run will not write, so a run that fails while
    writing leaves none of an earlier run's files next to its own.
    """
    removed = []
    for name in RUN_OUTPUTS:
        path = out / name
        if path.is_file() or path.is_symlink():
            path.unlink()
            removed.append(path)
    return removed


def check_estimator(scn: Scenario) -> None:
    """What can be checked of the estimator without starting it: its model file exists, its
    name is registered (unless a running service at estimator.endpoint hosts it), and one
    that takes no model file (`Estimator.takes_model` False) is given none.

    Raises:
        FileNotFoundError: The model file does not exist.
        UnknownEstimatorError: No estimator of that name, and no endpoint.
        ConfigError: A model for an estimator that reads none.
    """
    from estimator import registry

    sel = scn.estimator
    if sel.model and not Path(sel.model).exists():
        raise FileNotFoundError(f"model file not found: {sel.model}")
    folder = Path(sel.model) if sel.model else None
    if folder is not None and folder.is_dir() and not (folder / "model.json").is_file():
        files = sorted(p.name for p in folder.glob("*.json"))
        holds = f"; it holds {', '.join(files)}" if files else ", and it holds no .json file"
        raise FileNotFoundError(
            f"--model {sel.model} is a folder: give a model file (MODEL.json){holds}"
        )
    if sel.endpoint and sel.name not in registry.available():
        return  # the service elsewhere may host a plugin this host lacks
    if registry.takes_model(sel.name) is False and sel.model:
        raise ConfigError(
            scn.source,
            "estimator.model",
            f"estimator {sel.name!r} takes no model file, got {sel.model!r} "
            "(drop --model, or name a learned estimator)",
        )


def prepare(req: RunRequest, say: bool = True) -> Scenario:
    """The resolved scenario of `req` once everything that can be checked without running
    has been: the scenario and overrides, the estimator and model, the output folder.
    Starts and writes nothing; `say` as in `resolve`.

    Raises:
        ConfigError, FileNotFoundError, UnknownEstimatorError: see `check_estimator`,
            `check_out_dir` and `load_scenario`.
    """
    scn = resolve(req, say)
    check_estimator(scn)
    check_out_dir(req.out)
    check_run_outputs(req.out)
    return scn


def default_model(scn: Scenario, models_dir: Path | None = None) -> Path | None:
    """The shipped model file of a learned estimator that names none, if it is there
    (`estimator.resources.shipped_model`: `models_dir`, else models/ of the current folder,
    else the shipped copy, so a run from another folder or an installed package finds it).

    None when the scenario names a model or an endpoint, or the estimator needs no model.
    """
    from estimator.resources import shipped_model

    sel = scn.estimator
    if sel.model or sel.endpoint:
        return None
    return shipped_model(sel.name, models_dir)


def scene_mismatch(model: str, texture: str) -> str | None:
    """Whether a video model learned from another tissue look than the scenario draws
    (`estimator.model_info.scene_mismatch` on the model's header; None for models that do not
    say, tool-only models and files that are not model files: loading the model reports
    those)."""
    from estimator.exceptions import ModelFileError
    from estimator.model_info import describe_model
    from estimator.model_info import scene_mismatch as mismatch

    try:
        info = describe_model(model)
    except ModelFileError:
        return None
    return mismatch(info, [texture])


def open_link(scn: Scenario, in_process: bool = False) -> tuple[EstimatorLink, dict[str, Any]]:
    """Start (or connect to) the estimator; returns the link and its description."""
    from estimator import registry

    check_estimator(scn)
    sel = scn.estimator
    opts = estimator_options(scn)
    model = sel.model or None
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
    from estimator.transport.client import EstimatorClient
    from estimator.transport.protocol import frame_bytes_problem

    cam = scn.cameras[scn.estimator.camera]
    problem = frame_bytes_problem([(cam.width, cam.height)])
    if problem is not None:
        raise ConfigError(scn.source, f"cameras.{scn.estimator.camera}", problem)

    if sel.endpoint:
        client = EstimatorClient.connect(
            sel.endpoint, credentials=sel.credentials or None, tls=sel.tls or None
        )
        hosted = client.hosted()
        if hosted is not None and hosted.get("estimator") != sel.name:
            # the service decides what estimates; the report names what it hosts
            print(
                f"teleop: note: the service at {sel.endpoint} hosts "
                f"{hosted.get('estimator')!r}, not {sel.name!r}; the report names "
                f"{hosted.get('estimator')!r}",
                file=sys.stderr,
            )
            info.update(name=str(hosted.get("estimator")), requested=sel.name)
        info["hosted"] = hosted
    else:
        client = EstimatorClient.spawn(
            sel.name, model_path=model, options=opts, standby=sel.standby
        )
    info.update(
        process="zenoh",
        pid=client.pid,
        endpoint=client.endpoints[0] if client.endpoints else sel.endpoint,
        run_id=client.run_id,
        # what the session presented: a user name, TLS or not (never a password)
        security=client.security.describe(),
    )
    return client, info


def simulate(
    scn: Scenario, in_process: bool = False, video: bool = False, progress: bool = False
) -> tuple[RunLog, dict[str, Any]]:
    """Start the estimator, run the loop on a resolved scenario; returns the log and the
    estimator's description. Writes nothing (tests and `run_scenario` build on it)."""
    link, info = open_link(scn, in_process)
    master = None
    try:
        master = open_master(scn)
        loop = TeleopLoop(
            scn, link, seed=scn.seed, record_video=video, progress=progress, master=master
        )
    except BaseException:
        link.close()
        if master is not None:
            master.link.close()
        raise
    try:
        log = loop.run()
    finally:
        loop.close()
        if master is not None:
            master.link.close()
    return log, info


def open_master(scn: Scenario) -> OutsideMaster | None:
    """The outside master the scenario asks for (`master_link.kind = "zenoh"`), listening on
    its endpoint, or None for the scripted operator."""
    ml = scn.master_link
    if ml.kind != "zenoh":
        return None
    from estimator.transport.session import error_text

    try:
        link = ZenohMasterLink(ml)
    except Exception as e:  # zenoh raises its own error type
        raise ConfigError(
            scn.source, "master_link.endpoint", f"cannot listen on {ml.endpoint}: {error_text(e)}"
        ) from None
    return OutsideMaster(scn.master, link, watchdog_s=ml.watchdog_s, fade_s=ml.fade_s)


def run_scenario(req: RunRequest) -> dict[str, Any]:
    """Run and write report.json, scenario.toml, plots (and video.mp4); return the report.

    Everything that can be checked without running is checked first (`prepare`), and
    nothing is written before the run has finished, so a usage error (exit code 2), a crash,
    Ctrl-C or SIGTERM during the run leaves the folder as it was. Then earlier RUN_OUTPUTS in
    `req.out` are removed, and an exception while the outputs are written (Ctrl-C and SIGTERM
    included) removes those written so far: no partial results are left behind.
    """
    scn = prepare(req)
    log, info = simulate(scn, req.in_process, video=req.video, progress=req.progress)
    # the report before any file: a run it cannot describe leaves the folder as it was
    report = build_report(scn, log, estimator_info=info, clock=scn.clock.kind, seed=scn.seed)
    req.out.mkdir(parents=True, exist_ok=True)
    clear_outputs(req.out)
    try:
        (req.out / "scenario.toml").write_text(scn.to_toml())
        return finish(scn, log, info, req.out, video=req.video, report=report)
    except BaseException:
        clear_outputs(req.out)  # a report.json without its plots would look like a whole run
        raise


def finish(
    scn: Scenario,
    log: RunLog,
    info: dict[str, Any],
    out: Path,
    video: bool = False,
    report: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Write the plots (and video.mp4) of a finished run into `out`, then report.json
    (`report`: the run's, if already built).

    report.json comes last, renamed into place whole: a folder that has it has the run's
    other outputs too, even if the process was killed (SIGKILL included) while writing.
    """
    if report is None:
        report = build_report(scn, log, estimator_info=info, clock=scn.clock.kind, seed=scn.seed)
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
    write_report(out, report)
    return report


class RunOutputs(NamedTuple):
    """A finished run as it travels from the host that ran it to the one that keeps it."""

    report: dict[str, Any]
    files: dict[str, bytes]  # RUN_OUTPUTS name -> contents, of those the run wrote
    host: str  # where it ran


def run_in_scratch(req: RunRequest) -> RunOutputs:
    """`run_scenario(req)` into a temporary folder of this host, returning its report and
    files (`write_run_outputs` puts them into `req.out` where they are kept): a Ray task's
    outputs reach the driver whether or not the hosts share a disk."""
    with tempfile.TemporaryDirectory(prefix="teleop-run-") as tmp:
        out = Path(tmp) / "run"
        report = run_scenario(dataclasses.replace(req, out=out))
        files = {n: (out / n).read_bytes() for n in RUN_OUTPUTS if (out / n).is_file()}
    return RunOutputs(report, files, socket.gethostname())


def write_run_outputs(out: Path, outputs: RunOutputs) -> None:
    """Write a run's files into `out` as `run_scenario` does: earlier RUN_OUTPUTS removed
    first, each file whole, report.json last; an exception leaves none of them."""
    out.mkdir(parents=True, exist_ok=True)
    clear_outputs(out)
    names = sorted(outputs.files, key=lambda n: n == "report.json")  # report.json last
    try:
        for name in names:
            _write_whole(out / name, outputs.files[name])
    except BaseException:
        clear_outputs(out)
        raise


def _write_whole(path: Path, data: bytes) -> None:
    atomic_write(path, lambda tmp: tmp.write_bytes(data))

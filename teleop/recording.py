"""Recording training data: randomized scripted push and pull runs, one HDF5 file per episode.

`plan_episodes` turns scenario files, a seed and a count into `EpisodePlan`s without
simulating anything: episode i takes scenario ``i % len(scenarios)`` and draws its tissue,
cameras, lights and tool path from the scenario's ``[record]`` ranges with an RNG seeded from
(seed, i, split), so the data depend on neither the worker count nor the order episodes
finish in. `record_episode` runs one plan through the haptic loop (`TeleopLoop`, estimator
`zero` in process: the recorder logs the slave, it does not evaluate feedback) and writes
every observation with `EpisodeWriter` (atomic: a crash leaves no ``.h5``). `record_dataset`
locks the output directory (`lock_out_dir`), skips episodes that exist, runs the rest on
spawned workers (`run_pool`), or as Ray tasks that send their files back
(`record_episode_in_scratch`, docs/scaling.md), and reports. Ctrl-C, SIGTERM, an error or a
worker that dies stop every worker, which deletes its episode's .tmp; workers stop by
themselves when the recorder dies (`check_stop`).

The ranges, the test-set rule and the default recipe are written down in docs/dataset.md.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import sys
import tempfile
import time
import tomllib
from collections.abc import Callable, Generator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from tqdm import tqdm

from estimator.atomic import atomic_write
from estimator.data.episode_file import (
    EPISODE_SUFFIXES,
    TASKS,
    EpisodeMeta,
    EpisodeWriter,
    episode_info,
    software_versions,
    temporary_path,
)
from estimator.data.stored_scenario import DRAW_PREFIX
from estimator.exceptions import DatasetError
from teleop.executors import LocalExecutor, RayExecutor, executor_problem
from teleop.randomization import EpisodeDraw, check_inside, draw_episode, randomized_scenario
from teleop.record_errors import RecordError
from teleop.scenario import Scenario, load_scenario, scenario_from_dict
from teleop.worker_pool import LOCK_WAIT_S, check_stop, lock_out_dir, run_pool, stop_signals

if TYPE_CHECKING:
    from estimator.observation import Observation


@dataclass
class RecordRequest:
    """What `teleop record` was asked to do."""

    scenarios: list[Path]  # scenario files; episode i uses scenarios[i % len(scenarios)]
    out: Path  # directory of the episode files
    episodes: int = 40  # how many episodes in all
    seed: int = 0  # the recording's seed
    workers: int = 1  # parallel processes (each with its own simulation and renderer)
    camera_size: tuple[int, int] | None = None  # (width, height) [px]; None: the scenario's
    test_set: bool = False  # tissue and camera parameters outside the training ranges
    inside: tuple[str, ...] = ()  # test set: these TEST_OUTSIDE_KEYS inside them after all
    all_views: bool = False  # record every camera of the scenario, not one random view
    overrides: list[str] = field(default_factory=list)  # --set: every scenario, or STEM:KEY=V
    compression: str = "gzip"  # frame compression: gzip level 1 is 30 % smaller than lzf
    compression_level: int = 1  # gzip level; at 1 it costs about as much time as lzf
    progress: bool = True  # progress bar over episodes on stderr
    executor: str = "local"  # "local" (`workers` here) or "ray": an episode per Ray task
    ray_address: str | None = None  # the Ray cluster's HOST:PORT (None: a local Ray instance)


@dataclass(frozen=True)
class EpisodePlan:
    """Everything a worker needs to record one episode (picklable, no simulation state)."""

    index: int
    episode_id: str
    path: Path
    task: str  # "push" or "pull"
    scenario_toml: str  # the randomized scenario, resolved, with a header naming the draw
    draw: EpisodeDraw
    all_views: bool
    compression: str
    compression_level: int
    versions: dict[str, str]
    # (width, height) [px] of each camera it records, in order (the estimator's camera, or
    # every camera with all_views)
    frame_sizes: tuple[tuple[int, int], ...] = ()


def task_label(scn: Scenario) -> str:
    """push or pull: the scenario's record.task, else its name."""
    label = scn.record.task or scn.name
    if label not in TASKS:
        raise RecordError(
            f"{scn.source}: cannot label episodes: record.task is empty and the name "
            f"{scn.name!r} is not one of {', '.join(TASKS)} (set record.task)"
        )
    return label


def check_record_table(path: Path) -> None:
    """Refuse a scenario file without a [record] table: its episodes would all be drawn from
    RecordConfig's defaults, ranges no one chose for that scenario.

    Raises:
        RecordError: The file has no [record] table.
    """
    if "record" not in tomllib.loads(Path(path).read_text()):
        raise RecordError(
            f"{path}: no [record] table: teleop record draws every episode from the "
            "scenario's [record] ranges (see scenarios/record_push.toml, docs/dataset.md)"
        )


def episode_id(task: str, seed: int, index: int, test_set: bool) -> str:
    """``push_s0_e0003``; test-set episodes start with ``test_``."""
    return f"{'test_' if test_set else ''}{task}_s{seed}_e{index:04d}"


def _draw_record(draw: EpisodeDraw) -> dict[str, Any]:
    """The draw as stored in the header; `inside` only when set, so sets recorded before it
    existed still match what the recorder would write (and are skipped, not refused)."""
    out = asdict(draw)
    if not out["inside"]:
        del out["inside"]
    return out


def _split_words(req: RecordRequest) -> str:
    if not req.test_set:
        return "training ranges"
    if not req.inside:
        return "test set: tissue and cameras outside ranges"
    keys = ", ".join(check_inside(req.inside))
    return f"test set: tissue and cameras outside ranges, but {keys} inside"


def _header(req: RecordRequest, index: int, draw: EpisodeDraw, source: str) -> str:
    lines = [
        f"# teleop record: episode {index} of --seed {req.seed} "
        f"({_split_words(req)}), "
        f"from {Path(source).name}",
        DRAW_PREFIX + json.dumps(_draw_record(draw), separators=(",", ":")),
    ]
    return "\n".join(lines) + "\n"


def overrides_for(overrides: list[str], scenario: Path, scenarios: list[Path]) -> list[str]:
    """The `--set` overrides that apply to `scenario`: ``KEY=VALUE`` to every scenario,
    ``STEM:KEY=VALUE`` only to the one whose file name (without .toml) is STEM.

    Raises:
        RecordError: A STEM names none of `scenarios`.
    """
    stems = {Path(p).stem for p in scenarios}
    out = []
    for text in overrides:
        key = text.split("=", 1)[0]
        if ":" not in key:
            out.append(text)
            continue
        stem, rest = text.split(":", 1)
        if stem not in stems:
            raise RecordError(
                f"--set {text!r}: no scenario named {stem!r}; "
                f"the scenarios are {', '.join(sorted(stems))}"
            )
        if stem == Path(scenario).stem:
            out.append(rest)
    return out


def plan_episodes(req: RecordRequest) -> list[EpisodePlan]:
    """The episodes `req` asks for, in order; nothing is simulated or written.

    Raises:
        RecordError: A scenario cannot be labelled push/pull or has no [record] table, the
            scenarios record frames of different sizes (without --camera-size), or the
            request is invalid.
        ConfigError, FileNotFoundError: A scenario file is bad or missing.
    """
    if req.episodes < 1:
        raise RecordError(f"--episodes must be at least 1, got {req.episodes}")
    if req.seed < 0:
        raise RecordError(f"--seed must be >= 0, got {req.seed}")
    if req.workers < 1:
        raise RecordError(f"--workers must be at least 1, got {req.workers}")
    why = executor_problem(req.executor, req.ray_address, req.workers, "--workers")
    if why is not None:
        raise RecordError(why)
    if not req.scenarios:
        raise RecordError("no scenario given")
    scns = [load_scenario(p, overrides_for(req.overrides, p, req.scenarios)) for p in req.scenarios]
    labels = [task_label(s) for s in scns]
    for p in req.scenarios:
        check_record_table(p)
    versions = software_versions()
    plans = []
    for i in range(req.episodes):
        k = i % len(scns)
        scn = scns[k]
        draw = draw_episode(
            scn.record, len(scn.cameras), req.seed, i, req.test_set, req.all_views, req.inside
        )
        rscn = randomized_scenario(scn, draw, req.camera_size)
        eid = episode_id(labels[k], req.seed, i, req.test_set)
        plans.append(
            EpisodePlan(
                index=i,
                episode_id=eid,
                path=req.out / f"{eid}.h5",
                task=labels[k],
                scenario_toml=_header(req, i, draw, str(req.scenarios[k])) + rscn.to_toml(),
                draw=draw,
                all_views=req.all_views,
                compression=req.compression,
                compression_level=req.compression_level,
                versions=versions,
                frame_sizes=recorded_frame_sizes(rscn, req.all_views),
            )
        )
    sizes = {plan.frame_sizes for plan in plans}
    if len(sizes) > 1:  # a folder of two sizes is one `estimator train` refuses
        by_source: dict[str, list[tuple[tuple[int, int], ...]]] = {}
        for plan in plans:  # a scenario that draws its view per episode can make several
            seen = by_source.setdefault(str(req.scenarios[plan.index % len(scns)]), [])
            if plan.frame_sizes not in seen:
                seen.append(plan.frame_sizes)
        said = "; ".join(
            f"{src}: {' or '.join(_sizes_words(fs) for fs in all_fs)}"
            for src, all_fs in by_source.items()
        )
        raise RecordError(
            f"the scenarios record frames of different sizes ({said}); a model learns one "
            "size: give --camera-size WxH to record all at one"
        )
    return plans


def recorded_frame_sizes(scn: Scenario, all_views: bool) -> tuple[tuple[int, int], ...]:
    """(width, height) [px] of the cameras an episode of `scn` records, in file order."""
    cams = scn.cameras if all_views else [scn.cameras[scn.estimator.camera]]
    return tuple((int(c.width), int(c.height)) for c in cams)


def _sizes_words(sizes: Sequence[tuple[int, int]]) -> str:
    return ", ".join(f"{w}x{h}" for w, h in sizes)


# --- recording ------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeResult:
    """What recording one episode produced."""

    episode_id: str
    task: str
    n_samples: int
    size_bytes: int
    wall_s: float  # [s] simulation, rendering and writing
    peak_force_N: float  # [N] largest true force norm in the episode


def record_episode(plan: EpisodePlan) -> EpisodeResult:
    """Run one planned episode and write it atomically to `plan.path`."""
    t0 = time.perf_counter()
    scn = scenario_from_dict(tomllib.loads(plan.scenario_toml), str(plan.path))
    meta = EpisodeMeta(
        task=plan.task,
        episode_id=plan.episode_id,
        seed=scn.seed,
        fps=scn.cameras[0].fps,
        camera_names=tuple(c.name for c in scn.cameras),
        scenario_toml=plan.scenario_toml,
        software_versions=plan.versions,
    )
    try:
        return _write_episode(plan, scn, meta, t0)
    except BaseException:
        # A stop that came after the writer made its .tmp but before its `with` block was
        # entered (SIGTERM from a recorder killed at once) unwinds past the writer's own
        # clean-up: no .tmp may stay behind whatever the moment.
        temporary_path(plan.path).unlink(missing_ok=True)
        raise


def _write_episode(plan: EpisodePlan, scn: Scenario, meta: EpisodeMeta, t0: float) -> EpisodeResult:
    from estimator import registry
    from teleop.estimator_link import InProcessLink
    from teleop.runner import TeleopLoop

    peak = 0.0
    # The writer opens first and closes last: an exception anywhere in between (SIGTERM and
    # Ctrl-C included, see check_stop) deletes the .tmp and leaves no episode file.
    with EpisodeWriter(
        plan.path,
        meta,
        compression=plan.compression,
        compression_level=plan.compression_level,
        overwrite=True,
    ) as w:

        def append(obs: Observation) -> None:
            check_stop()
            w.append_observation(obs)

        loop = TeleopLoop(
            scn,
            InProcessLink(registry.create("zero")),
            seed=scn.seed,
            progress=False,
            on_observation=append,
            all_cameras=plan.all_views,
            replay_budget_bytes=0,  # an in-process zero estimator cannot die: no replay history
        )
        try:
            log = loop.run()
        finally:
            loop.close()
        check_stop()  # the last chance before the episode is renamed into place
        n = w.n_samples
        peak = float(np.max(np.linalg.norm(log.obs_wrench_true[:, :3], axis=1), initial=0.0))
    return EpisodeResult(
        episode_id=plan.episode_id,
        task=plan.task,
        n_samples=n,
        size_bytes=plan.path.stat().st_size,
        wall_s=time.perf_counter() - t0,
        peak_force_N=peak,
    )


class EpisodeOutput(NamedTuple):
    """A recorded episode as it travels from the host that recorded it to the one that keeps it."""

    result: EpisodeResult
    data: bytes  # the episode file's contents


def record_episode_in_scratch(plan: EpisodePlan) -> EpisodeOutput:
    """`record_episode(plan)` into a temporary folder of this host, returning the file's
    contents (`write_episode` puts them at `plan.path`): a Ray task's episode reaches the
    driver whether or not the hosts share a disk."""
    os.environ.setdefault("LP_NUM_THREADS", "1")  # as a worker's: the tasks fill the cores
    with tempfile.TemporaryDirectory(prefix="teleop-record-") as tmp:
        path = Path(tmp) / plan.path.name
        result = record_episode(dataclasses.replace(plan, path=path))
        return EpisodeOutput(result, path.read_bytes())


def write_episode(path: Path, data: bytes) -> None:
    """Write an episode file whole (through its .tmp, as `EpisodeWriter` does)."""
    atomic_write(path, lambda tmp: tmp.write_bytes(data))


def _record_on_ray(
    ray: RayExecutor, todo: list[EpisodePlan]
) -> Generator[EpisodeResult, None, None]:
    """Record `todo` as Ray tasks, writing each episode at its path here as it comes.

    Raises:
        TaskFailedError: Episodes that failed twice, once every other one has finished (those
            are kept: the same command records the rest).
    """
    results = ray.run(record_episode_in_scratch, todo, [p.episode_id for p in todo])
    with contextlib.closing(results):
        for i, out in results:
            write_episode(todo[i].path, out.data)
            yield out.result


# --- stopping: signals, the out-directory lock, worker processes ----------------------------

#: Lock file a recorder holds in its --out while it writes there (docs/dataset.md).
#: Scenario tables added after recordings were made, as `Scenario.to_toml` writes them at
#: their defaults: an episode stored without one was recorded with those defaults (the table
#: did not exist, and its default changes nothing recorded), so it is still this episode.
ADDED_DEFAULT_TABLES = ("[slave_limits]\nenabled = true\n\n",)


def same_settings(stored_toml: str, planned_toml: str) -> bool:
    """Whether an episode's stored scenario is the one `planned_toml` would record: the same
    text, or the same but for `ADDED_DEFAULT_TABLES` that the stored one predates."""
    if stored_toml == planned_toml:
        return True
    older = planned_toml
    for table in ADDED_DEFAULT_TABLES:
        if table not in stored_toml:
            older = older.replace(table, "", 1)
    return stored_toml == older


def existing_episode(plan: EpisodePlan) -> bool:
    """Whether `plan.path` holds this very episode (then it is skipped).

    Raises:
        RecordError: The file is a valid episode recorded with other settings, or is not a
            readable episode file; it is never overwritten.
    """
    if not plan.path.exists():
        return False
    try:
        info = episode_info(plan.path)
    except DatasetError as e:
        raise RecordError(f"{e}; delete it or record into another --out") from None
    if (
        not same_settings(info.meta.scenario_toml, plan.scenario_toml)
        or info.meta.task != plan.task
    ):
        raise RecordError(
            f"{plan.path} exists but was recorded with other settings (scenario, seed, camera "
            f"size or views differ); delete it or record into another --out"
        )
    return True


def check_foreign(
    out: Path, foreign: Sequence[str], planned: tuple[tuple[int, int], ...]
) -> dict[str, str]:
    """Refuse to record beside episodes of `out` (file names `foreign`) whose cameras differ
    from `planned` ((width, height) per camera): another size, or another number of cameras
    (one recording with --all-views, the other without: camera 0 is then another view).
    `estimator train` would refuse or mislearn the folder.

    Returns:
        The files that are not readable episodes, name -> why (named in a note).

    Raises:
        RecordError: Naming the first such episode, its cameras and these.
    """
    unreadable: dict[str, str] = {}
    for name in foreign:
        try:
            info = episode_info(out / name)
        except DatasetError as e:
            unreadable[name] = str(e)
            continue
        theirs = tuple((w, h) for h, w, _ in info.frame_shapes)
        if len(theirs) != len(planned):
            raise RecordError(
                f"{out / name} records {len(theirs)} camera(s) ({_sizes_words(theirs)}) and "
                f"this recording {len(planned)} ({_sizes_words(planned)}): a folder that mixes "
                "--all-views and single-view episodes has other views under camera 0; record "
                "into another --out, or match the other recording's --all-views"
            )
        if theirs != planned:
            raise RecordError(
                f"{out / name} has frames of {_sizes_words(theirs)} and this recording makes "
                f"{_sizes_words(planned)} (width x height): `estimator train` refuses a folder "
                "of two sizes; record into another --out, or give the other recording's "
                "--camera-size"
            )
    return unreadable


@dataclass(frozen=True)
class RecordSummary:
    """What `record_dataset` did."""

    out: Path
    recorded: tuple[EpisodeResult, ...]  # episodes recorded by this run, by index
    skipped: tuple[str, ...]  # ids of complete episodes that were already there
    wall_s: float  # [s] of this run
    size_bytes: int  # all planned episode files together (recorded and skipped)
    tasks: dict[str, int]  # planned episodes per task

    @property
    def episodes_per_min(self) -> float:
        return 60.0 * len(self.recorded) / self.wall_s if self.wall_s > 0 else math.nan

    def to_dict(self) -> dict[str, Any]:
        n = len(self.recorded) + len(self.skipped)
        return {
            "out": str(self.out),
            "episodes": n,
            "recorded": len(self.recorded),
            "skipped": len(self.skipped),
            "tasks": dict(self.tasks),
            "wall_s": self.wall_s,
            "episodes_per_min": self.episodes_per_min,
            "size_mb": self.size_bytes / 1e6,
            "mb_per_episode": self.size_bytes / 1e6 / n,
            "samples": sum(r.n_samples for r in self.recorded),
        }


def record_dataset(
    req: RecordRequest, on_result: Callable[[EpisodeResult], None] | None = None
) -> RecordSummary:
    """Record the episodes of `req` that `req.out` does not hold yet.

    One worker records in this process; more run in spawned processes; with executor "ray"
    each episode is a Ray task and its file is written here. Episodes are independent of the
    worker count and the executor (each one's parameters come from its index).

    Raises:
        RecordError: The request is invalid, a file in `req.out` is in the way, or another
            recorder is writing into `req.out` (see `lock_out_dir`).
        RecordWorkerError: A worker process died.
        ExecutorError: The Ray cluster cannot record (nothing recorded).
        TaskFailedError: Ray tasks that failed twice, after the others finished (kept).
    """
    from teleop.session import check_out_dir

    plans = plan_episodes(req)
    check_out_dir(req.out)
    req.out.mkdir(parents=True, exist_ok=True)
    with (
        lock_out_dir(req.out, LOCK_WAIT_S) as lock_path,
        stop_signals(),
        contextlib.ExitStack() as stack,  # the Ray executor's connection, if one is made
    ):
        todo = [p for p in plans if not existing_episode(p)]
        skipped = tuple(p.episode_id for p in plans if p not in todo)
        for p in plans:  # leftovers of a killed run (no other recorder writes here: the lock)
            temporary_path(p.path).unlink(missing_ok=True)
        planned = {p.path.name for p in plans}
        foreign = sorted(
            f.name
            for f in req.out.iterdir()
            if f.suffix in EPISODE_SUFFIXES and f.name not in planned and f.is_file()
        )
        unreadable = check_foreign(req.out, foreign, plans[0].frame_sizes)
        episodes = [f for f in foreign if f not in unreadable]
        if episodes:  # kept, and a dataset read of the folder takes them too
            more = f" and {len(episodes) - 3} more" if len(episodes) > 3 else ""
            print(
                f"teleop record: note: {req.out} also holds {len(episodes)} episode file(s) "
                f"this recording does not plan ({', '.join(episodes[:3])}{more}): another "
                "seed, scenario order or episode count; training on the folder takes them all",
                file=sys.stderr,
            )
        if unreadable:  # kept: not ours to delete
            more = f"; and {len(unreadable) - 3} more" if len(unreadable) > 3 else ""
            print(
                f"teleop record: note: {req.out} holds {len(unreadable)} file(s) that are not "
                f"readable episodes ({'; '.join(list(unreadable.values())[:3])}{more}): "
                "`estimator train` "
                "refuses the folder while they are there",
                file=sys.stderr,
            )
        ray = None
        if req.executor == "ray" and todo:  # connected before the bar: its errors come alone
            ray = stack.enter_context(RayExecutor(req.ray_address))
            ray.connect()
        t0 = time.perf_counter()
        bar = tqdm(
            total=len(plans),
            initial=len(skipped),
            desc=f"record {req.out}",
            unit="episode",
            disable=not req.progress,
            file=sys.stderr,
            dynamic_ncols=True,
        )
        results: list[EpisodeResult] = []
        it: Generator[EpisodeResult, None, None]
        if ray is not None:
            it = _record_on_ray(ray, todo)
        elif req.workers == 1 or len(todo) <= 1:
            ids = [p.episode_id for p in todo]
            it = (r for _, r in LocalExecutor().run(record_episode, todo, ids))
        else:
            it = run_pool(todo, req.workers, lock_path, record_episode)
        with bar, contextlib.closing(it):  # closing: an error in on_result stops the workers
            for r in it:
                results.append(r)
                bar.set_postfix_str(f"{r.episode_id} {r.wall_s:.0f} s", refresh=False)
                bar.update(1)
                if on_result is not None:
                    on_result(r)
        wall_s = time.perf_counter() - t0
    order = {p.episode_id: p.index for p in plans}
    tasks: dict[str, int] = {}
    for p in plans:
        tasks[p.task] = tasks.get(p.task, 0) + 1
    return RecordSummary(
        out=req.out,
        recorded=tuple(sorted(results, key=lambda r: order[r.episode_id])),
        skipped=skipped,
        wall_s=wall_s,
        size_bytes=sum(p.path.stat().st_size for p in plans if p.path.exists()),
        tasks=tasks,
    )


def parse_size(text: str) -> tuple[int, int]:
    """``320x240`` -> (width, height) [px]."""
    w, sep, h = text.lower().partition("x")
    if not sep or not w.strip().isdigit() or not h.strip().isdigit():
        raise RecordError(f"camera size must look like 320x240 (width x height), got {text!r}")
    size = (int(w), int(h))
    if min(size) < 16 or max(size) > 4096:
        raise RecordError(f"camera size must lie within 16..4096 px, got {text!r}")
    return size

"""Recording training data: randomized scripted push and pull runs, one HDF5 file per episode.

`plan_episodes` turns scenario files, a seed and a count into `EpisodePlan`s without
simulating anything: episode i takes scenario ``i % len(scenarios)`` and draws its tissue,
cameras, lights and tool path from the scenario's ``[record]`` ranges with an RNG seeded from
(seed, i, split), so the data depend on neither the worker count nor the order episodes
finish in. `record_episode` runs one plan through the haptic loop (`TeleopLoop`, estimator
`zero` in process: the recorder logs the slave, it does not evaluate feedback) and writes
every observation with `EpisodeWriter` (atomic: a crash leaves no ``.h5``). `record_dataset`
skips episodes that exist, runs the rest on a pool of spawned workers and reports.

The ranges, the test-set rule and the default recipe are written down in docs/dataset.md.
"""

from __future__ import annotations

import contextlib
import json
import math
import multiprocessing
import os
import signal
import sys
import time
import tomllib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
from tqdm import tqdm

from estimator.dataset import (
    DRAW_PREFIX,
    TASKS,
    EpisodeMeta,
    EpisodeWriter,
    episode_info,
    software_versions,
)
from estimator.exceptions import DatasetError
from robots.config import to_dict
from teleop.scenario import Range, RecordConfig, Scenario, load_scenario, scenario_from_dict

#: Inner edge of a test band, as a share of the training range's width w: test values keep
#: at least 0.1 w from the training range, so no test draw sits on its edge.
TEST_BAND_GAP = 0.1
#: Outer edge of a test band, as a share of w: test values lie at most 0.5 w beyond it.
TEST_BAND_REACH = 0.5
#: Physical lower bound of the quantities the test set draws outside their ranges; a test
#: band reaching down to it is not used (tissue offset and yaw have none).
_FLOOR = {
    "youngs_modulus_Pa": 0.0,
    "thickness_m": 0.002,  # TissueConfig.thickness_m must exceed this
    "camera_jitter_m": 0.0,  # a distance
}
_SPLIT_TAG = {"train": 0, "test": 1}  # mixed into the RNG seed: test draws differ for any seed
#: The [record] keys a test set draws outside their training ranges, in drawing order;
#: `--inside` may bring any of them back inside.
TEST_OUTSIDE_KEYS = (
    "youngs_modulus_Pa",
    "thickness_m",
    "tissue_offset_m",
    "tissue_yaw_rad",
    "camera_jitter_m",
    "tissue_height_m",
)


class RecordError(ValueError):
    """A recording request that cannot be carried out (bad scenario, clashing output)."""


# --- drawing the randomized parameters ------------------------------------------------------


def draw_in(rng: np.random.Generator, r: Range) -> float:
    """A value uniform in the training range [lo, hi]."""
    return float(rng.uniform(r.lo, r.hi))


def outside_bands(r: Range, floor: float | None = None) -> list[tuple[float, float]]:
    """The intervals test values are drawn from: beyond both ends of [lo, hi].

    With w = hi - lo: [lo - 0.5 w, lo - 0.1 w] and [hi + 0.1 w, hi + 0.5 w]; a band that
    reaches below `floor` (the quantity's physical bound) is left out. A range of width 0 has
    nothing beyond it: its only band is the value itself.
    """
    w = r.hi - r.lo
    if w <= 0.0:
        return [(r.lo, r.lo)]
    bands = [
        (r.lo - TEST_BAND_REACH * w, r.lo - TEST_BAND_GAP * w),
        (r.hi + TEST_BAND_GAP * w, r.hi + TEST_BAND_REACH * w),
    ]
    return [b for b in bands if floor is None or b[0] > floor]


def draw_out(rng: np.random.Generator, r: Range, floor: float | None = None) -> float:
    """A value outside the training range (see `outside_bands`), each band equally likely."""
    bands = outside_bands(r, floor)
    if not bands:
        raise RecordError(f"no test values beyond [{r.lo}, {r.hi}] above the bound {floor}")
    lo, hi = bands[int(rng.integers(len(bands)))] if len(bands) > 1 else bands[0]
    return float(rng.uniform(lo, hi))


def _unit_vector(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / max(float(np.linalg.norm(v)), 1e-12)


@dataclass(frozen=True)
class CameraDraw:
    """How one recorded camera is moved from its nominal viewpoint."""

    view: int  # index of the nominal camera in the scenario's [[cameras]]
    jitter_m: float  # [m] distance the camera position moves
    pos_shift_m: tuple[float, float, float]  # [m] jitter_m times a random unit vector
    look_at_shift_m: tuple[float, float, float]  # [m] jitter_m / 2 times another unit vector


@dataclass(frozen=True)
class EpisodeDraw:
    """The randomized parameters of one episode (what `draw_episode` picked).

    Tissue and camera parameters come from the training ranges, or for the test set from
    outside them (`outside_bands`); lights and the tool path always from the training ranges.
    """

    split: str  # "train" or "test"
    youngs_modulus_Pa: float  # [Pa]
    thickness_m: float  # [m]
    tissue_offset_m: tuple[float, float]  # [m] shift of the tissue in world x, y
    tissue_yaw_rad: float  # [rad] added to the scenario's yaw
    cameras: tuple[CameraDraw, ...]  # one per recorded camera
    light_scale: float  # [-] multiplies every light's diffuse and specular intensity
    depth_scale: float  # [-] multiplies press depths (forces) and pull distances
    path_offset_m: tuple[float, float]  # [m] shift of every approach target, slave x, y
    speed_scale: float  # [-] every task duration is divided by it
    sim_seed: int  # seeds the simulation (sensor noise, arm model mismatch)
    drag_yaw_rad: float = 0.0  # [rad] turns every pull direction about the vertical axis
    tissue_height_m: float = 0.0  # [m] shift of the tissue surface in world z
    inside: tuple[str, ...] = ()  # test set: the TEST_OUTSIDE_KEYS drawn inside their ranges


def check_inside(keys: Iterable[str]) -> tuple[str, ...]:
    """`keys` as a sorted tuple of TEST_OUTSIDE_KEYS, without repeats.

    Raises:
        RecordError: A key is not one the test set draws outside its range.
    """
    out = sorted(set(keys))
    bad = [k for k in out if k not in TEST_OUTSIDE_KEYS]
    if bad:
        raise RecordError(
            f"--inside: {', '.join(map(repr, bad))} not drawn outside by the test set; "
            f"choose from {', '.join(TEST_OUTSIDE_KEYS)}"
        )
    return tuple(out)


def draw_episode(
    rec: RecordConfig,
    n_views: int,
    seed: int,
    index: int,
    test_set: bool,
    all_views: bool,
    inside: Iterable[str] = (),
) -> EpisodeDraw:
    """Draw episode `index`'s parameters from an RNG seeded by (seed, index, split).

    Args:
        rec: The scenario's randomization ranges.
        n_views: Nominal cameras in the scenario.
        seed: The recorder's seed.
        index: Episode number within the recording.
        test_set: Draw tissue and camera parameters outside the ranges.
        all_views: Record every camera (else one view, chosen at random).
        inside: Test set only: these TEST_OUTSIDE_KEYS are drawn inside their ranges, from
            an RNG of their own, so every other value is the one the plain test set of the
            same seed draws (a paired set that differs in these parameters alone).

    Raises:
        RecordError: `inside` names another key, or is given without `test_set`.
    """
    keep_in = check_inside(inside)
    if keep_in and not test_set:
        raise RecordError("--inside applies to a test set (--test-set) only")
    split = "test" if test_set else "train"
    rng = np.random.default_rng(np.random.SeedSequence([seed, index, _SPLIT_TAG[split]]))
    own = {
        k: np.random.default_rng(np.random.SeedSequence([seed, index, _SPLIT_TAG[split], 2 + j]))
        for j, k in enumerate(TEST_OUTSIDE_KEYS)
        if k in keep_in
    }

    def tissue_or_camera(name: str) -> float:
        r: Range = getattr(rec, name)
        if not test_set:
            return draw_in(rng, r)
        value = draw_out(rng, r, _FLOOR.get(name))  # drawn either way: the stream stays paired
        return draw_in(own[name], r) if name in own else value

    youngs = tissue_or_camera("youngs_modulus_Pa")
    thickness = tissue_or_camera("thickness_m")
    offset_xy = (tissue_or_camera("tissue_offset_m"), tissue_or_camera("tissue_offset_m"))
    yaw = tissue_or_camera("tissue_yaw_rad")
    views = list(range(n_views)) if all_views else [int(rng.integers(n_views))]
    cams = []
    for v in views:
        jitter = tissue_or_camera("camera_jitter_m")
        cams.append(
            CameraDraw(
                view=v,
                jitter_m=jitter,
                pos_shift_m=_tuple3(jitter * _unit_vector(rng)),
                look_at_shift_m=_tuple3(0.5 * jitter * _unit_vector(rng)),
            )
        )
    return EpisodeDraw(
        split=split,
        youngs_modulus_Pa=youngs,
        thickness_m=thickness,
        tissue_offset_m=offset_xy,
        tissue_yaw_rad=yaw,
        cameras=tuple(cams),
        light_scale=draw_in(rng, rec.light_scale),
        depth_scale=draw_in(rng, rec.depth_scale),
        path_offset_m=(draw_in(rng, rec.path_offset_m), draw_in(rng, rec.path_offset_m)),
        speed_scale=draw_in(rng, rec.speed_scale),
        sim_seed=int(rng.integers(2**31 - 1)),
        # drawn last, so the draws above keep their values for a given seed
        drag_yaw_rad=draw_in(rng, rec.drag_yaw_rad),
        tissue_height_m=tissue_or_camera("tissue_height_m"),
        inside=keep_in,
    )


def _tuple3(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


# --- applying a draw to a scenario ----------------------------------------------------------


def _scaled_task(
    task: list[dict[str, Any]], draw: EpisodeDraw, path_shift_master_m: np.ndarray
) -> list[dict[str, Any]]:
    """The task with durations, depths and approach targets randomized.

    A press directly followed by a grasp is the descent that puts the jaws into the tissue;
    its depth is kept so the grasp still finds tissue.
    """
    out = []
    for i, prim in enumerate(task):
        p = dict(prim)
        kind = p["type"]
        nxt = task[i + 1]["type"] if i + 1 < len(task) else ""
        if p.get("duration_s") is not None:  # a palpation given in cycles keeps its length
            p["duration_s"] = p["duration_s"] / draw.speed_scale
        if kind == "approach":
            p["target_m"] = [
                float(a + b) for a, b in zip(p["target_m"], path_shift_master_m, strict=True)
            ]
        elif kind == "press" and nxt != "grasp":
            for key in ("depth_m", "force_N"):
                if p.get(key) is not None:
                    p[key] = p[key] * draw.depth_scale
        elif kind == "pull":
            p["distance_m"] = p["distance_m"] * draw.depth_scale
            if draw.drag_yaw_rad and p.get("direction") is not None:
                p["direction"] = _yawed(p["direction"], draw.drag_yaw_rad)
        elif kind == "palpate":
            p["amplitude_m"] = p["amplitude_m"] * draw.depth_scale
        out.append(p)
    return out


def _yawed(direction: list[float], yaw_rad: float) -> list[float]:
    """`direction` turned by `yaw_rad` about the vertical (z) axis."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    x, y, z = (float(v) for v in direction)
    return [c * x - s * y, s * x + c * y, z]


def randomized_scenario(
    scn: Scenario, draw: EpisodeDraw, camera_size: tuple[int, int] | None = None
) -> Scenario:
    """`scn` with the draw applied, validated again (so every value obeys the scenario bounds).

    The recorder always runs lockstep with the `zero` estimator in process on camera 0.

    Args:
        scn: The nominal scenario.
        draw: What to change.
        camera_size: (width, height) [px] of every recorded camera; None keeps the scenario's.
    """
    data = to_dict(scn)
    data.pop("source", None)
    t = data["tissue"]
    t["youngs_modulus_Pa"] = draw.youngs_modulus_Pa
    t["thickness_m"] = draw.thickness_m
    t["pos_m"] = [
        t["pos_m"][0] + draw.tissue_offset_m[0],
        t["pos_m"][1] + draw.tissue_offset_m[1],
        t["pos_m"][2] + draw.tissue_height_m,
    ]
    t["yaw_rad"] = t["yaw_rad"] + draw.tissue_yaw_rad
    cams = []
    for cd in draw.cameras:
        c = dict(data["cameras"][cd.view])
        c["pos_m"] = [a + b for a, b in zip(c["pos_m"], cd.pos_shift_m, strict=True)]
        c["look_at_m"] = [a + b for a, b in zip(c["look_at_m"], cd.look_at_shift_m, strict=True)]
        if camera_size is not None:
            c["width"], c["height"] = camera_size
        cams.append(c)
    data["cameras"] = cams
    for light in data["lights"]:
        light["diffuse"] = min(2.0, light["diffuse"] * draw.light_scale)
        light["specular"] = min(2.0, light["specular"] * draw.light_scale)
    k_p = scn.scaling.position_scale
    r_slave_master = np.asarray(scn.scaling.rotation_slave_master, dtype=float)
    shift_slave = np.array([draw.path_offset_m[0], draw.path_offset_m[1], 0.0])
    shift_master = r_slave_master.T @ shift_slave / k_p
    data["task"] = _scaled_task(data["task"], draw, shift_master)
    if data.get("duration_s", 0.0) > 0.0:
        data["duration_s"] = data["duration_s"] / draw.speed_scale
    data["seed"] = draw.sim_seed
    est = data["estimator"]
    est.update(name="zero", model="", options={}, endpoint="", camera=0)
    data["clock"]["kind"] = "lockstep"
    data["clock"]["latency_ms"] = 0.0
    return scenario_from_dict(data, scn.source)


# --- planning -------------------------------------------------------------------------------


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
        RecordError: A scenario cannot be labelled push/pull or has no [record] table, or
            the request is invalid.
        ConfigError, FileNotFoundError: A scenario file is bad or missing.
    """
    if req.episodes < 1:
        raise RecordError(f"--episodes must be at least 1, got {req.episodes}")
    if req.seed < 0:
        raise RecordError(f"--seed must be >= 0, got {req.seed}")
    if req.workers < 1:
        raise RecordError(f"--workers must be at least 1, got {req.workers}")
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
            )
        )
    return plans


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
    from estimator.estimators.zero import ZeroEstimator
    from teleop.estimator_link import InProcessLink
    from teleop.runner import TeleopLoop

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
    peak = 0.0
    # The writer opens first and closes last: an exception anywhere in between (or SIGTERM,
    # see _worker_init) deletes the .tmp and leaves no episode file.
    with EpisodeWriter(
        plan.path,
        meta,
        compression=plan.compression,
        compression_level=plan.compression_level,
        overwrite=True,
    ) as w:
        loop = TeleopLoop(
            scn,
            InProcessLink(ZeroEstimator()),
            seed=scn.seed,
            progress=False,
            on_observation=w.append_observation,
            all_cameras=plan.all_views,
            replay_budget_bytes=0,  # an in-process zero estimator cannot die: no replay history
        )
        try:
            log = loop.run()
        finally:
            loop.close()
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


def _raise_exit(signum: int, frame: FrameType | None) -> None:
    raise SystemExit(128 + signum)


def exit_on_sigterm() -> None:
    """Turn SIGTERM into SystemExit, so an episode being written is unwound and its .tmp
    deleted (the default action kills the process on the spot)."""
    signal.signal(signal.SIGTERM, _raise_exit)


def _worker_init() -> None:
    exit_on_sigterm()  # Pool.terminate() sends SIGTERM
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    # One llvmpipe raster thread per worker: the workers already fill the cores.
    os.environ.setdefault("LP_NUM_THREADS", "1")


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
    if info.meta.scenario_toml != plan.scenario_toml or info.meta.task != plan.task:
        raise RecordError(
            f"{plan.path} exists but was recorded with other settings (scenario, seed, camera "
            f"size or views differ); delete it or record into another --out"
        )
    return True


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


def _run_pool(plans: list[EpisodePlan], workers: int) -> Iterator[EpisodeResult]:
    ctx = multiprocessing.get_context("spawn")  # a fresh interpreter: no forked GL state
    pool = ctx.Pool(min(workers, len(plans)), initializer=_worker_init)
    try:
        yield from pool.imap_unordered(record_episode, plans)
        pool.close()
    except BaseException:
        pool.terminate()  # workers abort their episodes (SIGTERM -> SystemExit)
        raise
    finally:
        pool.join()


def record_dataset(
    req: RecordRequest, on_result: Callable[[EpisodeResult], None] | None = None
) -> RecordSummary:
    """Record the episodes of `req` that `req.out` does not hold yet.

    One worker records in this process; more run in spawned processes. Episodes are
    independent of the worker count (each one's parameters come from its index).
    """
    from teleop.session import check_out_dir

    plans = plan_episodes(req)
    check_out_dir(req.out)
    req.out.mkdir(parents=True, exist_ok=True)
    todo = [p for p in plans if not existing_episode(p)]
    skipped = tuple(p.episode_id for p in plans if p not in todo)
    for p in todo:  # leftovers of a killed run of the same episodes
        with contextlib.suppress(FileNotFoundError):
            p.path.with_name(p.path.name + ".tmp").unlink()
    t0 = time.perf_counter()
    results: list[EpisodeResult] = []
    bar = tqdm(
        total=len(plans),
        initial=len(skipped),
        desc=f"record {req.out}",
        unit="episode",
        disable=not req.progress,
        file=sys.stderr,
        dynamic_ncols=True,
    )
    try:
        it: Iterator[EpisodeResult]
        if req.workers == 1 or len(todo) <= 1:
            it = (record_episode(p) for p in todo)
        else:
            it = _run_pool(todo, req.workers)
        for r in it:
            results.append(r)
            bar.set_postfix_str(f"{r.episode_id} {r.wall_s:.0f} s", refresh=False)
            bar.update(1)
            if on_result is not None:
                on_result(r)
    finally:
        bar.close()
    order = {p.episode_id: p.index for p in plans}
    tasks: dict[str, int] = {}
    for p in plans:
        tasks[p.task] = tasks.get(p.task, 0) + 1
    return RecordSummary(
        out=req.out,
        recorded=tuple(sorted(results, key=lambda r: order[r.episode_id])),
        skipped=skipped,
        wall_s=time.perf_counter() - t0,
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


__all__ = [
    "CameraDraw",
    "EpisodeDraw",
    "EpisodePlan",
    "EpisodeResult",
    "RecordError",
    "RecordRequest",
    "RecordSummary",
    "check_record_table",
    "draw_episode",
    "draw_in",
    "draw_out",
    "episode_id",
    "existing_episode",
    "exit_on_sigterm",
    "parse_size",
    "plan_episodes",
    "randomized_scenario",
    "record_dataset",
    "record_episode",
    "task_label",
    "outside_bands",
]

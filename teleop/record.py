"""Recording training data: randomized scripted push and pull runs, one HDF5 file per episode.

`plan_episodes` turns scenario files, a seed and a count into `EpisodePlan`s without
simulating anything: episode i takes scenario ``i % len(scenarios)`` and draws its tissue,
cameras, lights and tool path from the scenario's ``[record]`` ranges with an RNG seeded from
(seed, i, split), so the data depend on neither the worker count nor the order episodes
finish in. `record_episode` runs one plan through the haptic loop (`TeleopLoop`, estimator
`zero` in process: the recorder logs the slave, it does not evaluate feedback) and writes
every observation with `EpisodeWriter` (atomic: a crash leaves no ``.h5``). `record_dataset`
locks the output directory (`lock_out_dir`), skips episodes that exist, runs the rest on
spawned workers (`_run_pool`) and reports. Ctrl-C, SIGTERM, an error or a worker that dies
stop every worker, which deletes its episode's .tmp; workers stop by themselves when the
recorder dies (`check_stop`).

The ranges, the test-set rule and the default recipe are written down in docs/dataset.md.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import json
import math
import multiprocessing
import os
import pickle
import signal
import sys
import threading
import time
import tomllib
import traceback
from collections.abc import Callable, Generator, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any, NoReturn

import numpy as np
from tqdm import tqdm

from estimator.dataset import (
    DRAW_PREFIX,
    EPISODE_SUFFIXES,
    TASKS,
    EpisodeMeta,
    EpisodeWriter,
    episode_info,
    software_versions,
    temporary_path,
)
from estimator.exceptions import DatasetError
from robots.config import to_dict
from teleop.scenario import Range, RecordConfig, Scenario, load_scenario, scenario_from_dict

if TYPE_CHECKING:
    from estimator.observation import Observation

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
    from estimator.estimators.zero import ZeroEstimator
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
            InProcessLink(ZeroEstimator()),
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


# --- stopping: signals, the out-directory lock, worker processes ----------------------------

#: Lock file a recorder holds in its --out while it writes there (docs/dataset.md).
LOCK_NAME = ".teleop-record.lock"
#: [s] How long a recorder waits for the processes of an earlier one in the same --out to go
#: before refusing: workers whose recorder was just killed need a moment to unwind.
LOCK_WAIT_S = 5.0
#: [s] How long workers get to unwind their episodes after SIGTERM before they are killed.
STOP_WAIT_S = 5.0
#: [s] The recorder looks at its workers and at signals at least this often.
_POLL_S = 0.5

_stop_signum: int | None = None  # the stop signal received (see check_stop)
_parent_pid: int | None = None  # in a worker: the recorder's pid; another parent means it died


class RecordWorkerError(RuntimeError):
    """A worker process died without reporting (killed, or crashed below Python)."""


class _WorkerTraceback(Exception):
    """Where, in a worker, the error re-raised by the recorder came from (its __cause__)."""


def _raise_stop(signum: int) -> NoReturn:
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise SystemExit(128 + signum)


def _on_stop_signal(signum: int, frame: FrameType | None) -> None:
    global _stop_signum
    _stop_signum = signum
    _raise_stop(signum)


def _remember_stop_signal(signum: int, frame: FrameType | None) -> None:
    global _stop_signum
    _stop_signum = signum


def check_stop() -> None:
    """Raise again for a stop signal received earlier, or, in a worker, if the recorder died.

    Python drops an exception raised by a signal handler while a weakref callback or
    ``__del__`` runs (it prints "Exception ignored"); the recorder calls this at every
    observation and before an episode is renamed into place, so a stop is never lost.
    """
    if _stop_signum is not None:
        _raise_stop(_stop_signum)
    if _parent_pid is not None and os.getppid() != _parent_pid:
        raise SystemExit(
            f"teleop record worker {os.getpid()}: the recorder (pid {_parent_pid}) is gone"
        )


def exit_on_sigterm() -> None:
    """Turn SIGTERM into SystemExit, so an episode being written is unwound and its .tmp
    deleted (the default action kills the process on the spot)."""
    signal.signal(signal.SIGTERM, _on_stop_signal)


@contextlib.contextmanager
def _stop_signals() -> Iterator[None]:
    """Ctrl-C raises KeyboardInterrupt as usual and is remembered for `check_stop`."""
    global _stop_signum
    _stop_signum = None  # a stop seen by an earlier recording in this process is not ours
    ours = threading.current_thread() is threading.main_thread() and (
        signal.getsignal(signal.SIGINT) is signal.default_int_handler
    )
    previous = signal.signal(signal.SIGINT, _on_stop_signal) if ours else None
    try:
        yield
    finally:
        if ours:
            signal.signal(signal.SIGINT, previous)


@contextlib.contextmanager
def _signals_only_remembered() -> Iterator[None]:
    """SIGINT and SIGTERM only remembered, not raised: a second Ctrl-C must not cut short the
    stopping of the workers (which is bounded by STOP_WAIT_S)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, _remember_stop_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _lock_holders(fd: int) -> str:
    """The live processes a lock file names (``pid 12 teleop record, pid 13 worker``)."""
    os.lseek(fd, 0, os.SEEK_SET)
    alive = []
    for line in os.read(fd, 65536).decode(errors="replace").splitlines():
        pid_text, _, role = line.partition(" ")
        if not pid_text.isdigit():
            continue
        try:
            os.kill(int(pid_text), 0)
        except ProcessLookupError:
            continue
        except PermissionError:
            pass  # alive, someone else's
        alive.append(f"pid {pid_text} {role}".strip())
    return ", ".join(alive) or "pid unknown"


def _is_the_file(fd: int, path: Path) -> bool:
    try:
        return os.stat(path).st_ino == os.fstat(fd).st_ino
    except FileNotFoundError:
        return False


@contextlib.contextmanager
def lock_out_dir(out: Path, wait_s: float) -> Iterator[Path]:
    """Hold `out`'s lock file (LOCK_NAME) while recording there; yields its path.

    The recorder takes it exclusively, then shared, and each of its workers shared as well,
    so another recorder's exclusive try fails while any process of this one lives (workers
    whose recorder was killed included). The file names their pids; the kernel drops the
    locks of dead processes, so a file left by ``kill -9`` stops no one.

    Raises:
        RecordError: Another recorder's processes still hold it after `wait_s` [s].
    """
    path = out / LOCK_NAME
    deadline = time.monotonic() + wait_s
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holders = _lock_holders(fd)
            os.close(fd)
            if time.monotonic() >= deadline:
                raise RecordError(
                    f"another teleop record appears to be writing into {out} ({holders}); "
                    "wait for it to end or stop it, or record into another --out"
                ) from None
            time.sleep(0.1)
            continue
        if _is_the_file(fd, path):
            break
        os.close(fd)  # a recorder that just finished deleted it: lock the new one
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()} teleop record\n".encode())
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)  # now the workers can join
        except BlockingIOError:  # another recorder slipped in while the lock was converted
            raise RecordError(f"another teleop record started writing into {out}") from None
        yield path
    finally:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()  # before closing: a recorder waiting on this file sees it go
        os.close(fd)


def _join_lock(path: Path) -> int:
    """A worker's shared hold on its recorder's lock file (kept open until it exits)."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_APPEND)
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except (FileNotFoundError, BlockingIOError):  # the recorder is gone, another one holds it
        raise SystemExit(
            f"teleop record worker {os.getpid()}: {path} is not its recorder's"
        ) from None
    os.write(fd, f"{os.getpid()} worker\n".encode())
    return fd


def _die_with_parent() -> None:
    """Have Linux send this process SIGTERM when the recorder dies, even by ``kill -9``
    (elsewhere `check_stop` notices the new parent pid at the next observation)."""
    if sys.platform.startswith("linux"):
        pr_set_pdeathsig = 1  # <sys/prctl.h>
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)
    check_stop()  # it may have died before the request


def _worker_main(conn: Connection, parent_pid: int, lock_path: Path) -> None:
    """A worker process: record the plans `conn` brings until it brings None or closes."""
    global _parent_pid
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the recorder's to handle
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # blocked since the spawn
    exit_on_sigterm()  # the recorder stops workers with SIGTERM
    _parent_pid = parent_pid
    _die_with_parent()
    lock_fd = _join_lock(lock_path)  # noqa: F841  (held until the process exits)
    # One llvmpipe raster thread per worker: the workers already fill the cores.
    os.environ.setdefault("LP_NUM_THREADS", "1")
    while True:
        try:
            plan = conn.recv()
        except EOFError:
            return  # the recorder is gone
        if plan is None:
            return
        try:
            reply: tuple[Any, ...] = ("done", record_episode(plan))
        except Exception as e:
            reply = ("error", _picklable(e), traceback.format_exc())
        conn.send(reply)


def _picklable(e: Exception) -> Exception:
    try:
        pickle.dumps(e)
    except Exception:
        return RuntimeError(f"{type(e).__name__}: {e}")
    return e


@dataclass
class _Worker:
    """A worker process, the recorder's end of its pipe and the episode it records."""

    process: BaseProcess
    conn: Connection
    plan: EpisodePlan | None = None

    def give(self, plan: EpisodePlan) -> None:
        self.plan = plan
        try:
            self.conn.send(plan)
        except OSError:  # its end is closed: it died
            raise self.died() from None

    def died(self) -> RecordWorkerError:
        self.process.join(1.0)  # it is exiting: let its exit code come in
        code = self.process.exitcode
        how = (
            "still running, its pipe closed"
            if code is None
            else f"killed by {signal.Signals(-code).name}"
            if code < 0
            else f"exit code {code}"
        )
        eid = self.plan.episode_id if self.plan is not None else "?"
        return RecordWorkerError(
            f"worker pid {self.process.pid} died while recording {eid} ({how}); its output, "
            "if any, is above. Finished episodes are kept: run the same command to record "
            "the rest"
        )


def _start_workers(pool: list[_Worker], n: int, lock_path: Path) -> None:
    """Start `n` workers, appending each to `pool` (so that all started ones get stopped)."""
    ctx = multiprocessing.get_context("spawn")  # a fresh interpreter: no forked GL state
    # Spawned with SIGINT blocked, which they inherit: a Ctrl-C while a worker is still
    # importing would kill it with a traceback. The recorder still gets it (any thread).
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        for _ in range(n):
            mine, theirs = ctx.Pipe()
            proc = ctx.Process(
                target=_worker_main, args=(theirs, os.getpid(), lock_path), daemon=True
            )
            pool.append(_Worker(proc, mine))
            proc.start()
            theirs.close()
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


def _stop_workers(pool: list[_Worker], terminate: bool) -> None:
    """Wait for the workers to exit, after SIGTERM if `terminate` (they unwind their episodes,
    deleting the .tmp); SIGKILL those still there after STOP_WAIT_S (a .tmp stays, which the
    next run deletes)."""
    with _signals_only_remembered():
        started = [w for w in pool if w.process.pid is not None]
        if terminate:
            for w in started:
                if w.process.is_alive():
                    w.process.terminate()
        deadline = time.monotonic() + STOP_WAIT_S
        for w in started:
            w.process.join(max(0.0, deadline - time.monotonic()))
        for w in started:
            if w.process.is_alive():
                w.process.kill()
                w.process.join()
        for w in pool:
            w.conn.close()


def _run_pool(
    plans: list[EpisodePlan], workers: int, lock_path: Path
) -> Generator[EpisodeResult, None, None]:
    """Record `plans` on spawned workers, yielding results as they come.

    Any exception here (an episode's error, Ctrl-C, SIGTERM, a worker that died, the caller
    closing the generator) stops every worker before it propagates.
    """
    todo = list(plans)
    pool: list[_Worker] = []
    finished = False
    try:
        _start_workers(pool, min(workers, len(plans)), lock_path)
        for w in pool:
            w.give(todo.pop(0))
        while busy := [w for w in pool if w.plan is not None]:
            wait([w.conn for w in busy] + [w.process.sentinel for w in busy], timeout=_POLL_S)
            check_stop()
            for w in busy:
                if w.conn.poll():  # a reply first: a worker may reply and die at once
                    try:
                        reply = w.conn.recv()
                    except EOFError:
                        raise w.died() from None
                    if reply[0] == "error":
                        raise reply[1] from _WorkerTraceback(reply[2])
                    w.plan = None
                    if todo:
                        w.give(todo.pop(0))
                    yield reply[1]
                elif not w.process.is_alive():
                    raise w.died()
        for w in pool:
            with contextlib.suppress(OSError):  # one that died after its last reply
                w.conn.send(None)
        finished = True
    finally:
        _stop_workers(pool, terminate=not finished)
    check_stop()  # a Ctrl-C while they were exiting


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

    One worker records in this process; more run in spawned processes. Episodes are
    independent of the worker count (each one's parameters come from its index).

    Raises:
        RecordError: The request is invalid, a file in `req.out` is in the way, or another
            recorder is writing into `req.out` (see `lock_out_dir`).
        RecordWorkerError: A worker process died.
    """
    from teleop.session import check_out_dir

    plans = plan_episodes(req)
    check_out_dir(req.out)
    req.out.mkdir(parents=True, exist_ok=True)
    with lock_out_dir(req.out, LOCK_WAIT_S) as lock_path, _stop_signals():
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
        if req.workers == 1 or len(todo) <= 1:
            it = (record_episode(p) for p in todo)
        else:
            it = _run_pool(todo, req.workers, lock_path)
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


__all__ = [
    "CameraDraw",
    "EpisodeDraw",
    "EpisodePlan",
    "EpisodeResult",
    "RecordError",
    "RecordRequest",
    "RecordSummary",
    "RecordWorkerError",
    "check_record_table",
    "draw_episode",
    "draw_in",
    "draw_out",
    "episode_id",
    "existing_episode",
    "check_stop",
    "exit_on_sigterm",
    "lock_out_dir",
    "parse_size",
    "plan_episodes",
    "randomized_scenario",
    "record_dataset",
    "record_episode",
    "task_label",
    "outside_bands",
]

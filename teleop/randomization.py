"""Randomizing a recording scenario: drawing tissue, cameras, lights and tool path from its
``[record]`` ranges, inside them for training and in bands beyond them for a test set
(docs/dataset.md)."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from robots.config import to_dict
from teleop.record_errors import RecordError
from teleop.scenario import Range, RecordConfig, Scenario, scenario_from_dict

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

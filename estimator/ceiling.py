"""How well can Fz be told from the true tool-tissue geometry? A reference for estimator PCCs.

An estimator sees the tool's pose and the video, never the tissue's stiffness. This module
asks what the force's PCC would be for an estimator that knew the geometry *exactly*: how
deep the tip is below the true tissue surface and, once the jaws closed on tissue, how far it
lifted the grasped point. It fits Fz by least squares on polynomials (degree 3) of those two
quantities, per task, and reports the PCC of the fit, optionally also with the true stiffness
E / thickness as a factor (what no estimator here can know).

The surface height, Young's modulus and thickness come from the scenario stored in every
episode file (`tissue.pos_m`, `youngs_modulus_Pa`, `thickness_m`), so the reference needs no
frames. A fit on the data it scores (the default) is optimistic; `fit` on other episodes
(e.g. the training set, scoring the test set) is an honest static estimator with an oracle
for the surface.
"""

from __future__ import annotations

import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from estimator.dataset import DatasetError, list_episodes, read_episode

FloatArray = npt.NDArray[np.float64]

#: Grasper opening below which the jaws count as closed (X_tool's last entry, 1 = open).
CLOSED_BELOW = 0.5
#: Degree of the polynomials in depth and lift.
DEGREE = 3


@dataclass(frozen=True)
class EpisodeGeometry:
    """One episode's true geometry and force.

    Attributes:
        task: "push" or "pull".
        depth_m: Depth of the tip below the tissue surface, 0 above it [m], (N,).
        lift_m: Height of the tip above where the jaws closed on tissue while they stay
            closed, else 0 [m], (N,).
        stiffness: Young's modulus over thickness [Pa/m] (what estimators cannot see).
        fz: Measured Fz [N], (N,).
    """

    task: str
    depth_m: FloatArray
    lift_m: FloatArray
    stiffness: float
    fz: FloatArray


def geometry_of(
    x_tool: npt.ArrayLike, surface_z_m: float, stiffness: float, fz: npt.ArrayLike, task: str
) -> EpisodeGeometry:
    """Depth below the surface and lift of a grasp, from X_tool (N, 8) and the surface height.

    A grasp starts where the jaws close with the tip below the surface (closing in the air, as
    the pushing task does first, grasps nothing) and ends when they open.
    """
    x = np.asarray(x_tool, np.float64)
    if x.ndim != 2 or x.shape[1] < 8:
        raise ValueError(f"x_tool must be (N, 8), got {x.shape}")
    z, closed = x[:, 2], x[:, 7] < CLOSED_BELOW
    depth = np.maximum(surface_z_m - z, 0.0)
    lift = np.zeros_like(z)
    grasp_z: float | None = None
    for t in range(len(z)):
        if closed[t] and (t == 0 or not closed[t - 1]):
            grasp_z = float(z[t]) if z[t] < surface_z_m else None
        elif not closed[t]:
            grasp_z = None
        if grasp_z is not None:
            lift[t] = z[t] - grasp_z
    return EpisodeGeometry(task, depth, lift, float(stiffness), np.asarray(fz, np.float64))


def design(
    geoms: Sequence[EpisodeGeometry], with_stiffness: bool, stiffness_scale: float = 1.0
) -> FloatArray:
    """Regressors: 1, depth^1..3, lift^1..3 (depth and lift in cm), and with `with_stiffness`
    each of those times stiffness * stiffness_scale, stacked over the episodes."""
    rows = []
    for g in geoms:
        depth_cm, lift_cm = 100.0 * g.depth_m, 100.0 * g.lift_m
        cols = [np.ones_like(depth_cm)]
        cols += [depth_cm**k for k in range(1, DEGREE + 1)]
        cols += [lift_cm**k for k in range(1, DEGREE + 1)]
        if with_stiffness:
            cols += [c * (g.stiffness * stiffness_scale) for c in cols[1:]]
        rows.append(np.stack(cols, axis=1))
    return np.concatenate(rows)


def _pcc(a: FloatArray, b: FloatArray) -> float | None:
    if a.std() == 0.0 or b.std() == 0.0:
        return None
    return float(np.corrcoef(a, b)[0, 1])


def reference_pcc(
    scored: Sequence[EpisodeGeometry],
    fit: Sequence[EpisodeGeometry] | None = None,
    with_stiffness: bool = False,
) -> float | None:
    """PCC of Fz against its least-squares fit on `fit` (default: `scored` itself)."""
    if not scored:
        raise ValueError("no episodes to score")
    source = scored if fit is None else fit
    if not source:
        raise ValueError("no episodes to fit")
    scale = 1.0 / float(np.mean([g.stiffness for g in source]))  # keep columns comparable
    a_fit = design(source, with_stiffness, scale)
    a_score = design(scored, with_stiffness, scale)
    coef = np.linalg.lstsq(a_fit, np.concatenate([g.fz for g in source]), rcond=None)[0]
    return _pcc(a_score @ coef, np.concatenate([g.fz for g in scored]))


def read_geometry(path: str | Path) -> EpisodeGeometry:
    """An episode file's geometry: the tissue comes from its stored scenario."""
    ep = read_episode(path)
    try:
        tissue = tomllib.loads(ep.meta.scenario_toml)["tissue"]
        surface = float(tissue["pos_m"][2])
        stiffness = float(tissue["youngs_modulus_Pa"]) / float(tissue["thickness_m"])
    except (tomllib.TOMLDecodeError, KeyError, TypeError, ValueError, IndexError) as e:
        raise DatasetError(f"{path}: its scenario has no usable [tissue] table ({e})") from None
    return geometry_of(ep.x_tool, surface, stiffness, ep.wrench[:, 2], ep.meta.task)


def read_directory(directory: str | Path) -> list[EpisodeGeometry]:
    """Geometry of every episode in `directory` (raises DatasetError if there are none)."""
    paths = list_episodes(directory)
    if not paths:
        raise DatasetError(f"{directory}: no episode files (*.h5)")
    return [read_geometry(p) for p in paths]


def reference_table(
    scored: Sequence[EpisodeGeometry], fit: Sequence[EpisodeGeometry] | None = None
) -> dict[str, dict[str, float | None]]:
    """Per task ("push", "pull", as present): PCC of geometry and geometry + stiffness fits."""
    out: dict[str, dict[str, float | None]] = {}
    for task in ("push", "pull"):
        mine = [g for g in scored if g.task == task]
        if not mine:
            continue
        src = None if fit is None else [g for g in fit if g.task == task]
        if src is not None and not src:
            raise ValueError(f"no {task} episodes to fit")
        out[task] = {
            "geometry": reference_pcc(mine, src),
            "geometry_and_stiffness": reference_pcc(mine, src, with_stiffness=True),
            "episodes": len(mine),
        }
    return out

"""How well can Fz be told from the true tool-tissue geometry? A reference for estimator PCCs.

An estimator sees the tool's pose and the video, never the tissue's stiffness. This module
asks what the force's PCC would be for an estimator that knew the geometry *exactly*: how
deep the tip is below the true tissue surface and, once the jaws closed on tissue, how far it
lifted the grasped point. It fits Fz by least squares on polynomials of those two quantities,
per task, and reports the PCC of the fit, optionally also with the true stiffness
E / thickness as a factor (what no estimator here can know). The polynomials' degree is 1, 2
or 3, whichever scores best on the scored episodes: a cubic fitted on one set's depths can
swing away at depths outside them (docs/results/training_log.md gives the figures), and a
reference that a lower degree beats would understate what the geometry tells. Picking the
degree on the scored episodes makes the reference slightly optimistic, as a ceiling should be.

The surface height, Young's modulus and thickness come from the scenario stored in every
episode file (`tissue.pos_m`, `youngs_modulus_Pa`, `thickness_m`), so the reference needs no
frames. A fit on the data it scores (the default) is optimistic; `fit` on other episodes
(e.g. the training set, scoring the test set) is an honest static estimator with an oracle
for the surface.
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from estimator.data.episode_file import list_episodes, read_episode
from estimator.data.stored_scenario import stored_draw
from estimator.exceptions import DatasetError
from estimator.observation import FloatArray

#: Grasper opening below which the jaws count as closed (X_tool's last entry, 1 = open).
CLOSED_BELOW = 0.5
#: Degrees of the polynomials in depth and lift that the reference tries (it keeps the best).
DEGREES = (1, 2, 3)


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
        nominal_depth_m, nominal_lift_m: The same below the *nominal* surface, where the
            scenario put the tissue before its height was randomized: all that the tool data
            can tell of the depth (the video has to tell the rest).
    """

    task: str
    depth_m: FloatArray
    lift_m: FloatArray
    stiffness: float
    fz: FloatArray
    nominal_depth_m: FloatArray
    nominal_lift_m: FloatArray


def geometry_of(
    x_tool: npt.ArrayLike,
    surface_z_m: float,
    stiffness: float,
    fz: npt.ArrayLike,
    task: str,
    nominal_surface_z_m: float | None = None,
) -> EpisodeGeometry:
    """Depth below the surface and lift of a grasp, from X_tool (N, 8) and the surface height
    (and the same from the nominal surface height, by default the true one).

    A grasp starts where the jaws close with the tip below the surface (closing in the air, as
    the pushing task does first, grasps nothing) and ends when they open.
    """
    x = np.asarray(x_tool, np.float64)
    if x.ndim != 2 or x.shape[1] < 8:
        raise ValueError(f"x_tool must be (N, 8), got {x.shape}")
    depth, lift = _depth_and_lift(x, surface_z_m)
    if nominal_surface_z_m is None or nominal_surface_z_m == surface_z_m:
        nominal_depth, nominal_lift = depth, lift
    else:
        nominal_depth, nominal_lift = _depth_and_lift(x, nominal_surface_z_m)
    return EpisodeGeometry(
        task,
        depth,
        lift,
        float(stiffness),
        np.asarray(fz, np.float64),
        nominal_depth,
        nominal_lift,
    )


def _depth_and_lift(x: FloatArray, surface_z_m: float) -> tuple[FloatArray, FloatArray]:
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
    return depth, lift


def design(
    geoms: Sequence[EpisodeGeometry],
    with_stiffness: bool,
    stiffness_scale: float = 1.0,
    degree: int = 3,
    nominal: bool = False,
) -> FloatArray:
    """Regressors: 1, depth^1..degree, lift^1..degree (depth and lift in cm; below the nominal
    surface with `nominal`), and with `with_stiffness` each of those times
    stiffness * stiffness_scale, stacked over the episodes."""
    rows = []
    for g in geoms:
        depth, lift = (g.nominal_depth_m, g.nominal_lift_m) if nominal else (g.depth_m, g.lift_m)
        depth_cm, lift_cm = 100.0 * depth, 100.0 * lift
        cols = [np.ones_like(depth_cm)]
        cols += [depth_cm**k for k in range(1, degree + 1)]
        cols += [lift_cm**k for k in range(1, degree + 1)]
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
    degree: int = 3,
    nominal: bool = False,
) -> float | None:
    """PCC of Fz against its least-squares fit of polynomials of `degree` on `fit` (default:
    `scored` itself), of the geometry below the true surface or, with `nominal`, below the
    nominal one."""
    if degree < 1:
        raise ValueError(f"degree must be at least 1, got {degree}")
    if not scored:
        raise ValueError("no episodes to score")
    source = scored if fit is None else fit
    if not source:
        raise ValueError("no episodes to fit")
    scale = 1.0 / float(np.mean([g.stiffness for g in source]))  # keep columns comparable
    a_fit = design(source, with_stiffness, scale, degree, nominal)
    a_score = design(scored, with_stiffness, scale, degree, nominal)
    coef = np.linalg.lstsq(a_fit, np.concatenate([g.fz for g in source]), rcond=None)[0]
    return _pcc(a_score @ coef, np.concatenate([g.fz for g in scored]))


def surface_shift_m(scenario_toml: str) -> float:
    """How far the recorder moved the tissue surface up from its nominal height [m]: the draw's
    `tissue_height_m`, 0 for a scenario without a draw line (not recorded by `teleop record`).

    Raises:
        ValueError: The draw line is not a JSON object or its `tissue_height_m` not a number.
    """
    draw = stored_draw(scenario_toml)
    return 0.0 if draw is None else float(draw.get("tissue_height_m", 0.0))


def read_geometry(path: str | Path) -> EpisodeGeometry:
    """An episode file's geometry: the tissue comes from its stored scenario, the nominal
    surface from it and the recorder's draw line."""
    ep = read_episode(path)
    try:
        tissue = tomllib.loads(ep.meta.scenario_toml)["tissue"]
        surface = float(tissue["pos_m"][2])
        stiffness = float(tissue["youngs_modulus_Pa"]) / float(tissue["thickness_m"])
    except (tomllib.TOMLDecodeError, KeyError, TypeError, ValueError, IndexError) as e:
        raise DatasetError(f"{path}: its scenario has no usable [tissue] table ({e})") from None
    try:
        nominal = surface - surface_shift_m(ep.meta.scenario_toml)
    except (json.JSONDecodeError, TypeError, ValueError) as e:
        raise DatasetError(f"{path}: its scenario's draw line is damaged ({e})") from None
    return geometry_of(ep.x_tool, surface, stiffness, ep.wrench[:, 2], ep.meta.task, nominal)


def read_directory(directory: str | Path) -> list[EpisodeGeometry]:
    """Geometry of every episode in `directory` (raises DatasetError if there are none)."""
    paths = list_episodes(directory)
    if not paths:
        raise DatasetError(f"{directory}: no episode files (*.h5, *.hdf5)")
    return [read_geometry(p) for p in paths]


def best_reference(
    scored: Sequence[EpisodeGeometry],
    fit: Sequence[EpisodeGeometry] | None = None,
    with_stiffness: bool = False,
    nominal: bool = False,
) -> tuple[float | None, int | None, dict[int, float | None]]:
    """The best `reference_pcc` over `DEGREES`: (PCC, its degree, PCC per degree); the PCC and
    degree are None when no degree gives one (a constant Fz or fit)."""
    by_degree = {d: reference_pcc(scored, fit, with_stiffness, d, nominal) for d in DEGREES}
    scores = {d: v for d, v in by_degree.items() if v is not None}
    if not scores:
        return None, None, by_degree
    best = max(scores, key=lambda d: scores[d])
    return scores[best], best, by_degree


def reference_table(
    scored: Sequence[EpisodeGeometry], fit: Sequence[EpisodeGeometry] | None = None
) -> dict[str, dict[str, object]]:
    """Per task ("push", "pull", as present): the best PCC over `DEGREES` of the fits on the
    geometry, on the geometry + stiffness, and on the geometry below the nominal surface (what
    tool data alone tells), the degree that gave each, and every degree's PCC."""
    out: dict[str, dict[str, object]] = {}
    for task in ("push", "pull"):
        mine = [g for g in scored if g.task == task]
        if not mine:
            continue
        src = None if fit is None else [g for g in fit if g.task == task]
        if src is not None and not src:
            raise ValueError(f"no {task} episodes to fit")
        geo, geo_deg, geo_all = best_reference(mine, src)
        stiff, stiff_deg, stiff_all = best_reference(mine, src, with_stiffness=True)
        nom, nom_deg, nom_all = best_reference(mine, src, nominal=True)
        out[task] = {
            "geometry": geo,
            "geometry_and_stiffness": stiff,
            "episodes": len(mine),
            "geometry_degree": geo_deg,
            "geometry_and_stiffness_degree": stiff_deg,
            "geometry_by_degree": {str(d): v for d, v in geo_all.items()},
            "geometry_and_stiffness_by_degree": {str(d): v for d, v in stiff_all.items()},
            "nominal_surface": nom,
            "nominal_surface_degree": nom_deg,
            "nominal_surface_by_degree": {str(d): v for d, v in nom_all.items()},
        }
    return out

"""Tests of the geometric Fz reference (estimator.ceiling, `estimator ceiling`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from estimator.analysis.ceiling import (
    EpisodeGeometry,
    best_reference,
    geometry_of,
    reference_pcc,
    reference_table,
    surface_shift_m,
)
from estimator.cli import main

SURFACE = 0.1


def x_tool(z: np.ndarray, opening: np.ndarray) -> np.ndarray:
    x = np.zeros((len(z), 8))
    x[:, 2], x[:, 5], x[:, 7] = z, -1.0, opening
    return x


def pressing(stiffness: float, n: int = 200) -> EpisodeGeometry:
    """Presses 6 mm into a linear tissue: Fz = -stiffness * depth (jaws closed in the air)."""
    z = SURFACE + 0.005 - 0.011 * np.sin(np.linspace(0, np.pi, n))
    depth = np.maximum(SURFACE - z, 0.0)
    return geometry_of(x_tool(z, np.zeros(n)), SURFACE, stiffness, -stiffness * depth, "push")


def test_depth_is_below_the_surface_and_air_grasps_lift_nothing() -> None:
    g = pressing(100.0)
    assert g.depth_m.max() == pytest.approx(0.006, abs=1e-4) and g.depth_m.min() == 0.0
    assert not g.lift_m.any()  # the jaws closed 5 mm above the tissue


def test_lift_counts_from_where_the_jaws_closed_in_the_tissue() -> None:
    z = np.array([0.105, 0.097, 0.097, 0.100, 0.104, 0.104, 0.098])
    opening = np.array([1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0])
    g = geometry_of(x_tool(z, opening), SURFACE, 1.0, np.zeros(7), "pull")
    np.testing.assert_allclose(g.lift_m, [0, 0, 0, 0.003, 0.007, 0, 0], atol=1e-12)
    np.testing.assert_allclose(g.depth_m, [0, 0.003, 0.003, 0, 0, 0, 0.002], atol=1e-12)


def test_unknown_stiffness_caps_the_geometric_pcc() -> None:
    """One stiffness: geometry explains Fz exactly; stiffnesses 1:4 apart: it cannot, unless
    the stiffness is given."""
    same = [pressing(100.0) for _ in range(3)]
    assert reference_pcc(same) == pytest.approx(1.0, abs=1e-9)
    mixed = [pressing(k) for k in (50.0, 100.0, 200.0)]
    assert reference_pcc(mixed) < 0.97
    assert reference_pcc(mixed, with_stiffness=True) == pytest.approx(1.0, abs=1e-9)
    # fitted on soft tissue only, scoring stiff tissue keeps the shape: PCC is scale-free
    assert reference_pcc([pressing(200.0)], fit=[pressing(50.0)]) == pytest.approx(1.0, abs=1e-9)


def test_cli_refuses_an_empty_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["ceiling", str(tmp_path)]) == 2
    assert "no episode files" in capsys.readouterr().err


def strain_stiffening(stiffness: float, depth_mm: float, a_per_m: float) -> EpisodeGeometry:
    """A press `depth_mm` deep into Fz = -stiffness * d * (1 + a d)."""
    n = 200
    z = SURFACE + 0.002 - (0.002 + depth_mm / 1000.0) * np.sin(np.linspace(0, np.pi, n))
    d = np.maximum(SURFACE - z, 0.0)
    fz = -stiffness * d * (1.0 + a_per_m * d)
    return geometry_of(x_tool(z, np.zeros(n)), SURFACE, stiffness, fz, "push")


def test_the_reference_keeps_the_degree_that_does_not_swing_away_outside_the_fit() -> None:
    """A cubic fitted on shallow presses of mixed tissues bends away at twice their depth; the
    linear fit does not, and the reference is the better of them, naming its degree."""
    fit = [
        strain_stiffening(100, 3, 300),
        strain_stiffening(300, 4, -100),
        strain_stiffening(200, 2, 0),
    ]
    scored = [strain_stiffening(100, 8, 0), strain_stiffening(150, 8, 0)]
    cubic = reference_pcc(scored, fit, degree=3)
    linear = reference_pcc(scored, fit, degree=1)
    assert cubic is not None and linear is not None and linear > cubic + 0.1
    best, degree, by_degree = best_reference(scored, fit)
    assert best == max(v for v in by_degree.values() if v is not None) and best >= linear
    assert by_degree[degree] == best and set(by_degree) == {1, 2, 3}
    row = reference_table(scored, fit)["push"]
    assert row["geometry"] == best and row["geometry_degree"] == degree
    assert row["geometry_by_degree"] == {str(d): v for d, v in by_degree.items()}
    with pytest.raises(ValueError, match="degree"):
        reference_pcc(scored, fit, degree=0)


def test_the_nominal_surface_is_what_tool_data_tells_of_a_moved_tissue() -> None:
    """The same press into one tissue whose surface the recorder moved by -2, 0 and +2 mm: from
    the true surface the geometry explains Fz exactly, from the nominal one (where tool data
    believes the tissue is) it cannot."""
    n, k = 200, 300.0
    z = SURFACE + 0.005 - 0.013 * np.sin(np.linspace(0, np.pi, n))
    episodes = []
    for shift in (-0.002, 0.0, 0.002):
        fz = -k * np.maximum(SURFACE + shift - z, 0.0)
        x = x_tool(z, np.ones(n))
        episodes.append(geometry_of(x, SURFACE + shift, k, fz, "push", SURFACE))
    assert reference_pcc(episodes) == pytest.approx(1.0, abs=1e-9)
    assert reference_pcc(episodes, nominal=True) < 0.97
    row = reference_table(episodes)["push"]
    assert row["geometry"] == pytest.approx(1.0) and row["nominal_surface"] < 0.97
    # without a nominal surface the two are the same geometry
    g = geometry_of(x_tool(z, np.ones(n)), SURFACE, k, -k * np.maximum(SURFACE - z, 0.0), "push")
    np.testing.assert_array_equal(g.nominal_depth_m, g.depth_m)


def test_the_surface_shift_comes_from_the_recorders_draw_line() -> None:
    head = '# teleop record: episode 3\n# draw: {"split":"test","tissue_height_m":-0.0031}\n'
    assert surface_shift_m(head + 'name = "x"\n') == pytest.approx(-0.0031)
    assert surface_shift_m('name = "x"\n') == 0.0  # a scenario not made by the recorder
    assert surface_shift_m('# draw: {"split":"train"}\n') == 0.0  # recorded before the key
    with pytest.raises(ValueError):
        surface_shift_m("# draw: {not json\n")
    with pytest.raises(ValueError, match="not a JSON object"):
        surface_shift_m("# draw: [1, 2]\n")


def _write_pressing_episodes(directory: Path) -> list[str]:
    """Four recorded-like pushing episodes: one press each into tissues whose surface the
    "recorder" moved by -3 .. +3 mm (its draw line says so) and whose stiffness differs."""
    from estimator.data.episode_file import EpisodeMeta, EpisodeWriter

    n, ids = 120, []
    z = SURFACE + 0.006 - 0.012 * np.sin(np.linspace(0, np.pi, n))
    for i, (shift, k) in enumerate(
        [(-0.003, 200.0), (-0.001, 300.0), (0.001, 250.0), (0.003, 350.0)]
    ):
        surface = SURFACE + shift
        scenario = (
            f'# draw: {{"split":"test","tissue_height_m":{shift}}}\n'
            f"[tissue]\npos_m = [0.5, 0.0, {surface}]\nyoungs_modulus_Pa = {k * 20}\n"
            "thickness_m = 0.02\n"
        )
        meta = EpisodeMeta("push", f"push_{i}", i, 50.0, ("cam0",), scenario_toml=scenario)
        frame = np.zeros((8, 8, 3), np.uint8)
        with EpisodeWriter(directory / f"push_{i}.h5", meta) as w:
            for t in range(n):
                fz = -k * max(surface - z[t], 0.0)
                x = [0.5, 0.0, z[t], 0.0, 0.0, -1.0, 0.0, 1.0]
                w.append(
                    [frame],
                    x,
                    np.zeros(7),
                    np.zeros(7),
                    np.zeros(7),
                    [0, 0, fz, 0, 0, 0],
                    t / 50,
                    t / 50,
                )
        ids.append(meta.episode_id)
    return ids


def test_cli_places_a_model_between_the_nominal_surface_and_the_true_geometry(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--metrics reads an `estimator evaluate` metrics.json on the same episodes and reports
    its Fz PCC and the share (fz - nominal) / (geometry - nominal); metrics of other episodes
    or a file that is not one are refused, exit code 2, naming the file."""
    import json

    data = tmp_path / "data"
    data.mkdir()
    ids = _write_pressing_episodes(data)
    metrics = tmp_path / "m" / "metrics.json"
    metrics.parent.mkdir()
    doc = {"episodes": {"ids": ids}, "per_episode": [{"episode_id": i} for i in ids]}
    doc["push"] = {"pcc": [0.0, 0.0, 0.9, 0.0, 0.0, 0.0]}
    metrics.write_text(json.dumps(doc))
    assert main(["ceiling", str(data), "--metrics", str(metrics.parent)]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    push = out["push"]
    assert push["geometry"] > push["nominal_surface"]  # the moved surfaces hide the depth
    (model,) = out["models"]
    got = model["tasks"]["push"]
    assert got["fz_pcc"] == 0.9
    want = (0.9 - push["nominal_surface"]) / (push["geometry"] - push["nominal_surface"])
    assert got["share_of_geometry_gap"] == pytest.approx(want)
    doc["episodes"]["ids"] = ids[:3]
    metrics.write_text(json.dumps(doc))
    assert main(["ceiling", str(data), "--metrics", str(metrics)]) == 2
    assert "not scored on the episodes of" in capsys.readouterr().err
    assert main(["ceiling", str(data), "--metrics", str(data / "push_0.h5")]) == 2
    assert "push_0.h5: not a readable metrics.json" in capsys.readouterr().err

"""Tests of the geometric Fz reference (estimator.ceiling, `estimator ceiling`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from estimator.ceiling import EpisodeGeometry, geometry_of, reference_pcc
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

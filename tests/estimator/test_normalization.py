"""Tests of the paper's signal normalization: ranges on training data, exact inverses, storage."""

from __future__ import annotations

import json

import numpy as np
import numpy.typing as npt
import pytest

from estimator.normalization import Normalizer


def training_data(n: int = 500, seed: int = 0) -> tuple[npt.NDArray[np.float64], ...]:
    rng = np.random.default_rng(seed)
    x_tool = np.zeros((n, 8))
    x_tool[:, :3] = rng.normal([0.4, -0.1, 0.3], [0.02, 0.05, 0.01], (n, 3))  # [m]
    axis = rng.normal(size=(n, 3))
    x_tool[:, 3:6] = axis / np.linalg.norm(axis, axis=1, keepdims=True)
    x_tool[:, 6] = rng.uniform(-np.pi, np.pi, n)
    x_tool[:, 7] = rng.integers(0, 2, n)
    wrench = rng.normal(0.0, [0.5, 0.5, 3.0, 0.1, 0.1, 0.01], (n, 6))
    wrench[:, 2] -= 4.0  # pushing: Fz mostly negative, like the paper's +2.5/-10 N
    return x_tool, wrench


def test_training_data_span_the_paper_ranges() -> None:
    """Tool position fills +/-1 and each wrench component [-5, 5] on the training data."""
    x_tool, wrench = training_data()
    norm = Normalizer.fit(x_tool, wrench)
    p = norm.normalize_tool(x_tool)[:, :3]
    np.testing.assert_allclose(np.abs(p).max(axis=0), 1.0)
    np.testing.assert_allclose(p.mean(axis=0), 0.0, atol=1e-12)
    w = norm.normalize_wrench(wrench)
    np.testing.assert_allclose(w.max(axis=0), 5.0)
    np.testing.assert_allclose(w.min(axis=0), -5.0)


def test_orientation_and_grasper_pass_through() -> None:
    """Lambda and s are unchanged, theta becomes theta / pi."""
    x_tool, wrench = training_data()
    out = Normalizer.fit(x_tool, wrench).normalize_tool(x_tool)
    np.testing.assert_array_equal(out[:, 3:6], x_tool[:, 3:6])
    np.testing.assert_array_equal(out[:, 7], x_tool[:, 7])
    np.testing.assert_allclose(out[:, 6], x_tool[:, 6] / np.pi)


def test_wrench_round_trip_restores_physical_units() -> None:
    """denormalize_wrench(normalize_wrench(w)) == w, also for unseen data and batches."""
    x_tool, wrench = training_data()
    norm = Normalizer.fit(x_tool, wrench)
    _, unseen = training_data(seed=3)
    batch = unseen.reshape(5, 100, 6)
    np.testing.assert_allclose(norm.denormalize_wrench(norm.normalize_wrench(batch)), batch)
    np.testing.assert_allclose(norm.denormalize_tool(norm.normalize_tool(x_tool)), x_tool)


def test_offset_none_keeps_zero_force_at_zero() -> None:
    """offset='none' maps 0 N to 0 and the largest magnitude to 5."""
    x_tool, wrench = training_data()
    norm = Normalizer.fit(x_tool, wrench, offset="none")
    np.testing.assert_array_equal(norm.normalize_wrench(np.zeros(6)), 0.0)
    np.testing.assert_allclose(np.abs(norm.normalize_wrench(wrench)).max(axis=0), 5.0)


def test_fit_on_episode_list_equals_fit_on_concatenation() -> None:
    """Fitting on per-episode arrays is the same as on their concatenation."""
    x_tool, wrench = training_data()
    a = Normalizer.fit([x_tool[:200], x_tool[200:]], [wrench[:200], wrench[200:]])
    assert a == Normalizer.fit(x_tool, wrench)


def test_constant_component_does_not_divide_by_zero() -> None:
    """A component that never varies (fixed orientation, Tz = 0) gives finite values."""
    x_tool, wrench = training_data()
    x_tool[:, 1] = 0.2
    wrench[:, 5] = 0.0
    norm = Normalizer.fit(x_tool, wrench)
    assert np.all(np.isfinite(norm.normalize_tool(x_tool)))
    assert np.all(np.isfinite(norm.normalize_wrench(wrench)))


def test_json_round_trip_and_refusals() -> None:
    """to_dict survives JSON and rebuilds the same normalizer; a foreign dict is refused."""
    x_tool, wrench = training_data()
    norm = Normalizer.fit(x_tool, wrench)
    again = Normalizer.from_dict(json.loads(json.dumps(norm.to_dict())))
    assert again == norm
    with pytest.raises(ValueError, match="schema"):
        Normalizer.from_dict({"tool_mean_m": [0, 0, 0]})
    bad = norm.to_dict() | {"wrench_half_range": [1.0, 1.0]}
    with pytest.raises(ValueError, match="wrench_half_range"):
        Normalizer.from_dict(bad)
    with pytest.raises(ValueError):
        Normalizer.fit(np.zeros((0, 8)), np.zeros((0, 6)))
    with pytest.raises(ValueError):
        Normalizer.fit(x_tool, np.full((500, 6), np.nan))

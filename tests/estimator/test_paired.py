"""`estimator paired`: per pair of the same episode recorded twice, the drawn values, how far
the inputs moved and the spread ratios of truth and estimate, from evaluate's moments."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from estimator.cli import main
from estimator.dataset import DRAW_PREFIX, list_episodes, read_episode
from estimator.experiments.synthetic import write_synthetic_episodes
from estimator.paired import pair_episodes, summarize


def _set_draw(path: Path, **draw: float) -> None:
    with h5py.File(path, "r+") as f:
        toml = f.attrs["scenario_toml"]
        f.attrs["scenario_toml"] = f"{DRAW_PREFIX}{json.dumps(draw)}\n{toml}"


def _metrics(directory: Path, out: Path, std_true: list[float], std_est: list[float]) -> Path:
    """A metrics.json whose episode i has Fz spreads std_true[i] and std_est[i] (moments only)."""
    eps = []
    for i, p in enumerate(list_episodes(directory)):
        n = 100
        m2_t, m2_e = [1.0] * 6, [1.0] * 6
        m2_t[2], m2_e[2] = std_true[i] ** 2 * n, std_est[i] ** 2 * n
        moments = {"n": n, "mean_target": [0.0] * 6, "mean_estimate": [0.0] * 6,
                   "m2_target": m2_t, "m2_estimate": m2_e, "co_moment": [0.0] * 6}  # fmt: skip
        eps.append({"episode_id": read_episode(p).meta.episode_id, "moments": moments})
    out.mkdir(parents=True)
    (out / "metrics.json").write_text(json.dumps({"per_episode": eps}))
    return out


@pytest.fixture
def sets(tmp_path: Path) -> tuple[Path, Path, Path, Path]:
    """A and B: the same two episodes (B's frames of another seed: pixels differ), E drawn
    2000 / 6000 Pa in A and 4000 / 3000 Pa in B; the truth's spread follows E, the
    estimate's does not."""
    a, b = tmp_path / "a", tmp_path / "b"
    write_synthetic_episodes(a, n_episodes=2, n_samples=40, size_px=16)
    write_synthetic_episodes(b, n_episodes=2, n_samples=40, size_px=16, seed=5)
    for d, values in ((a, (2000.0, 6000.0)), (b, (4000.0, 3000.0))):
        for p, e in zip(list_episodes(d), values, strict=True):
            _set_draw(p, youngs_modulus_Pa=e)
    ma = _metrics(a, tmp_path / "ma", [1.0, 3.0], [2.0, 2.0])
    mb = _metrics(b, tmp_path / "mb", [2.0, 1.5], [2.0, 2.2])
    return a, b, ma, mb


def test_ratios_come_from_the_moments_and_the_draws(sets: tuple[Path, Path, Path, Path]) -> None:
    a, b, ma, mb = sets
    pairs = pair_episodes(a, b, ma, mb, "youngs_modulus_Pa")
    assert [p.value_ratio for p in pairs] == pytest.approx([2.0, 0.5])
    assert [p.true_std_ratio for p in pairs] == pytest.approx([2.0, 0.5])
    assert [p.estimate_std_ratio for p in pairs] == pytest.approx([1.0, 1.1])
    fa = read_episode(list_episodes(a)[0]).read_frames(0).astype(float)
    fb = read_episode(list_episodes(b)[0]).read_frames(0).astype(float)
    assert pairs[0].frame_abs_diff == pytest.approx(np.abs(fa - fb).mean())
    s = summarize(pairs)
    assert s["log_corr_true"] == pytest.approx(1.0) and s["log_corr_estimate"] < 0


def test_the_cli_prints_a_row_per_pair_and_json_last(
    sets: tuple[Path, Path, Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    a, b, ma, mb = sets
    argv = ["paired", str(a), str(b), "--metrics", str(ma), "--metrics", str(mb)]
    assert main([*argv, "--key", "youngs_modulus_Pa"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    doc = json.loads(lines[-1])
    assert doc["pairs"] == 2 and doc["key"] == "youngs_modulus_Pa"
    assert sum(line.startswith("ep0") for line in lines) == 2


def test_bad_input_is_named(
    sets: tuple[Path, Path, Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Exit 2 and the reason: a key not drawn, one --metrics, folders of other episodes."""
    a, b, ma, mb = sets
    base = ["paired", str(a), str(b), "--metrics", str(ma)]
    assert main([*base, "--metrics", str(mb), "--key", "thickness_m"]) == 2
    assert "no drawn 'thickness_m'" in capsys.readouterr().err
    assert main([*base, "--key", "youngs_modulus_Pa"]) == 2
    assert "give --metrics twice" in capsys.readouterr().err
    both = [*base, "--metrics", str(mb), "--key", "youngs_modulus_Pa"]
    assert main([*both, "--camera", "5"]) == 2
    assert "no camera 5" in capsys.readouterr().err
    other = tmp_path / "other"
    write_synthetic_episodes(other, n_episodes=2, n_samples=40, size_px=16, id_prefix="x")
    argv = ["paired", str(a), str(other), "--metrics", str(ma), "--metrics", str(mb)]
    assert main([*argv, "--key", "youngs_modulus_Pa"]) == 2
    assert "hold different episodes" in capsys.readouterr().err

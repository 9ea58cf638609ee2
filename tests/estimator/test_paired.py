"""`estimator paired`: per pair of the same episode recorded twice, the drawn values, how far
the inputs moved and the spread ratios of truth and estimate, from evaluate's moments."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from estimator.analysis.paired import pair_episodes, summarize
from estimator.cli import main
from estimator.data.episode_file import list_episodes, read_episode
from estimator.data.stored_scenario import DRAW_PREFIX
from estimator.experiments.synthetic import write_synthetic_episodes


def _set_draw(path: Path, **draw: float) -> None:
    with h5py.File(path, "r+") as f:
        toml = f.attrs["scenario_toml"]
        f.attrs["scenario_toml"] = f"{DRAW_PREFIX}{json.dumps(draw)}\n{toml}"


def _metrics(directory: Path, out: Path, std_est: list[float]) -> Path:
    """A metrics.json whose target moments are each episode file's wrench (as `estimator
    evaluate` writes them) and whose Fz estimate of episode i has spread std_est[i]."""
    from estimator.evaluation.bootstrap import episode_moments

    eps = []
    for i, p in enumerate(list_episodes(directory)):
        ep = read_episode(p)
        m = episode_moments(ep.wrench, ep.wrench).to_dict()
        m["m2_estimate"][2] = std_est[i] ** 2 * m["n"]
        eps.append({"episode_id": ep.meta.episode_id, "moments": m})
    out.mkdir(parents=True)
    (out / "metrics.json").write_text(json.dumps({"per_episode": eps}))
    return out


def _fz_std(path: Path) -> float:
    return float(read_episode(path).wrench[:, 2].std())


@pytest.fixture
def sets(tmp_path: Path) -> tuple[Path, Path, Path, Path]:
    """A and B: the same two episodes (B's of another seed: pixels and forces differ), E
    drawn 2000 / 6000 Pa in A and 4000 / 3000 Pa in B; the estimate's spread 2.0 / 2.0 in A
    and 2.0 / 2.2 in B."""
    a, b = tmp_path / "a", tmp_path / "b"
    write_synthetic_episodes(a, n_episodes=2, n_samples=40, size_px=16)
    write_synthetic_episodes(b, n_episodes=2, n_samples=40, size_px=16, seed=5)
    for d, values in ((a, (2000.0, 6000.0)), (b, (4000.0, 3000.0))):
        for p, e in zip(list_episodes(d), values, strict=True):
            _set_draw(p, youngs_modulus_Pa=e)
    ma = _metrics(a, tmp_path / "ma", [2.0, 2.0])
    mb = _metrics(b, tmp_path / "mb", [2.0, 2.2])
    return a, b, ma, mb


def test_ratios_come_from_the_moments_and_the_draws(sets: tuple[Path, Path, Path, Path]) -> None:
    a, b, ma, mb = sets
    pairs = pair_episodes(a, b, ma, mb, "youngs_modulus_Pa")
    assert [p.value_ratio for p in pairs] == pytest.approx([2.0, 0.5])
    files = zip(list_episodes(a), list_episodes(b), strict=True)
    want = [_fz_std(pb) / _fz_std(pa) for pa, pb in files]
    assert [p.true_std_ratio for p in pairs] == pytest.approx(want)
    assert [p.estimate_std_ratio for p in pairs] == pytest.approx([1.0, 1.1])
    fa = read_episode(list_episodes(a)[0]).read_frames(0).astype(float)
    fb = read_episode(list_episodes(b)[0]).read_frames(0).astype(float)
    assert pairs[0].frame_abs_diff == pytest.approx(np.abs(fa - fb).mean())
    s = summarize(pairs)
    assert s["log_corr_estimate"] < 0  # two pairs: the estimate's ratio falls as E's rises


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


def test_metrics_of_the_other_folder_or_swapped_are_refused(
    sets: tuple[Path, Path, Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    """Each metrics.json must describe its own folder's files: swapped --metrics, or the same
    twice, exit 2 naming the file (the ratios would come out inverted or all 1)."""
    a, b, ma, mb = sets
    for first, second in ((mb, ma), (ma, ma)):
        argv = ["paired", str(a), str(b), "--metrics", str(first), "--metrics", str(second)]
        assert main([*argv, "--key", "youngs_modulus_Pa"]) == 2
        assert "its moments are not of" in capsys.readouterr().err


def test_no_spread_or_a_zero_value_gives_na_and_strict_json(
    sets: tuple[Path, Path, Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A zero drawn value (no ratio) prints n/a, is null in the JSON and leaves the pair out
    of the correlations; the last line stays strict JSON."""
    a, b, ma, mb = sets
    _set_draw(list_episodes(a)[0], youngs_modulus_Pa=0.0, thickness_m=0.0)
    argv = ["paired", str(a), str(b), "--metrics", str(ma), "--metrics", str(mb)]
    assert main([*argv, "--key", "thickness_m"]) == 2  # B has no drawn thickness
    capsys.readouterr()
    assert main([*argv, "--key", "youngs_modulus_Pa"]) == 0
    out = capsys.readouterr()
    doc = json.loads(out.out.strip().splitlines()[-1], parse_constant=pytest.fail)
    assert doc["per_pair"][0]["value_a"] == 0.0 and doc["log_corr_true"] is None
    assert "n/a" in out.out and "no ratio" in out.err


def test_two_files_of_one_episode_are_refused(
    sets: tuple[Path, Path, Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    a, b, ma, mb = sets
    first = list_episodes(a)[0]
    (a / "copy.h5").write_bytes(first.read_bytes())
    argv = ["paired", str(a), str(b), "--metrics", str(ma), "--metrics", str(mb)]
    assert main([*argv, "--key", "youngs_modulus_Pa"]) == 2
    assert "hold the same episode" in capsys.readouterr().err

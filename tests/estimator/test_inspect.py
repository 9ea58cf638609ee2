"""Tests of `estimator inspect`: statistics, the fig. 4 style PNG, and its refusals."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import h5py
import numpy as np
import numpy.typing as npt
import pytest

from estimator import cli
from estimator.analysis import inspection
from estimator.data.episode_file import EpisodeMeta, EpisodeWriter, read_episode
from estimator.preprocessing import PreprocessConfig, aspect_crop, preprocess_offline
from tests.estimator.test_preprocessing import bar_scene

H, W, N, FPS = 64, 80, 60, 50.0
EPISODES = (("push_a", "push", 0), ("push_b", "push", 1), ("pull_a", "pull", 2))  # id, task, seed


def wrench_series(n: int, task: str, seed: int) -> npt.NDArray[np.float64]:
    """A press (push, Fz < 0) or a pull (Fz > 0) over the episode, plus noise, (n, 6)."""
    rng = np.random.default_rng(seed)
    sign = -1.0 if task == "push" else 1.0
    w = rng.normal(0.0, 0.05, (n, 6))
    w[:, 2] += sign * 3.0 * np.sin(np.pi * np.arange(n) / (n - 1))
    return w


def write_dataset(directory: Path) -> dict[str, npt.NDArray[np.float64]]:
    """2 push + 1 pull episodes of a bar moving over texture; returns id -> wrench."""
    wrenches = {}
    for episode_id, task, seed in EPISODES:
        frames, _ = bar_scene(N, H, W, seed=seed)
        wrench = wrench_series(N, task, seed)
        meta = EpisodeMeta(task, episode_id, seed, FPS, ("top",))
        with EpisodeWriter(directory / f"{episode_id}.h5", meta) as wr:
            for t in range(N):
                x_tool = [0.01 * t, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0]
                wr.append([frames[t]], x_tool, [0.0], [0.0], [0.0], wrench[t], t / FPS, t / FPS)
        wrenches[episode_id] = wrench
    return wrenches


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, npt.NDArray]]:
    d = tmp_path_factory.mktemp("episodes")
    return d, write_dataset(d)


def test_inspect_writes_stats_and_figure(
    dataset: tuple[Path, dict[str, npt.NDArray]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """stats.json holds the counts and wrench ranges of the arrays; the PNG shows images."""
    data, wrenches = dataset
    out = tmp_path / "out"
    assert cli.main(["inspect", str(data), "--out", str(out), "--camera", "top"]) == 0
    printed = capsys.readouterr().out
    stats = json.loads((out / "stats.json").read_text())

    groups = {
        "push": [wrenches["push_a"], wrenches["push_b"]],
        "pull": [wrenches["pull_a"]],
        "total": list(wrenches.values()),
    }
    for name, ws in groups.items():
        g = stats["total"] if name == "total" else stats["tasks"][name]
        all_w = np.concatenate(ws)
        assert g["n_episodes"] == len(ws) and g["n_samples"] == len(ws) * N
        assert g["duration_s"] == pytest.approx(len(ws) * N / FPS)
        for j, comp in enumerate(("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")):
            s = g["wrench"][comp]
            assert s["min"] == all_w[:, j].min() and s["max"] == all_w[:, j].max()
            assert s["mean"] == pytest.approx(all_w[:, j].mean(), rel=1e-12, abs=1e-15)
            assert s["std"] == pytest.approx(all_w[:, j].std(), rel=1e-12)
    assert stats["cameras"] == {"top": {"n_frames": 3 * N, "resolutions_hw": [[H, W]]}}
    assert stats["wrench_units"]["Tz"] == "N·m" and list(stats["tasks"]) == ["push", "pull"]
    assert "push" in printed and "pull" in printed and "Fz" in printed

    png = cv2.imread(str(out / "preprocessing.png"))
    assert png is not None and png.shape[0] > 400 and png.shape[1] > 400
    # images, not just a white page with text: many distinct gray levels and colours
    assert len(np.unique(png.reshape(-1, 3), axis=0)) > 500 and png.std() > 30


def test_spacetime_panel_is_the_cnn_input(dataset: tuple[Path, dict[str, npt.NDArray]]) -> None:
    """The figure's space-time panel, centre square, equals preprocess_offline's output."""
    data, _ = dataset
    ep = read_episode(data / "push_a.h5")
    t = 30
    (panel,) = inspection.episode_panels(ep, "top", [t], PreprocessConfig(k=15))
    y0, x0, s, _ = aspect_crop(panel.roi.height, panel.roi.width, (1, 1))
    cfg = PreprocessConfig(k=15, out_size=s)  # same size: the resize is the identity
    cnn = preprocess_offline(ep.read_frames("top"), cfg)[t]
    np.testing.assert_allclose(panel.spacetime[:, y0 : y0 + s, x0 : x0 + s], cnn, atol=1e-6)
    np.testing.assert_array_equal(panel.mean_normalized, panel.spacetime[1])
    # channels differ where the bar moved: the frame shows motion
    assert np.abs(panel.spacetime[0] - panel.spacetime[2]).max() > 0.2


def test_instants_are_spread_inside_the_episode() -> None:
    """Instants are increasing, distinct, and leave k frames on both sides when possible."""
    ts = inspection.pick_instants(60, 15, 4)
    assert len(ts) == 4 and ts == sorted(set(ts)) and ts[0] > 15 and ts[-1] < 60 - 1 - 15
    assert inspection.pick_instants(3, 15, 4) == [0, 1, 2]


def run_failing(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert cli.main(argv) == 2
    return capsys.readouterr().err


def test_refusals_exit_2_naming_the_file(
    dataset: tuple[Path, dict[str, npt.NDArray]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Missing or empty directory, corrupt or foreign file, unknown camera: exit 2, named."""
    out = str(tmp_path / "out")
    missing = tmp_path / "nowhere"
    assert str(missing) in run_failing(["inspect", str(missing), "--out", out], capsys)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert str(empty) in run_failing(["inspect", str(empty), "--out", out], capsys)

    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "broken.h5").write_bytes(b"not hdf5 at all" * 10)
    assert "broken.h5" in run_failing(["inspect", str(corrupt), "--out", out], capsys)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    with h5py.File(foreign / "other.h5", "w") as f:
        f.attrs["schema"] = "someone-else/v1"
    assert "other.h5" in run_failing(["inspect", str(foreign), "--out", out], capsys)

    data, _ = dataset
    assert "push_a.h5" in run_failing(["inspect", str(data), "--out", out, "--camera", "3"], capsys)
    assert not (tmp_path / "out").exists()  # nothing written on refusal


def test_an_out_that_is_a_file_is_refused_before_reading(
    dataset: tuple[Path, dict[str, npt.NDArray]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """--out naming a file, or a folder inside one, exits 2 naming it before any episode is
    read; the file is left as it was."""

    def not_reached(*args: object, **kw: object) -> None:
        raise AssertionError("episodes were read before --out was checked")

    monkeypatch.setattr(inspection, "dataset_stats", not_reached)
    monkeypatch.setattr(inspection, "episode_panels", not_reached)
    data, _ = dataset
    afile = tmp_path / "afile"
    afile.write_text("keep")
    for out, reason in ((afile, "exists and is not a folder"), (afile / "sub", "is a file")):
        err = run_failing(["inspect", str(data), "--out", str(out)], capsys)
        assert f"--out {out}: " in err and reason in err
    assert afile.read_text() == "keep"

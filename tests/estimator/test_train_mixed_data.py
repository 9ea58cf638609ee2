"""Frames of two sizes: `estimator train` refuses a folder that mixes them (a video model
learns one size), the model records the size it learned, and `estimator evaluate` says when
it is shown another."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from estimator.cli import main
from estimator.data.episode_file import common_frame_size, episode_info
from estimator.exceptions import DatasetError
from estimator.experiments.synthetic import write_synthetic_episodes
from estimator.model_info import frame_size_mismatch

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def mixed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three 64 px episodes and one 48 px episode in one folder."""
    d = tmp_path_factory.mktemp("mixed")
    write_synthetic_episodes(d, n_episodes=3, size_px=64)
    write_synthetic_episodes(d, n_episodes=1, size_px=48, id_prefix="small")
    return d


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A quick case III model trained on 64 px frames."""
    d = tmp_path_factory.mktemp("same")
    write_synthetic_episodes(d, n_episodes=4, size_px=64)
    out = tmp_path_factory.mktemp("model") / "rcnn"
    assert main(["train", "--data", str(d), "--case", "III", "--preset", "quick",
                 "--no-progress", "--out", str(out)]) == 0  # fmt: skip
    return out


def test_common_frame_size_names_a_file_of_each_size(mixed: Path) -> None:
    infos = [episode_info(p) for p in sorted(mixed.glob("*.h5"))]
    with pytest.raises(DatasetError) as exc:
        common_frame_size(infos, camera=0)
    msg = str(exc.value)
    assert "64x64" in msg and "48x48" in msg and "small00.h5" in msg and "ep00.h5" in msg
    assert "3 at 64x64" in msg and "1 at 48x48" in msg
    assert common_frame_size(infos[:-1], camera=0) == (64, 64)  # small00 sorts last


@pytest.mark.parametrize("case", ["II", "III"])
def test_train_refuses_mixed_sizes_before_training(
    case: str, mixed: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Exit 2, the two sizes named, and no model written, whatever the split would pick."""
    out = tmp_path / "m"
    rc = main(["train", "--data", str(mixed), "--case", case, "--preset", "quick",
               "--no-progress", "--out", str(out)])  # fmt: skip
    assert rc == 2
    err = capsys.readouterr().err
    assert "different sizes" in err and "48x48" in err and "64x64" in err
    assert not (tmp_path / "m.json").exists() and not (tmp_path / "m.safetensors").exists()


def test_tool_only_models_do_not_care_about_frame_sizes(mixed: Path, tmp_path: Path) -> None:
    """ARMAX reads no frames: the same mixed folder trains."""
    rc = main(["train", "--data", str(mixed), "--case", "armax", "--no-progress",
               "--out", str(tmp_path / "armax")])  # fmt: skip
    assert rc == 0


def test_the_model_records_the_size_it_learned(model: Path) -> None:
    meta = json.loads(model.with_suffix(".json").read_text())["meta"]
    assert meta["frame_size"] == [64, 64]


def test_evaluate_notes_frames_of_another_size(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Same size: no note; 48 px frames: `frame_size_mismatch` in metrics.json and on stderr,
    and the scores are still written (the preprocessing resizes)."""
    same, other = tmp_path / "same", tmp_path / "other"
    write_synthetic_episodes(same, n_episodes=2, size_px=64, seed=3)
    write_synthetic_episodes(other, n_episodes=2, size_px=48, seed=3)
    for data in (same, other):
        rc = main(["evaluate", "--model", str(model), "--data", str(data), "--out",
                   str(data / "eval"), "--no-plots", "--no-progress"])  # fmt: skip
        assert rc == 0
    capsys.readouterr()
    doc_same = json.loads((same / "eval" / "metrics.json").read_text())
    doc_other = json.loads((other / "eval" / "metrics.json").read_text())
    assert doc_same["frame_size_mismatch"] is None
    note = doc_other["frame_size_mismatch"]
    assert "64x64" in note and "48x48" in note and "--camera-size 64x64" in note
    assert len(doc_other["all"]["pcc"]) == 6


def test_frame_size_mismatch_is_silent_for_models_that_did_not_record_it() -> None:
    assert frame_size_mismatch(None, [(320, 240)]) is None
    assert frame_size_mismatch([320, 240], [(320, 240)]) is None
    assert "160x120" in (frame_size_mismatch([320, 240], [(320, 240), (160, 120)]) or "")


def test_a_reused_cnn_keeps_its_size_and_refuses_another(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--reuse-cnn of a CNN that learnt 64 px frames: refused on 48 px data (exit 2, both
    sizes named), and on 64 px data the new model records the CNN's 64x64."""
    small, same = tmp_path / "small", tmp_path / "same"
    write_synthetic_episodes(small, n_episodes=3, size_px=48, seed=4)
    write_synthetic_episodes(same, n_episodes=3, size_px=64, seed=4)
    base = ["train", "--case", "III", "--preset", "quick", "--no-progress"]
    base += ["--reuse-cnn", str(model.with_suffix(".json"))]
    assert main([*base, "--data", str(small), "--out", str(tmp_path / "r48")]) == 2
    assert "learnt from 64x64 frames, this data has 48x48" in capsys.readouterr().err
    assert main([*base, "--data", str(same), "--out", str(tmp_path / "r64")]) == 0
    meta = json.loads((tmp_path / "r64.json").read_text())["meta"]
    assert meta["frame_size"] == [64, 64]


def test_a_cnn_without_a_recorded_size_is_reused_with_a_note(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A model from before frame sizes were recorded: reused, the size not checked, and
    stderr says so (the new model records none)."""
    old = tmp_path / "old"
    doc = json.loads(model.with_suffix(".json").read_text())
    del doc["meta"]["frame_size"]
    old.with_suffix(".json").write_text(json.dumps(doc))
    old.with_suffix(".safetensors").write_bytes(model.with_suffix(".safetensors").read_bytes())
    data = tmp_path / "d48"
    write_synthetic_episodes(data, n_episodes=3, size_px=48, seed=5)
    argv = ["train", "--case", "III", "--preset", "quick", "--no-progress"]
    argv += ["--reuse-cnn", str(old.with_suffix(".json")), "--data", str(data)]
    assert main([*argv, "--out", str(tmp_path / "r")]) == 0
    assert "does not record the frame size its CNN learnt from" in capsys.readouterr().err
    assert json.loads((tmp_path / "r.json").read_text())["meta"]["frame_size"] is None

"""Tests of the `rcnn`, `tool-lstm` and `video-lstm` estimators: streaming, state, units."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from estimator.data.episode_file import read_episode
from estimator.estimators.rcnn import RCNNEstimator, load_rcnn
from estimator.evaluation.evaluate import observations, predict_streaming
from estimator.exceptions import ModelFileError
from estimator.experiments.synthetic import write_synthetic_episodes
from estimator.observation import Observation
from estimator.preprocessing import RealtimePreprocessor
from estimator.registry import create
from estimator.training.options import TrainOptions
from estimator.training.trainer import train

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest: one torch thread

#: Streaming and batch forward agree to this, on the normalized (+/-5) scale.
STREAM_TOLERANCE = 1e-4


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("episodes")
    write_synthetic_episodes(d, n_episodes=4, n_samples=80)
    return d


def _train(data: Path, out: Path, case: str) -> Path:
    opts = TrainOptions(data_dir=data, out=out, case=case, preset="quick", progress=False)
    assert train(opts).completed
    return out


@pytest.fixture(scope="module")
def model_iii(data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _train(data, tmp_path_factory.mktemp("m3") / "rcnn", "III")


@pytest.fixture(scope="module")
def model_i(data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _train(data, tmp_path_factory.mktemp("m1") / "tool", "I")


def test_streaming_equals_the_batch_forward(model_iii: Path, data: Path) -> None:
    """Step-by-step `rcnn` and one RCNN forward over realtime-preprocessed frames agree."""
    est = create("rcnn", model=str(model_iii))
    assert isinstance(est, RCNNEstimator)
    ep = read_episode(data / "ep00.h5")
    est.reset()
    streamed = []
    for obs in observations(ep):
        est.update(obs)
        streamed.append(est.last_normalized)
    stream = np.stack(streamed)  # (N, 6)

    loaded = load_rcnn(model_iii)
    pre = RealtimePreprocessor(loaded.preprocess)
    frames = np.stack([pre.process(f) for f in ep.read_frames(0)])  # (N, 3, S, S), in order
    tool = loaded.scaling.normalize_tool(ep.x_tool).astype(np.float32)
    with torch.no_grad():
        batch = loaded.model(torch.from_numpy(frames)[None], torch.from_numpy(tool)[None])[0]
    assert np.abs(stream - batch.numpy()).max() < STREAM_TOLERANCE
    assert stream.std(axis=0).max() > 10 * STREAM_TOLERANCE  # the outputs do move


def test_output_is_in_newtons(model_iii: Path, data: Path) -> None:
    """update() returns the denormalized wrench: normalizing it gives the network's output."""
    est = create("rcnn", model=str(model_iii))
    assert isinstance(est, RCNNEstimator)
    obs = next(observations(read_episode(data / "ep01.h5")))
    w = est.update(obs)
    assert w.shape == (6,) and w.dtype == np.float64
    assert np.allclose(est.scaling.normalize_wrench(w), est.last_normalized, atol=1e-9)


def test_reset_clears_recurrent_state_and_running_mean(model_iii: Path, data: Path) -> None:
    """After reset() an episode gives the same outputs again; without it, different ones."""
    est = create("rcnn", model=str(model_iii))
    ep = read_episode(data / "ep00.h5")
    first = predict_streaming(est, ep)
    assert np.array_equal(predict_streaming(est, ep), first)
    carried = np.stack([est.update(o) for o in observations(ep)])  # no reset in between
    assert not np.allclose(carried, first)


def test_estimate_is_causal(model_iii: Path, data: Path) -> None:
    """Changing frames and tool data after step t0 leaves every estimate up to t0 unchanged."""
    est = create("rcnn", model=str(model_iii))
    ep = read_episode(data / "ep02.h5")
    obs = list(observations(ep))
    t0 = 40
    changed = [
        Observation(
            o.seq,
            o.sim_time_s,
            o.wall_time_s,
            [255 - o.frames[0]],
            o.x_tool + 0.01,
            o.q,
            o.dq,
            o.tau,
        )
        if o.seq > t0
        else o
        for o in obs
    ]
    est.reset()
    a = np.stack([est.update(o) for o in obs])
    est.reset()
    b = np.stack([est.update(o) for o in changed])
    assert np.array_equal(a[: t0 + 1], b[: t0 + 1])
    assert not np.allclose(a[t0 + 1 :], b[t0 + 1 :])


def test_tool_lstm_runs_case_I_without_frames(model_i: Path, data: Path) -> None:
    """`tool-lstm` serves a case I model and needs no camera frames."""
    est = create("tool-lstm", model=str(model_i))
    obs = next(observations(read_episode(data / "ep00.h5"), use_video=False))
    assert obs.frames == []
    assert np.isfinite(est.update(obs)).all()
    assert est.describe()["case"] == "I" and est.name == "tool-lstm"


def test_names_check_the_model_case(model_i: Path, model_iii: Path) -> None:
    """A name given another case's model refuses it and says which name fits."""
    with pytest.raises(ModelFileError, match="tool-lstm"):
        create("rcnn", model=str(model_i))
    with pytest.raises(ModelFileError, match="'rcnn'"):
        create("video-lstm", model=str(model_iii))


@pytest.mark.parametrize("name", ["rcnn", "tool-lstm", "video-lstm"])
def test_missing_model_is_a_model_file_error(name: str, tmp_path: Path) -> None:
    """No model option, a missing file or a foreign JSON raise ModelFileError."""
    with pytest.raises(ModelFileError, match="model=PATH"):
        create(name)
    with pytest.raises(ModelFileError, match="not found"):
        create(name, model=str(tmp_path / "nothing"))
    (tmp_path / "bad.json").write_text('{"format": "something else"}')
    (tmp_path / "bad.safetensors").write_bytes(b"")
    with pytest.raises(ModelFileError):
        create(name, model=str(tmp_path / "bad"))


@pytest.mark.parametrize(
    "key,value,message",
    [
        ("wrench_scale", [1.0, 1.0, 0.0, 1.0, 1.0, 1.0], "wrench_scale: a scale of 0"),
        ("tool_scale", [float("inf")] * 8, "tool_scale: contains NaN or inf"),
        ("tool_offset", None, "tool_offset: missing"),
    ],
    ids=["zero-scale", "inf-scale", "missing"],
)
def test_a_model_with_unusable_normalization_is_refused(
    model_i: Path, tmp_path: Path, key: str, value: object, message: str
) -> None:
    """A model file whose normalization has a zero or non-finite scale, or lacks a key, is
    refused at load naming the key (it used to run on, its estimates NaN or unscaled)."""
    import shutil

    for suffix in (".json", ".safetensors"):
        shutil.copy(model_i.with_suffix(suffix), tmp_path / f"m{suffix}")
    doc = json.loads((tmp_path / "m.json").read_text())
    if value is None:
        del doc["config"]["normalization"][key]
    else:
        doc["config"]["normalization"][key] = value
    (tmp_path / "m.json").write_text(json.dumps(doc))
    with pytest.raises(ModelFileError, match=f"config.normalization.{message}"):
        create("tool-lstm", model=str(tmp_path / "m"))

"""Tests of the two-stage RCNN training: presets, batching, caches, checkpoints, resuming."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from estimator.checkpoint import load_model, read_model_header
from estimator.cli import main
from estimator.estimators.rcnn import load_rcnn
from estimator.experiments.synthetic import write_synthetic_episodes
from estimator.model_info import ARMAX_FORMAT, checkpoint_files, run_dir_of
from estimator.models import RCNN
from estimator.models.recurrent import PAPER_TABLE3
from estimator.preprocessing import PreprocessConfig
from estimator.training import features, trainer
from estimator.training.armax_fit import train_armax
from estimator.training.features import cached_features, cached_frames, extract_features
from estimator.training.options import TrainOptions
from estimator.training.presets import (
    CPU_TOOL_INPUT_SCALE,
    CPU_TOOL_ONLY_DROPOUT,
    PRESETS,
    LSTMStageConfig,
    resolve_plan,
)
from estimator.training.stage1_cnn import CNNStage, FrameEpisode, augment_clips
from estimator.training.stage_loop import epoch_batches, iterations_per_epoch
from estimator.training.trainer import prepare_data, train
from tests.estimator.test_dataset import damage_frames

CPU = torch.device("cpu")


def cli(words: str, **options: object) -> int:
    """`estimator WORDS --key value ...` in process; option names take - for _. Returns the
    exit code, also where argparse refuses an option (its bounds: exit 2)."""
    args = words.split()
    for key, value in options.items():
        args += [f"--{key.replace('_', '-')}", str(value)]
    try:
        return main(args)
    except SystemExit as e:
        return int(e.code or 0)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("episodes")
    write_synthetic_episodes(d)
    return d


@pytest.fixture(scope="module")
def trained(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A quick case III-A model trained through the CLI."""
    out = tmp_path_factory.mktemp("model") / "rcnn"
    rc = cli("train --case III --preset quick --no-progress", data=dataset, out=out)
    assert rc == 0
    return out


def _options(dataset: Path, out: Path, **kw: object) -> TrainOptions:
    base: dict[str, object] = {
        "data_dir": dataset,
        "out": out,
        "case": "III",
        "preset": "quick",
        "progress": False,
    }
    base.update(kw)
    return TrainOptions(**base)  # type: ignore[arg-type]


# ------------------------------------------------------------------------------ presets


def test_paper_preset_is_tables_2_and_3() -> None:
    """The paper preset carries table 2 (VGG16) and table 3 (LSTM) values exactly."""
    plan = resolve_plan("paper", "III", "A", "vgg16")
    assert plan.fidelity == "paper"
    c = plan.cnn
    assert c is not None
    assert (c.learning_rate, c.batch_frames, c.iterations) == (1e-5, 50, 100_000)
    assert (c.loss_alpha, c.loss_eps, plan.model.cnn_dropout) == (0.8, 0.01, 0.5)
    assert c.loss_log_rho and (c.augment_shift_px, c.augment_gain) == (0, 0.0)  # no augmentation
    assert (plan.model.input_size_px, plan.model.feature_dim) == (224, 4096)
    lstm = plan.lstm
    assert (lstm.learning_rate, lstm.batch_windows, lstm.loss_alpha) == (0.0025, 512, 0.75)
    assert (plan.model.layers, plan.model.hidden, plan.model.time_steps) == (2, 256, 64)
    assert plan.model.dropout == 0.25 and lstm.iterations == 57_900
    assert lstm.lr_final_fraction is None  # a constant step size: the paper names no schedule
    one = resolve_plan("paper", "I", "B", "vgg16")
    assert one.cnn is None and one.model.hidden == 64 and one.model.dropout == 0.75
    assert one.lstm.loss_alpha == 1.0 and one.lstm.iterations == 99_000


def test_cpu_vgg16_is_labelled_reduced() -> None:
    """A VGG16 trained with the cpu or quick preset says "reduced" in its plan and label."""
    for preset in ("cpu", "quick"):
        plan = resolve_plan(preset, "III", "A", "vgg16")
        assert plan.fidelity == "reduced"
        assert "REDUCED" in plan.label and plan.model.input_size_px < 224
        assert plan.to_dict()["label"] == plan.label
    assert resolve_plan("cpu", "III", "A", "compact").fidelity == "compact"


def test_cosine_schedule_runs_from_the_step_size_to_its_final_fraction() -> None:
    """lr(0) = lr, lr(last) = lr * f, falling monotonically; None keeps it constant; a
    fraction outside [0, 1] is refused."""
    cfg = LSTMStageConfig(learning_rate=1e-3, batch_windows=8, loss_alpha=0.75, epochs=1)
    assert {cfg.learning_rate_at(s, 100) for s in range(100)} == {1e-3}
    cos = dataclasses.replace(cfg, lr_final_fraction=0.05)
    lrs = [cos.learning_rate_at(s, 100) for s in range(100)]
    assert lrs[0] == pytest.approx(1e-3) and lrs[-1] == pytest.approx(5e-5)
    assert lrs[50] == pytest.approx(1e-3 * (0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * 50 / 99))))
    assert all(a >= b for a, b in zip(lrs, lrs[1:], strict=False))
    assert cos.learning_rate_at(500, 100) == pytest.approx(5e-5)  # past the end: the floor
    with pytest.raises(ValueError, match="lr_final_fraction"):
        dataclasses.replace(cfg, lr_final_fraction=1.5)
    # the cpu preset anneals the video cases only (case I learnt less with it)
    assert resolve_plan("cpu", "III").lstm.lr_final_fraction == 0.05
    assert resolve_plan("cpu", "I").lstm.lr_final_fraction is None


def test_video_dropout_drops_video_features_only_and_only_in_training() -> None:
    """Stage 2's video_dropout zeroes about p of phi_video and scales the rest by 1 / (1 - p);
    the tool columns reach the net unchanged, held-out scoring sees every feature, and a p
    outside [0, 1) is refused."""
    from estimator.training.stage2_lstm import FeatureEpisode, LSTMStage

    rng = np.random.default_rng(0)
    eps = [
        FeatureEpisode(
            np.full((80, 16), 0.5, np.float32),
            rng.normal(size=(80, 3)).astype(np.float32),
            np.zeros((80, 6), np.float32),
        )
    ]
    cfg = LSTMStageConfig(
        learning_rate=1e-3, batch_windows=4, loss_alpha=1.0, epochs=1, video_dropout=0.4
    )
    stage = LSTMStage(eps, eps, cfg, time_steps=8, device=torch.device("cpu"))
    assert stage.video_dim == 16
    seen: list[torch.Tensor] = []

    class Spy(torch.nn.Module):
        def forward(self, phi: torch.Tensor) -> torch.Tensor:
            seen.append(phi.detach().clone())
            return torch.zeros(*phi.shape[:-1], 6)

    batch = stage.collate(range(4))
    torch.manual_seed(0)
    stage.loss(Spy(), batch)
    video, tool = seen[0][..., :16], seen[0][..., 16:]
    values = np.unique(video.numpy())
    assert len(values) == 2 and values[0] == 0.0 and values[1] == pytest.approx(0.5 / 0.6)
    assert 0.3 < float((video == 0).float().mean()) < 0.5
    assert torch.equal(tool, batch.phi[..., 16:])
    stage.evaluate(Spy())
    assert torch.all(seen[-1][..., :16] == 0.5)  # held-out scoring: no dropout
    stage0 = LSTMStage(
        eps, eps, dataclasses.replace(cfg, video_dropout=0.0), 8, torch.device("cpu")
    )
    stage0.loss(Spy(), batch)
    assert torch.equal(seen[-1], batch.phi)  # p = 0: the paper's features, untouched
    with pytest.raises(ValueError, match="video_dropout"):
        dataclasses.replace(cfg, video_dropout=1.0)
    assert resolve_plan("cpu", "III").with_video_dropout(0.3).lstm.video_dropout == 0.3


def test_tool_position_jitter_moves_whole_episodes_by_metres_within_the_bound() -> None:
    """Stage 2's tool_position_jitter_m moves the three tool position columns of phi by one
    offset per episode and epoch, the same at every step and in every window of that episode
    (the velocity columns and phi_video untouched), within +/- the jitter in metres once
    converted back through the normalizer and the tool input scale; another epoch draws other
    offsets, the same epoch and seed the same ones; held-out scoring and a jitter of 0 see the
    recorded positions; a negative or NaN jitter, or one without tool data, is refused."""
    from estimator.models.rcnn import RCNNConfig, tool_inputs
    from estimator.normalization import Normalizer
    from estimator.training.stage2_lstm import FeatureEpisode, LSTMStage, phi_position_per_m

    rng = np.random.default_rng(1)
    x_tool = np.zeros((80, 8))
    x_tool[:, :3] = [0.5, 0.0, 0.1] + rng.normal(scale=0.005, size=(80, 3)).cumsum(0) * 0.1
    norm = Normalizer.fit(x_tool, rng.normal(size=(80, 6)))
    model = RCNNConfig(case="III", tool_velocity_gain=20.0, tool_input_scale=4.0)
    # the scale the stage is given: phi_tool moves by exactly this per metre of tool motion
    per_m = phi_position_per_m(norm, model)
    moved = x_tool.copy()
    moved[:, :3] += [0.001, -0.002, 0.003]
    delta = tool_inputs(norm.normalize_tool(moved), model) - tool_inputs(
        norm.normalize_tool(x_tool), model
    )
    want = np.broadcast_to(np.array([0.001, -0.002, 0.003]) * per_m, (80, 3))
    np.testing.assert_allclose(delta[:, :3], want, rtol=1e-4)
    np.testing.assert_allclose(delta[:, 3:], 0.0, atol=1e-4)  # velocities: differences

    tool = tool_inputs(norm.normalize_tool(x_tool), model)  # (80, 11)
    video = np.full((80, 16), 0.5, np.float32)
    eps = [FeatureEpisode(video, tool + k, np.zeros((80, 6), np.float32)) for k in range(3)]
    jitter = 0.004
    cfg = LSTMStageConfig(
        learning_rate=1e-3, batch_windows=8, loss_alpha=1.0, epochs=1, tool_position_jitter_m=jitter
    )
    plain = LSTMStage(eps, eps, dataclasses.replace(cfg, tool_position_jitter_m=0.0), 8, CPU)
    stage = LSTMStage(eps, eps, cfg, 8, CPU, per_m)
    picks = [0, 9, 30, 73, 80, 150, 200]  # windows of all three episodes
    with pytest.raises(RuntimeError, match="begin_epoch"):
        stage.collate(picks)
    plain.begin_epoch(0, 0)  # no jitter: nothing to draw
    recorded = plain.collate(picks).phi

    def offsets_in_metres(epoch: int, seed: int = 0) -> np.ndarray:
        stage.begin_epoch(epoch, seed)
        diff = (stage.collate(picks).phi - recorded).numpy()  # (B, T, 16 + 11)
        assert np.all(diff[..., :16] == 0.0) and np.all(diff[..., 16 + 3 :] == 0.0)
        offsets = diff[:, :, 16:19]
        np.testing.assert_allclose(offsets, offsets[:, :1].repeat(8, axis=1), atol=1e-6)
        return offsets[:, 0] / np.asarray(per_m)  # (B, 3)

    metres = offsets_in_metres(0)
    assert np.all(np.abs(metres) <= jitter * (1 + 1e-5))
    assert np.abs(metres).max() > 0.5 * jitter  # it does move, by millimetres
    episode = [stage.windows.window_index(i)[0] for i in picks]
    for e in range(3):  # one offset per episode, another for each episode
        rows = metres[[b for b, x in enumerate(episode) if x == e]]
        np.testing.assert_allclose(rows, rows[:1].repeat(len(rows), 0), atol=1e-7)
    assert len(np.unique(metres[:, 2].round(7))) == 3
    assert not np.allclose(offsets_in_metres(1), metres, atol=1e-5)  # the next epoch moves
    np.testing.assert_allclose(offsets_in_metres(0), metres, atol=1e-7)  # a pure function
    assert not np.allclose(offsets_in_metres(0, seed=5), metres, atol=1e-5)
    seen: list[torch.Tensor] = []

    class Spy(torch.nn.Module):
        def forward(self, phi: torch.Tensor) -> torch.Tensor:
            seen.append(phi.detach().clone())
            return torch.zeros(*phi.shape[:-1], 6)

    stage.evaluate(Spy())
    assert torch.equal(seen[0][0], torch.from_numpy(np.concatenate([video, tool], 1)))
    for bad in (-0.001, float("nan"), 1.5):
        with pytest.raises(ValueError, match="tool_position_jitter_m"):
            dataclasses.replace(cfg, tool_position_jitter_m=bad)
    video_only = [FeatureEpisode(video, None, eps[0].wrench)]
    with pytest.raises(ValueError, match="needs tool data"):
        LSTMStage(video_only, video_only, cfg, 8, CPU, per_m)
    with pytest.raises(ValueError, match="position scales"):
        LSTMStage(eps, eps, cfg, 8, CPU)
    assert resolve_plan("cpu", "III").with_tool_position_jitter(0.004).lstm.tool_position_jitter_m


def test_time_steps_set_the_training_window_and_are_checked(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--time-steps T trains stage 2 on windows of T steps (recorded in the model, another net
    than the preset's T) and the model still runs whole episodes; a T under 2 and a T longer
    than every training episode are refused with exit 2 before anything is written (the
    latter before stage 1, from the episode lengths)."""
    t16 = "train --case I --preset quick --no-progress --time-steps 16"
    assert cli(t16, data=dataset, out=tmp_path / "t16" / "m") == 0
    header = read_model_header(tmp_path / "t16" / "m.json")
    assert header["config"]["time_steps"] == 16
    plain = train(_options(dataset, tmp_path / "plain" / "m", case="I"))
    assert plain.plan.model.time_steps == 32  # the quick preset's
    w16 = load_model(tmp_path / "t16" / "m.safetensors").model.state_dict()
    wp = load_model(plain.model.tensors).model.state_dict()
    assert any(not torch.equal(t, wp[n]) for n, t in w16.items())
    model = load_rcnn(tmp_path / "t16" / "m.json").model
    with torch.no_grad():  # a sequence far longer than T
        assert model(None, torch.zeros(1, 200, model.config.tool_dim)).shape == (1, 200, 6)
    assert resolve_plan("cpu", "III").with_time_steps(128).model.time_steps == 128
    for bad, says in (
        ("1", "argument --time-steps: must be >= 2, got 1"),  # RCNNConfig.time_steps' bound
        ("100000", "training windows of 100000 steps"),
    ):
        out = tmp_path / f"bad{bad}" / "m"
        words = f"train --case I --preset quick --no-progress --time-steps {bad}"
        rc = cli(words, data=dataset, out=out)
        assert rc == 2 and says in capsys.readouterr().err
        assert not out.parent.exists() or not any(out.parent.iterdir())


def test_tool_readout_trains_into_the_model_and_is_refused_without_tool_data(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--tool-readout trains the input-linear head term (its gains leave their zero start and
    the model file says so, so the estimator rebuilds it); case II, which has no tool data,
    is refused with exit 2 before anything is written."""
    words = "train --case I --preset quick --no-progress --tool-readout"
    assert cli(words, data=dataset, out=tmp_path / "ro" / "m") == 0
    header = read_model_header(tmp_path / "ro" / "m.json")
    assert header["config"]["tool_readout"] is True
    assert "linear in the tool data, not the paper's" in header["meta"]["training"]["label"]
    assert header["meta"]["training"]["plan"]["model"]["tool_readout"] is True
    model = load_rcnn(tmp_path / "ro" / "m.json").model
    gain = model.recurrent.readout_gain
    assert gain is not None and gain.weight.abs().max() > 0
    plain = train(_options(dataset, tmp_path / "plain" / "m", case="I"))
    assert not plain.plan.model.tool_readout
    assert load_rcnn(plain.model.config).model.recurrent.readout_gain is None
    out = tmp_path / "video" / "m"
    rc = cli("train --case II --preset quick --no-progress --tool-readout", data=dataset, out=out)
    assert rc == 2 and "tool_readout: case II" in capsys.readouterr().err
    assert not out.parent.exists() or not any(out.parent.iterdir())


def test_stored_states_see_the_episode_as_moved_this_epoch() -> None:
    """With stored_state and tool_position_jitter_m, a window starts from the state the net
    reaches over its episode moved by this epoch's offset, the offset its own steps carry:
    the carried state and the window agree on where the tool is."""
    from estimator.models.recurrent import RecurrentRegressor
    from estimator.training.stage2_lstm import FeatureEpisode, LSTMStage

    rng = np.random.default_rng(2)
    eps = [
        FeatureEpisode(
            None, rng.normal(size=(n, 5)).astype(np.float32), np.zeros((n, 6), np.float32)
        )
        for n in (30, 41)
    ]
    cfg = LSTMStageConfig(
        learning_rate=1e-3,
        batch_windows=4,
        loss_alpha=1.0,
        epochs=1,
        stored_state=True,
        tool_position_jitter_m=0.01,
    )
    stage = LSTMStage(eps, eps, cfg, 8, CPU, [40.0, 40.0, 60.0])
    net = RecurrentRegressor(5, hidden=8, layers=2, cell="cifg", dropout=0.0).eval()
    stage.begin_epoch(3, 0)
    stage.refresh(net)
    picks = [7, 20, 30, len(stage.windows) - 1]
    batch = stage.collate(picks)
    assert batch.state is not None
    for b, i in enumerate(picks):
        e, t = stage.windows.window_index(i)
        moved = eps[e].tool.copy()
        moved[:, :3] = batch.phi[b, 0, :3].numpy() - eps[e].tool[t, :3] + eps[e].tool[:, :3]
        state = net.initial_state(1)
        with torch.no_grad():
            for k in range(t):
                _, state = net.step(torch.from_numpy(moved[k : k + 1]), state)
        torch.testing.assert_close(batch.state.h[:, b], state.h[:, 0], rtol=0, atol=1e-5)
        torch.testing.assert_close(batch.state.c[:, b], state.c[:, 0], rtol=0, atol=1e-5)


def test_unknown_names_are_refused() -> None:
    """Unknown preset, case, loss or backbone raise ValueError naming the field."""
    assert set(PRESETS) == {"paper", "cpu", "quick"}
    for args, word in (
        (("gpu", "III"), "preset"),
        (("cpu", "IV"), "case"),
        (("cpu", "III", "C"), "loss"),
        (("cpu", "III", "A", "resnet"), "backbone"),
    ):
        with pytest.raises(ValueError, match=word):
            resolve_plan(*args)


# ------------------------------------------------------------------------------ batching


def test_augmentation_shifts_and_scales_each_clip_as_one() -> None:
    """Every frame of a clip moves by the same (dy, dx) with zero fill and gets the same gain."""
    torch.manual_seed(0)
    x = torch.zeros(6, 4, 3, 16, 16)
    x[..., 8, 8] = 1.0  # one bright pixel per frame and channel
    out = augment_clips(x, max_shift_px=3, gain=0.2)
    assert out.shape == x.shape
    moved = set()
    for clip in out:
        pos = [tuple(torch.nonzero(f[0]).tolist()[0]) for f in clip]
        val = {round(float(f[0].max()), 6) for f in clip}
        assert len(set(pos)) == 1 and len(val) == 1  # the whole clip moved and scaled alike
        (dy, dx), (g,) = (pos[0][0] - 8, pos[0][1] - 8), val
        assert max(abs(dy), abs(dx)) <= 3 and 0.8 <= g <= 1.2
        assert float(clip.abs().sum()) == pytest.approx(4 * 3 * g)  # nothing else appeared
        moved.add((dy, dx))
    assert len(moved) > 1  # clips get their own draws
    torch.manual_seed(0)
    a = augment_clips(x, 3, 0.2)
    torch.manual_seed(0)
    assert torch.equal(a, out)  # seeded by torch's generator


def test_cnn_stage_loss_follows_the_plan() -> None:
    """The cpu compact plan trains stage 1 with rho(x) = x and augmentation and gives the LSTM
    velocity inputs, and dropout 0.1 for tool data alone (table 3's 0.25 beside video); the
    paper plan keeps ln, no augmentation, X_tool only."""
    cpu = resolve_plan("cpu", "III", "A", "compact").cnn
    assert cpu is not None and not cpu.loss_log_rho
    assert cpu.augment_shift_px > 0 and cpu.augment_gain > 0
    with pytest.raises(ValueError, match="augment"):
        dataclasses.replace(cpu, augment_gain=1.5)
    for case in ("I", "III"):  # velocity inputs for rcnn and its tool baseline alike
        model = resolve_plan("cpu", case, "A", "compact").model
        assert model.tool_velocity_gain > 0
        assert model.dropout == (
            CPU_TOOL_ONLY_DROPOUT if case == "I" else PAPER_TABLE3[case].dropout
        )
        assert model.recurrent_input_dim == model.feature_dim * model.uses_video + 8 + 3
        assert model.tool_input_scale == (CPU_TOOL_INPUT_SCALE if case == "III" else 1.0)
        paper = resolve_plan("paper", case, "A", "vgg16").model
        assert paper.tool_velocity_gain == 0 and paper.tool_input_scale == 1.0
        assert paper.recurrent_input_dim == 4096 * paper.uses_video + 8


def test_epoch_batches_are_seeded_and_split_between_ranks(dataset: Path, tmp_path: Path) -> None:
    """Batches repeat for a seed, change per epoch, and two ranks get disjoint equal shares."""
    cfg = PreprocessConfig(out_size=32)
    eps = [
        FrameEpisode(cached_frames(tmp_path, p, cfg), np.zeros((120, 6), np.float32))
        for p in sorted(dataset.glob("*.h5"))
    ]
    plan = resolve_plan("quick", "III")
    assert plan.cnn is not None
    stage = CNNStage(eps, eps[:1], plan.cnn, torch.device("cpu"))
    a = np.stack(epoch_batches(stage, 0, seed=1))
    assert np.array_equal(a, np.stack(epoch_batches(stage, 0, seed=1)))
    assert not np.array_equal(a, np.stack(epoch_batches(stage, 1, seed=1)))
    r0 = np.stack(epoch_batches(stage, 0, 1, rank=0, world_size=2))
    r1 = np.stack(epoch_batches(stage, 0, 1, rank=1, world_size=2))
    assert len(r0) == len(r1) == iterations_per_epoch(stage, 2)
    assert not set(r0.ravel()) & set(r1.ravel())


def test_cnn_batches_are_clips_of_consecutive_frames(dataset: Path, tmp_path: Path) -> None:
    """Each clip of a stage-1 batch holds consecutive frames of one episode, in time order."""
    cfg = PreprocessConfig(out_size=32)
    paths = sorted(dataset.glob("*.h5"))
    ramp = np.repeat(np.arange(120, dtype=np.float32)[:, None], 6, axis=1)  # wrench = time index
    eps = [
        FrameEpisode(cached_frames(tmp_path, p, cfg), ramp + 1000 * i) for i, p in enumerate(paths)
    ]
    plan = resolve_plan("quick", "III")
    assert plan.cnn is not None
    stage = CNNStage(eps, eps[:1], plan.cnn, torch.device("cpu"))
    batch = stage.collate(epoch_batches(stage, 0, seed=0)[0])
    assert batch.frames.shape == (4, 8, 3, 32, 32)
    steps = batch.wrench[:, :, 0].diff(dim=1)
    assert torch.all(steps == 1.0)


# ------------------------------------------------------------------------------ end to end


def test_train_writes_a_model_that_rebuilds_itself(trained: Path, dataset: Path) -> None:
    """The saved RCNN carries its scales, preprocessing, split and per-epoch held-out metrics."""
    loaded = load_rcnn(trained)
    cfg = loaded.model.config
    assert cfg.case == "III" and set(cfg.normalization) == {
        "tool_offset",
        "tool_scale",
        "wrench_offset",
        "wrench_scale",
    }
    assert loaded.preprocess.out_size == cfg.input_size_px == 32
    meta = read_model_header(trained)["meta"]
    assert set(meta["data"]["train"]).isdisjoint(meta["data"]["heldout"])
    assert meta["data"]["tissue_textures"] == []  # synthetic episodes store no scenario
    assert meta["training"]["fidelity"] == "compact" and meta["estimator"] == "rcnn"
    for stage in ("cnn", "lstm"):
        history = meta["training"]["history"][stage]
        assert [r["epoch"] for r in history] == [0, 1]
        assert len(history[-1]["heldout"]["pcc"]) == 6
        assert history[-1]["throughput_per_s"] > 0
    # The scales are the normalizer's: physical wrench -> +/-5 on the training episodes.
    assert np.allclose(
        np.asarray(cfg.normalization["wrench_scale"]),
        5.0 / np.asarray(meta["normalizer"]["wrench_half_range"]),
    )


def test_features_are_extracted_once(trained: Path) -> None:
    """phi_video is cached per episode and equals the trained CNN's features of the frames."""
    run = run_dir_of(trained)
    files = sorted((run / "cache" / "features").glob("*.npy"))
    assert len(files) == 4
    stamps = [f.stat().st_mtime_ns for f in files]
    loaded = load_rcnn(trained)
    backbone = loaded.model.backbone
    assert backbone is not None
    episode = Path(read_model_header(trained)["meta"]["data"]["dir"]) / "ep00.h5"
    feats = cached_features(run / "cache", episode, backbone, loaded.preprocess)
    assert [f.stat().st_mtime_ns for f in files] == stamps  # read back, not recomputed
    frames = cached_frames(run / "cache", episode, loaded.preprocess)
    assert np.allclose(feats, extract_features(backbone, frames), atol=1e-6)


def test_frame_cache_of_long_episodes_goes_through_disk(
    dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Above the in-memory limit the offline frames go through a float32 memmap: same cache."""
    cfg = PreprocessConfig(out_size=32)
    episode = dataset / "ep01.h5"
    small = np.array(cached_frames(tmp_path / "a", episode, cfg))
    monkeypatch.setattr(features, "_IN_MEMORY_LIMIT_BYTES", 0)
    big = cached_frames(tmp_path / "b", episode, cfg)
    assert big.dtype == np.float16 and np.array_equal(small, big)
    assert [p.name for p in (tmp_path / "b" / "frames").iterdir()] == [
        features.frames_path(tmp_path / "b", episode, cfg, 0, "offline").name
    ]  # no temporary file left behind


def test_resume_ends_with_the_same_weights(
    trained: Path, dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Interrupted in each stage and resumed, training ends bit-identical to an uninterrupted
    run (the `trained` fixture: the same options through the CLI); each resume says the
    stage and step it goes on from."""
    part = train(_options(dataset, tmp_path / "b" / "m", stop_after=5))
    assert not part.completed
    assert (part.run_dir / "cnn_state.json").is_file()
    capsys.readouterr()
    again = train(_options(dataset, tmp_path / "b" / "m", stop_after=10, resume=True))
    assert not again.completed  # now interrupted in stage 2
    assert "cnn: resuming at step 5 of " in capsys.readouterr().out
    done = train(_options(dataset, tmp_path / "b" / "m", resume=True))
    assert done.completed
    said = capsys.readouterr().out
    assert "cnn: finished in the run resumed" in said and "lstm: resuming at step " in said
    wa, wb = load_model(trained).model, load_model(done.model.tensors).model
    for (name, ta), tb in zip(wa.state_dict().items(), wb.state_dict().values(), strict=True):
        assert torch.equal(ta, tb), name
    whole = read_model_header(trained)["meta"]["training"]["history"]
    for stage in ("cnn", "lstm"):
        assert [r["heldout"] for r in done.history[stage]] == [r["heldout"] for r in whole[stage]]


def test_resume_refuses_other_options(trained: Path, dataset: Path) -> None:
    """--resume with another seed, or a rerun without --resume, is refused with the reason."""
    with pytest.raises(ValueError, match="seed"):
        train(_options(dataset, trained, resume=True, seed=7))
    with pytest.raises(ValueError, match="--resume"):
        train(_options(dataset, trained))
    rc = cli("train --preset quick --no-progress", data=dataset, out=trained)
    assert rc == 2


def test_case_I_has_no_cnn_and_learns_from_tool_data(dataset: Path, tmp_path: Path) -> None:
    """Case I skips stage 1 and its held-out error falls as the LSTM trains on phi_tool."""
    result = train(_options(dataset, tmp_path / "tool", case="I", lstm_iterations=40))
    model = load_model(result.model.tensors).model
    assert isinstance(model, RCNN) and model.backbone is None
    assert "cnn" not in result.history and not (result.run_dir / "cache").exists()
    history = result.history["lstm"]
    first, last = history[0]["heldout"], history[-1]["heldout"]
    assert last["rmse_normalized_mean"] < first["rmse_normalized_mean"]


def test_rank_file_records_the_process(trained: Path) -> None:
    """A single-process run leaves ranks/rank0.json with world size 1 and the step counts."""
    info = json.loads((run_dir_of(trained) / "ranks" / "rank0.json").read_text())
    assert info["world_size"] == 1 and info["pid"] == os.getpid()
    assert info["steps"]["cnn"] > 0 and info["steps"]["lstm"] > 0


# ------------------------------------------------------------------------- stored state


def test_stored_states_are_where_the_net_is_when_it_runs_the_whole_episode() -> None:
    """With stored_state, a window starting at step t of an episode starts from the state the
    net reaches after steps 0 .. t-1 of it (zeros at t = 0), for episodes of unequal length
    run side by side; without it, windows start from zeros (state None)."""
    from estimator.models.recurrent import RecurrentRegressor
    from estimator.training.stage2_lstm import FeatureEpisode, LSTMStage, stored_share_mask

    rng = np.random.default_rng(1)
    eps = [
        FeatureEpisode(
            None, rng.normal(size=(n, 5)).astype(np.float32), np.zeros((n, 6), np.float32)
        )
        for n in (30, 47)
    ]
    cfg = LSTMStageConfig(learning_rate=1e-3, batch_windows=4, loss_alpha=1.0, epochs=1)
    net = RecurrentRegressor(5, hidden=8, layers=2, cell="cifg", dropout=0.5)
    plain = LSTMStage(eps, eps, cfg, time_steps=8, device=torch.device("cpu"))
    plain.refresh(net)  # stored_state off: nothing to do
    assert plain.collate([0, 1]).state is None
    stage = LSTMStage(eps, eps, dataclasses.replace(cfg, stored_state=True), 8, torch.device("cpu"))
    with pytest.raises(RuntimeError, match="refresh"):
        stage.collate([0])
    net.train()
    stage.refresh(net)
    assert net.training  # the refresh ran in eval mode and put the mode back
    picks = [0, 5, 22, len(stage.windows) - 1]  # episode 0 at 0, 5, 22; episode 1 at its end
    batch = stage.collate(picks)
    assert batch.state is not None
    net.eval()
    for b, i in enumerate(picks):
        e, t = stage.windows.window_index(i)
        state = net.initial_state(1)
        with torch.no_grad():
            for k in range(t):
                _, state = net.step(torch.from_numpy(eps[e].tool[k : k + 1]), state)
        torch.testing.assert_close(batch.state.h[:, b], state.h[:, 0], rtol=0, atol=1e-6)
        torch.testing.assert_close(batch.state.c[:, b], state.c[:, 0], rtol=0, atol=1e-6)
    assert stage.windows.window_index(picks[0])[1] == 0 and not batch.state.h[:, 0].any()
    assert stage.windows.window_index(picks[-1])[0] == 1
    # a share of the windows keeps zeros instead: none with share 0, a fixed half with 0.5
    for share in (0.0, 0.5):
        part = LSTMStage(
            eps,
            eps,
            dataclasses.replace(cfg, stored_state=True, stored_state_share=share),
            8,
            torch.device("cpu"),
        )
        part.refresh(net)
        every = list(range(len(part.windows)))
        got = part.collate(every).state
        assert got is not None
        kept = got.h.abs().sum(dim=(0, 2)) > 0  # per window: a non-zero start state
        starts_later = torch.tensor([part.windows.window_index(i)[1] > 0 for i in every])
        want = torch.from_numpy(stored_share_mask(every, share)) & starts_later
        assert torch.equal(kept, want)
        assert abs(float(want.float().mean()) - share) < 0.15
    with pytest.raises(ValueError, match="stored_state_share"):
        dataclasses.replace(cfg, stored_state_share=1.5)


def test_resume_with_stored_state_ends_with_the_same_weights(dataset: Path, tmp_path: Path) -> None:
    """Stored states are refreshed from the weights each epoch started with, also when a run
    resumes inside an epoch, so the resumed run ends bit-identical to an uninterrupted one;
    and the option changes what is learned."""
    kw: dict[str, object] = {"case": "I", "stored_state": True}
    whole = train(_options(dataset, tmp_path / "a" / "m", **kw))
    part = train(_options(dataset, tmp_path / "b" / "m", stop_after=3, **kw))
    assert not part.completed
    saved = read_model_header(part.run_dir / "lstm_refresh.json")["meta"]
    assert saved["epoch"] == 1  # interrupted inside epoch 1 (2 steps per epoch), at step 3
    assert read_model_header(part.run_dir / "lstm.json")["meta"]["iteration"] == 3
    done = train(_options(dataset, tmp_path / "b" / "m", resume=True, **kw))
    wa = load_model(whole.model.tensors).model.state_dict()
    wb = load_model(done.model.tensors).model.state_dict()
    for name, ta in wa.items():
        assert torch.equal(ta, wb[name]), name
    assert done.plan.lstm.stored_state
    zeros = train(_options(dataset, tmp_path / "c" / "m", case="I"))
    wz = load_model(zeros.model.tensors).model.state_dict()
    assert any(not torch.equal(ta, wz[name]) for name, ta in wa.items())
    # plan.json names the option only when on, so runs begun before it existed still resume
    plan_of = lambda r: json.loads((r.run_dir / "plan.json").read_text())["plan"]["lstm"]  # noqa: E731
    assert plan_of(part)["stored_state"] is True and "stored_state" not in plan_of(zeros)


def test_tool_position_jitter_trains_differently_and_is_recorded(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--tool-position-jitter reaches stage 2 (another net than without it, the same net again
    for the same seed) and plan.json names it only when on; a negative value is refused by the
    CLI with exit 2, naming the option's field, before anything is written."""
    kw: dict[str, object] = {"case": "I", "tool_position_jitter_m": 0.005}
    a = train(_options(dataset, tmp_path / "a" / "m", **kw))
    b = train(_options(dataset, tmp_path / "b" / "m", **kw))
    plain = train(_options(dataset, tmp_path / "c" / "m", case="I"))
    wa, wb, wp = (load_model(r.model.tensors).model.state_dict() for r in (a, b, plain))
    assert all(torch.equal(t, wb[n]) for n, t in wa.items())  # seeded: reproducible
    assert any(not torch.equal(t, wp[n]) for n, t in wa.items())
    plan_of = lambda r: json.loads((r.run_dir / "plan.json").read_text())["plan"]["lstm"]  # noqa: E731
    assert plan_of(a)["tool_position_jitter_m"] == 0.005
    assert "tool_position_jitter_m" not in plan_of(plain)
    out = tmp_path / "bad" / "m"
    rc = cli(
        "train --case I --preset quick --no-progress --tool-position-jitter -0.001",
        data=dataset,
        out=out,
    )
    # LSTMStageConfig.tool_position_jitter_m's bound, refused by the generated option
    assert rc == 2 and "--tool-position-jitter: must be >= 0.0" in capsys.readouterr().err
    assert not out.parent.exists() or not any(out.parent.iterdir())


@pytest.mark.parametrize(
    ("scenario", "textures"),
    [('[tissue]\ntexture = "grid"\n', ["grid"]), ("[tissue]\nfriction = 0.6\n", ["blotch"])],
)
def test_the_data_record_names_the_tissue_look_of_the_training_frames(
    tmp_path: Path, scenario: str, textures: list[str]
) -> None:
    """`meta.data.tissue_textures` is the set of looks of the training episodes, read from
    their stored scenarios (a pre-v4 scenario without the key counts as "blotch")."""
    write_synthetic_episodes(tmp_path)
    for path in tmp_path.glob("*.h5"):
        with h5py.File(path, "r+") as f:
            f.attrs["scenario_toml"] = scenario
    opts = _options(tmp_path, tmp_path / "model")
    assert prepare_data(opts).describe(opts)["tissue_textures"] == textures


# ------------------------------------------------------------------------------ refusals


def _argparse_exit(argv: list[str]) -> int:
    """The exit code argparse gives `estimator ARGV` (it raises SystemExit on a bad value)."""
    with pytest.raises(SystemExit) as stop:
        main(argv)
    return int(stop.value.code or 0)


@pytest.mark.parametrize(
    ("words", "message"),
    [
        ("--seed -1", "argument --seed: must be >= 0, got -1"),
        ("--case armax --seed -1", "argument --seed: must be >= 0, got -1"),
        ("--threads 0", "argument --threads: must be >= 1, got 0"),
        ("--threads -3", "argument --threads: must be >= 1, got -3"),
        ("--max-train-episodes 0", "argument --max-train-episodes: must be >= 1"),
        ("--device cuda", "argument --device: 'cuda': CUDA is not available in this torch build"),
        ("--device bogus", "argument --device: 'bogus': not a torch device"),
    ],
    ids=["seed", "armax-seed", "threads-0", "threads-neg", "max-train", "cuda", "bogus"],
)
def test_bad_values_are_refused_at_parsing_naming_the_option(
    dataset: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    no_cuda: None,
    words: str,
    message: str,
) -> None:
    """A negative seed, fewer than one thread or episode, and a device this torch build
    cannot run on exit 2 at argument parsing, naming the option; no MODEL.run/ is made."""
    out = tmp_path / "m"
    argv = ["train", "--data", str(dataset), "--out", str(out), "--preset", "quick"]
    assert _argparse_exit([*argv, *words.split()]) == 2
    assert message in capsys.readouterr().err
    assert not run_dir_of(out).exists() and not any(tmp_path.iterdir())


def test_library_refuses_bad_values_before_reading_data(
    dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, no_cuda: None
) -> None:
    """`train` and `train_armax` refuse a negative seed, zero threads and an unusable device
    (naming the option) before any episode is read or a run directory made."""

    def not_reached(*args: object, **kw: object) -> None:
        raise AssertionError("episodes were read before the options were checked")

    monkeypatch.setattr(trainer, "prepare_data", not_reached)
    out = tmp_path / "m"
    for bad, match in (
        ({"seed": -1}, "^seed: must be >= 0, got -1"),  # TrainOptions' own field bounds
        ({"threads": 0}, "^threads: must be >= 1, got 0"),
        ({"device": "cuda"}, "--device 'cuda': CUDA is not available in this torch build"),
        ({"device": "bogus"}, "--device 'bogus': not a torch device"),
        ({"resume": True, "overwrite": True}, "--resume and --overwrite exclude each other"),
    ):
        with pytest.raises(ValueError, match=match):
            train(_options(dataset, out, **bad))
        with pytest.raises(ValueError, match=match):
            train_armax(_options(dataset, out, case="armax", **bad))
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("case", ["III", "armax"])
def test_out_under_a_file_is_refused_before_reading_data(
    dataset: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    case: str,
) -> None:
    """--out inside a file exits 2 naming --out and the file, before any episode is read."""

    def not_reached(*args: object, **kw: object) -> None:
        raise AssertionError("episodes were read before --out was checked")

    monkeypatch.setattr(trainer, "prepare_data", not_reached)
    afile = tmp_path / "afile"
    afile.write_text("keep")
    rc = cli(f"train --case {case} --preset quick --no-progress", data=dataset, out=afile / "m")
    err = capsys.readouterr().err
    assert rc == 2 and f"--out {afile / 'm'}: the model's folder {afile} exists and is not" in err
    assert afile.read_text() == "keep"


def test_damaged_frames_fail_train_by_name_and_leave_no_run(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Damaged frames end `train` with exit 2 naming the file; the MODEL.run/ this attempt
    made is removed (it would block the corrected rerun), one it did not make is kept."""
    data = tmp_path / "data"
    shutil.copytree(dataset, data)
    damage_frames(data / "ep01.h5")
    out = tmp_path / "m"
    rc = cli("train --case III --preset quick --no-progress", data=data, out=out)
    assert rc == 2 and "ep01.h5: damaged frames of camera 0" in capsys.readouterr().err
    assert not run_dir_of(out).exists() and not out.with_suffix(".json").exists()
    kept = run_dir_of(out)
    kept.mkdir()
    (kept / "notes.txt").write_text("mine")
    rc = cli("train --case III --preset quick --no-progress --overwrite", data=data, out=out)
    assert rc == 2 and "ep01.h5: damaged frames" in capsys.readouterr().err
    assert (kept / "notes.txt").read_text() == "mine"


def test_a_model_at_out_is_replaced_only_with_overwrite(
    trained: Path, dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Training (RCNN or ARMAX) into a stem that holds a model but no run exits 2 naming
    --overwrite and leaves the model as it was; ARMAX with --overwrite replaces an RCNN's
    JSON and removes its now orphaned .safetensors."""
    stem = tmp_path / "x"
    for f in checkpoint_files(trained):
        shutil.copy(f, stem.with_name(stem.name + f.suffix))
    rcnn = checkpoint_files(stem)
    before = rcnn.config.read_text()
    for case in ("armax", "III"):
        rc = cli(f"train --case {case} --preset quick --no-progress", data=dataset, out=stem)
        err = capsys.readouterr().err
        assert rc == 2 and "a model already" in err and "--overwrite" in err, case
        assert rcnn.config.read_text() == before and rcnn.tensors.is_file()
    assert not run_dir_of(stem).exists()
    assert cli("train --case armax --overwrite", data=dataset, out=stem) == 0
    assert json.loads(rcnn.config.read_text())["format"] == ARMAX_FORMAT
    assert not rcnn.tensors.exists()

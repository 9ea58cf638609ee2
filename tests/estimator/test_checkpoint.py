"""Tests of model and training-state files (safetensors + JSON)."""

from __future__ import annotations

import json
import os
import pickle
import re
import signal
import stat
from pathlib import Path

import pytest
import torch
from torch import nn

from estimator.checkpoint import (
    FORMAT_VERSION,
    load_model,
    load_training_state,
    read_model_header,
    save_model,
    save_training_state,
)
from estimator.exceptions import ModelFileError
from estimator.model_info import checkpoint_files
from estimator.models import RCNN, CompactCNN, RCNNConfig, RecurrentRegressor
from estimator.stop_signals import signals_deferred

SMALL = RCNNConfig(input_size_px=32, feature_dim=16, hidden=8)


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


def _trained_rcnn() -> RCNN:
    """A small RCNN whose batch-norm statistics moved away from their defaults."""
    model = RCNN(SMALL)
    model.train()
    with torch.no_grad():
        model(torch.randn(2, 3, 3, 32, 32), torch.randn(2, 3, 8))
    return model.eval()


def _inputs() -> tuple[torch.Tensor, torch.Tensor]:
    return torch.randn(1, 4, 3, 32, 32), torch.randn(1, 4, 8)


def test_round_trip_reproduces_outputs_exactly(tmp_path: Path) -> None:
    """A saved and reloaded RCNN gives bit-identical outputs and the same config."""
    model = _trained_rcnn()
    files = save_model(tmp_path / "rcnn", model, extra_meta={"epochs": 3})
    assert files == (tmp_path / "rcnn.safetensors", tmp_path / "rcnn.json")
    loaded, config = load_model(files.tensors)
    assert isinstance(loaded, RCNN) and not loaded.training
    assert RCNNConfig.from_dict(config) == SMALL
    frames, tool = _inputs()
    with torch.no_grad():
        assert torch.equal(loaded(frames, tool), model(frames, tool))
    header = read_model_header(files.config)
    assert header["meta"] == {"epochs": 3} and header["format_version"] == FORMAT_VERSION
    assert header["tensors"]["recurrent.head.weight"] == {"shape": [6, 8], "dtype": "float32"}


@pytest.mark.parametrize("spec", ["stem", "json", "safetensors", "dir"])
def test_load_accepts_either_file_the_stem_or_a_directory(tmp_path: Path, spec: str) -> None:
    """load_model finds the pair from <stem>, <stem>.json, <stem>.safetensors or a directory."""
    stem = tmp_path / "model"
    save_model(tmp_path if spec == "dir" else stem, RecurrentRegressor(4, 5))
    path = {"stem": stem, "json": stem.with_suffix(".json"), "dir": tmp_path}.get(
        spec, stem.with_suffix(".safetensors")
    )
    assert isinstance(load_model(path).model, RecurrentRegressor)


@pytest.mark.parametrize(
    "model",
    [
        CompactCNN(channels=(4, 8), feature_dim=8),
        RecurrentRegressor(3, 4, layers=1, cell="gru"),
        RCNN(RCNNConfig(case="I", hidden=4, cell="lstm")),
    ],
    ids=["compact", "recurrent", "rcnn-case-I"],
)
def test_every_model_type_round_trips(tmp_path: Path, model: nn.Module) -> None:
    """Each registered model type comes back with an identical state dict."""
    save_model(tmp_path / "m", model)
    loaded = load_model(tmp_path / "m").model
    assert type(loaded) is type(model)
    own = model.state_dict()
    assert all(torch.equal(v, own[k]) for k, v in loaded.state_dict().items())


@pytest.mark.parametrize("suffix", [".pt", ".pth", ".pkl", ".ckpt"])
def test_pickle_files_are_refused(tmp_path: Path, suffix: str) -> None:
    """Pickle-based files are refused by name, before anything is read."""
    path = tmp_path / f"model{suffix}"
    torch.save(RecurrentRegressor(2, 2).state_dict(), path)
    with pytest.raises(ModelFileError, match="pickle"):
        load_model(path)
    with pytest.raises(ModelFileError, match="pickle"):
        save_model(path, RecurrentRegressor(2, 2))


@pytest.mark.parametrize("which", ["tensors", "config"])
def test_missing_file_names_it(tmp_path: Path, which: str) -> None:
    """A missing half of the pair raises ModelFileError naming that file."""
    files = save_model(tmp_path / "m", RecurrentRegressor(2, 2))
    getattr(files, which).unlink()
    with pytest.raises(ModelFileError, match=getattr(files, which).name):
        load_model(tmp_path / "m")


def test_corrupt_tensor_file(tmp_path: Path) -> None:
    """Garbage or a pickle in the .safetensors file raises ModelFileError naming it."""
    files = save_model(tmp_path / "m", RecurrentRegressor(2, 2))
    files.tensors.write_bytes(b"\x00garbage")
    with pytest.raises(ModelFileError, match=r"m\.safetensors: not a readable safetensors"):
        load_model(files.config)
    files.tensors.write_bytes(pickle.dumps({"head.weight": [1.0]}))
    with pytest.raises(ModelFileError, match=r"m\.safetensors: not a readable safetensors"):
        load_model(files.config)


def test_corrupt_json(tmp_path: Path) -> None:
    """An unparsable JSON raises ModelFileError naming it."""
    files = save_model(tmp_path / "m", RecurrentRegressor(2, 2))
    files.config.write_text("{not json")
    with pytest.raises(ModelFileError, match=r"m\.json: not a readable JSON"):
        load_model(files.tensors)


def _edit_json(path: Path, **changes: object) -> None:
    header = json.loads(path.read_text())
    for key, value in changes.items():
        if key == "config":
            assert isinstance(value, dict)
            header["config"].update(value)
        else:
            header[key] = value
    path.write_text(json.dumps(header))


def test_other_format_version_is_refused(tmp_path: Path) -> None:
    """A JSON of another format version raises ModelFileError saying so."""
    files = save_model(tmp_path / "m", RecurrentRegressor(2, 2))
    _edit_json(files.config, format_version=FORMAT_VERSION + 1)
    with pytest.raises(ModelFileError, match="format_version 2"):
        load_model(files.config)


def test_shape_mismatch_with_config_is_refused(tmp_path: Path) -> None:
    """Tensors that do not fit the architecture of the config raise ModelFileError."""
    files = save_model(tmp_path / "m", RecurrentRegressor(3, 8))
    _edit_json(files.config, config={"hidden": 16})
    with pytest.raises(ModelFileError, match=r"m\.safetensors: .* has shape \[.*needs"):
        load_model(files.config)


def test_invalid_config_is_refused(tmp_path: Path) -> None:
    """A config the model class rejects raises ModelFileError naming the JSON and key."""
    files = save_model(tmp_path / "m", _trained_rcnn())
    _edit_json(files.config, config={"cell": "rnn"})
    with pytest.raises(ModelFileError, match=r"m\.json: config does not build a rcnn: cell"):
        load_model(files.config)


def test_tensors_of_another_model_are_refused(tmp_path: Path) -> None:
    """A .safetensors that is not the one its JSON lists raises ModelFileError."""
    save_model(tmp_path / "a", RecurrentRegressor(2, 2))
    files_b = save_model(tmp_path / "b", CompactCNN(channels=(4,), feature_dim=4))
    (tmp_path / "a.safetensors").replace(files_b.tensors)
    with pytest.raises(ModelFileError, match=r"b\.safetensors: does not match b\.json"):
        load_model(tmp_path / "b")


def test_save_refuses_a_config_that_does_not_rebuild(tmp_path: Path) -> None:
    """save_model checks that its config rebuilds the same tensors, and writes nothing if not."""
    with pytest.raises(ValueError, match="does not rebuild"):
        save_model(
            tmp_path / "m", RecurrentRegressor(3, 8), config_dict={"input_dim": 3, "hidden": 9}
        )
    assert not any(tmp_path.iterdir())


def _step(model: nn.Module, opt: torch.optim.Optimizer, x: torch.Tensor) -> None:
    opt.zero_grad()
    model(x).square().mean().backward()
    opt.step()


@pytest.mark.parametrize("optimizer", [torch.optim.RMSprop, torch.optim.Adam])
def test_training_state_resumes_identically(tmp_path: Path, optimizer: type) -> None:
    """Save model + optimizer mid-training, reload both: the next step is bit-identical."""
    x = torch.randn(2, 3, 4)
    model = RecurrentRegressor(4, 5)
    opt = optimizer(model.parameters(), lr=0.0025)
    for _ in range(2):
        _step(model, opt, x)
    save_model(tmp_path / "model", model)
    save_training_state(tmp_path / "train", opt, {"step": 2, "epoch": 1}, {"run": "t"})

    resumed = load_model(tmp_path / "model").model.train()
    opt2 = optimizer(resumed.parameters(), lr=1.0)
    state = load_training_state(tmp_path / "train", opt2)
    assert state.counters == {"step": 2, "epoch": 1} and state.meta == {"run": "t"}
    assert opt2.param_groups[0]["lr"] == 0.0025
    model.train()
    _step(model, opt, x)
    _step(resumed, opt2, x)
    for a, b in zip(model.parameters(), resumed.parameters(), strict=True):
        assert torch.equal(a, b)


def test_training_state_of_other_shapes_is_refused(tmp_path: Path) -> None:
    """Optimizer state for other parameter shapes or another optimizer type is refused."""
    model = RecurrentRegressor(4, 5)
    opt = torch.optim.RMSprop(model.parameters())
    _step(model, opt, torch.randn(1, 2, 4))
    files = save_training_state(tmp_path / "train", opt, {"step": 1})
    other = RecurrentRegressor(4, 6)
    with pytest.raises(ModelFileError, match=r"train\.safetensors: state\.\d+\.\w+ has shape"):
        load_training_state(files.tensors, torch.optim.RMSprop(other.parameters()))
    with pytest.raises(ModelFileError, match="RMSprop optimizer, not of a SGD"):
        load_training_state(files.tensors, torch.optim.SGD(model.parameters(), lr=0.1))
    with pytest.raises(ModelFileError, match="format"):
        load_model(files.config)


def test_checkpoint_files_naming() -> None:
    """Stems, either file name and directories map to <name>.safetensors + <name>.json."""
    assert checkpoint_files("models/default.json") == checkpoint_files("models/default")
    assert checkpoint_files("models/") == (
        Path("models/model.safetensors"),
        Path("models/model.json"),
    )
    assert checkpoint_files("a/rcnn.v2").config == Path("a/rcnn.v2.json")


def test_a_pair_torn_between_two_saves_is_refused(tmp_path: Path) -> None:
    """The tensors of one save beside the JSON of the next (a SIGKILL between the two writes)
    have the same names and shapes, yet are refused: each save marks both files with one
    token. Files written before the token (neither has one) still load."""
    first = save_model(tmp_path / "m", RecurrentRegressor(2, 2))
    old_tensors = first.tensors.read_bytes()
    torch.manual_seed(1)
    save_model(tmp_path / "m", RecurrentRegressor(2, 2))
    first.tensors.write_bytes(old_tensors)
    with pytest.raises(ModelFileError, match="come from different saves"):
        load_model(tmp_path / "m")
    header = json.loads(first.config.read_text())
    del header["pair"]
    first.config.write_text(json.dumps(header))
    with pytest.raises(ModelFileError, match="come from different saves"):  # one has a token
        load_model(tmp_path / "m")


def test_saved_files_are_readable_by_others_as_the_umask_allows(tmp_path: Path) -> None:
    """Both files get the mode open() would give them (0644 under umask 022), so a service
    under another account can read a model."""
    old = os.umask(0o022)
    try:
        files = save_model(tmp_path / "m", RecurrentRegressor(2, 2))
    finally:
        os.umask(old)
    assert [stat.S_IMODE(f.stat().st_mode) for f in files] == [0o644, 0o644]


def test_ctrl_c_during_a_save_lands_after_it() -> None:
    """SIGINT (and SIGTERM) raised while a checkpoint is written is held back until the
    writing block ends: the KeyboardInterrupt comes after both files, never between."""
    reached = False
    with pytest.raises(KeyboardInterrupt):
        with signals_deferred():
            os.kill(os.getpid(), signal.SIGINT)
            reached = True  # no KeyboardInterrupt inside the block
    assert reached


def test_ctrl_c_received_by_another_thread_during_a_save_lands_after_it() -> None:
    """A process-directed signal may reach any thread (torch's workers, not the main one);
    it is held back all the same, and the handlers in place before the block are back
    after it."""
    import threading

    before = signal.getsignal(signal.SIGINT)
    reached = False
    with pytest.raises(KeyboardInterrupt):
        with signals_deferred():
            sender = threading.Thread(target=signal.raise_signal, args=(signal.SIGINT,))
            sender.start()
            sender.join()
            for _ in range(1000):  # bytecodes in the main thread: where a handler would run
                reached = not reached
            reached = True
    assert reached
    assert signal.getsignal(signal.SIGINT) is before


def test_a_file_that_is_not_a_model_is_named_as_such(tmp_path: Path) -> None:
    """Loading an existing file that is not a model (no .json beside it) says that file is
    not a model file and which one was looked for; a missing path says file not found."""
    from estimator.checkpoint import read_model_header
    from estimator.estimators.armax import ArmaxModel

    other = tmp_path / "passwd"
    other.write_text("root:x:0:0")
    for load in (read_model_header, ArmaxModel.load):
        with pytest.raises(ModelFileError, match=r"passwd: not a model file .*passwd\.json"):
            load(other)
        with pytest.raises(ModelFileError, match=r"nothing\.json: file not found"):
            load(tmp_path / "nothing")


def test_a_model_with_nan_weights_is_refused_naming_the_tensors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A checkpoint whose weights hold NaN is refused when it loads, naming the file and the
    tensor, and `teleop run` with it exits 2 printing that reason (it used to run on without
    feedback and without a word)."""
    import shutil

    import safetensors.torch

    from estimator.checkpoint import load_model
    from teleop.cli import main as teleop_main

    shipped = Path(__file__).resolve().parents[2] / "models" / "rcnn_compact_IIIA"
    stem = tmp_path / "nan_model"
    shutil.copy(shipped.with_suffix(".json"), stem.with_suffix(".json"))
    tensors = safetensors.torch.load_file(str(shipped.with_suffix(".safetensors")))
    with safetensors.safe_open(str(shipped.with_suffix(".safetensors")), "pt") as f:
        metadata = f.metadata()  # the save's id, which pairs the weights with their JSON
    name = sorted(n for n, t in tensors.items() if t.is_floating_point())[0]
    tensors[name] = tensors[name].clone()
    tensors[name].view(-1)[0] = float("nan")
    safetensors.torch.save_file(tensors, str(stem.with_suffix(".safetensors")), metadata=metadata)
    with pytest.raises(ModelFileError, match=f"not finite.*{re.escape(name)}"):
        load_model(stem.with_suffix(".json"))
    push = Path(__file__).resolve().parents[2] / "scenarios" / "push.toml"
    argv = ["run", str(push), "--estimator", "rcnn", "--model", str(stem.with_suffix(".json"))]
    argv += ["--in-process", "--quiet", "--set", "duration_s=0.05", "--out", str(tmp_path / "o")]
    assert teleop_main(argv) == 2
    err = capsys.readouterr().err
    assert "not finite" in err and name in err

"""Peephole connections (the paper's LSTM): the vanilla LSTM's step, its torch-compatible
weights, the presets' choices, the option and the saved model."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from torch import nn

from estimator.checkpoint import load_model, read_model_header, save_model
from estimator.cli import build_parser, main
from estimator.experiments.synthetic import write_synthetic_episodes
from estimator.models import RCNN, RCNNConfig, RecurrentRegressor
from estimator.models.recurrent import GRUCell, LSTMCell
from estimator.training.departures import PAPER_PRESET_DEPARTURES, departures
from estimator.training.options import TrainOptions
from estimator.training.presets import CPU_PEEPHOLE, resolve_plan

SHIPPED = Path(__file__).resolve().parents[2] / "models"


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


def _sigmoid(v: float) -> float:
    return 1.0 / (1.0 + math.exp(-v))


def test_lstm_without_peepholes_is_torchs_cell_by_name_and_value() -> None:
    """peephole=False keeps exactly torch's nn.LSTMCell parameters (under ``cell.``), so the
    models saved before the option load; and the step is torch's."""
    ours = LSTMCell(3, 5)
    torch_cell = nn.LSTMCell(3, 5)
    assert list(ours.state_dict()) == [f"cell.{k}" for k in torch_cell.state_dict()]
    assert list(ours.state_dict()) == ["cell.weight_ih", "cell.weight_hh", "cell.bias_ih",
                                       "cell.bias_hh"]  # fmt: skip
    assert {k: v.shape for k, v in ours.cell.state_dict().items()} == {
        k: v.shape for k, v in torch_cell.state_dict().items()
    }
    torch_cell.load_state_dict(ours.cell.state_dict())
    x, h, c = torch.randn(4, 3), torch.randn(4, 5), torch.randn(4, 5)
    for a, b in zip(ours(x, h, c), torch_cell(x, (h, c)), strict=True):
        assert torch.equal(a, b)
    model = RecurrentRegressor(3, 5, layers=2, cell="lstm")
    assert "cells.1.cell.weight_hh" in model.state_dict()
    assert not any("peep" in k for k in model.state_dict())


def test_lstm_peepholes_add_three_diagonal_weights_to_the_same_layout() -> None:
    """peephole=True: torch's four tensors, gate rows [i, f, g, o], plus p_i, p_f, p_o (H,)."""
    sd = LSTMCell(3, 5, peephole=True).state_dict()
    assert {k: tuple(v.shape) for k, v in sd.items()} == {
        "cell.weight_ih": (20, 3),
        "cell.weight_hh": (20, 5),
        "cell.bias_ih": (20,),
        "cell.bias_hh": (20,),
        "peep_i": (5,),
        "peep_f": (5,),
        "peep_o": (5,),
    }
    assert all(not sd[k].any() for k in ("peep_i", "peep_f", "peep_o"))  # start at zero


def test_zero_peepholes_equal_torchs_lstm_cell() -> None:
    """With the peepholes at zero the hand-written step is torch's LSTMCell (atol 1e-6),
    over several steps and with gradients flowing to the peepholes."""
    peep = LSTMCell(6, 8, peephole=True)
    ref = nn.LSTMCell(6, 8)
    ref.load_state_dict(peep.cell.state_dict())
    h = c = torch.zeros(3, 8)
    h_ref, c_ref = h, c
    for _ in range(5):
        x = torch.randn(3, 6)
        h, c = peep(x, h, c)
        h_ref, c_ref = ref(x, (h_ref, c_ref))
        torch.testing.assert_close(h, h_ref, atol=1e-6, rtol=0)
        torch.testing.assert_close(c, c_ref, atol=1e-6, rtol=0)
    h.sum().backward()
    assert peep.peep_i is not None and peep.peep_i.grad is not None
    assert peep.peep_i.grad.abs().sum() > 0


def test_peephole_step_against_a_hand_computed_one() -> None:
    """D = 1, H = 1, fixed weights: each gate by hand, p_i and p_f on c_prev, p_o on c_new."""
    cell = LSTMCell(1, 1, peephole=True)
    w_ih = [0.5, -0.3, 0.8, 0.2]  # rows i, f, g, o
    w_hh = [0.1, 0.4, -0.6, 0.7]
    b_ih = [0.05, 0.1, -0.05, 0.0]
    b_hh = [0.0, 0.2, 0.1, -0.1]
    p_i, p_f, p_o = 0.3, -0.2, 0.9
    with torch.no_grad():
        cell.cell.weight_ih.copy_(torch.tensor(w_ih).view(4, 1))
        cell.cell.weight_hh.copy_(torch.tensor(w_hh).view(4, 1))
        cell.cell.bias_ih.copy_(torch.tensor(b_ih))
        cell.cell.bias_hh.copy_(torch.tensor(b_hh))
        for name, v in (("peep_i", p_i), ("peep_f", p_f), ("peep_o", p_o)):
            getattr(cell, name).fill_(v)
    x, h, c = 1.5, -0.4, 0.6
    a = [w_ih[k] * x + b_ih[k] + w_hh[k] * h + b_hh[k] for k in range(4)]
    i = _sigmoid(a[0] + p_i * c)
    f = _sigmoid(a[1] + p_f * c)
    g = math.tanh(a[2])
    c_new = f * c + i * g
    o = _sigmoid(a[3] + p_o * c_new)
    h_new = o * math.tanh(c_new)
    with torch.no_grad():
        h_t, c_t = cell(torch.tensor([[x]]), torch.tensor([[h]]), torch.tensor([[c]]))
    assert c_t.item() == pytest.approx(c_new, abs=1e-6)
    assert h_t.item() == pytest.approx(h_new, abs=1e-6)
    # and the peepholes matter: without them the step differs
    with torch.no_grad():
        h_0, _ = cell.cell(torch.tensor([[x]]), (torch.tensor([[h]]), torch.tensor([[c]])))
    assert abs(h_0.item() - h_new) > 1e-3


def test_gru_with_peepholes_is_refused_clearly() -> None:
    """The GRU has no cell state for peepholes: the cell, the regressor and the config say so."""
    with pytest.raises(ValueError, match="'gru' cell has no peepholes"):
        GRUCell(3, 4, peephole=True)
    with pytest.raises(ValueError, match="'gru' cell has no peepholes"):
        RecurrentRegressor(3, 4, cell="gru", peephole=True)
    with pytest.raises(ValueError, match="peephole: the 'gru' cell has no peepholes"):
        RCNNConfig(case="I", cell="gru", peephole=True)


def test_the_paper_preset_has_peepholes_and_cpu_does_not() -> None:
    """paper: peepholes in the LSTM-CIFG and in a vanilla LSTM chosen instead, none in a GRU
    (so the cell comparison differs in the cell only); cpu and quick: off, as before."""
    for case in ("I", "II", "III"):
        for backbone in ("compact", "vgg16"):
            paper = resolve_plan("paper", case, "A", backbone)
            assert paper.model.peephole and paper.model.cell == "cifg"
            assert paper.with_cell("lstm").model.peephole
            assert not paper.with_cell("gru").model.peephole
            for preset in ("cpu", "quick"):
                plan = resolve_plan(preset, case, "A", backbone)
                assert plan.model.peephole is CPU_PEEPHOLE is False
                assert not plan.with_cell("lstm").model.peephole
    cpu = resolve_plan("cpu", "III", "A")
    assert cpu.with_peephole(True).with_cell("lstm").model.peephole
    with pytest.raises(ValueError, match="peephole"):
        cpu.with_cell("gru").with_peephole(True)


def test_departures_name_peepholes_off_for_cpu_and_none_for_paper() -> None:
    """No peephole departure for the paper preset (nor for a GRU, which has none); the cpu
    preset's "peepholes off" has its reason; --peephole on cpu removes it."""
    assert "model.peephole" not in PAPER_PRESET_DEPARTURES
    for backbone in ("compact", "vgg16"):
        paper = resolve_plan("paper", "III", "A", backbone)
        for plan in (paper, paper.with_cell("lstm"), paper.with_cell("gru")):
            assert "model.peephole" not in {d.field for d in departures(plan.to_dict())}
    cpu = resolve_plan("cpu", "III", "A")
    found = {d.field: d for d in departures(cpu.to_dict())}
    assert (found["model.peephole"].ours, found["model.peephole"].paper) == (False, True)
    assert found["model.peephole"].reason.startswith("peepholes off")
    assert "model.peephole" not in {d.field for d in departures(cpu.with_peephole(True).to_dict())}
    gru = {d.field for d in departures(cpu.with_cell("gru").to_dict())}
    assert "model.cell" in gru and "model.peephole" not in gru


def test_train_has_a_peephole_option_that_defaults_to_the_preset() -> None:
    """`estimator train --peephole / --no-peephole`; left out, None (the preset's)."""
    parser = build_parser("train")
    base = ["train", "--data", "d", "--out", "m"]
    assert parser.parse_args(base).peephole is None
    assert parser.parse_args([*base, "--peephole"]).peephole is True
    assert parser.parse_args([*base, "--no-peephole"]).peephole is False
    assert TrainOptions(data_dir=Path("d"), out=Path("m")).peephole is None
    with pytest.raises(ValueError, match="peephole"):
        TrainOptions(data_dir=Path("d"), out=Path("m"), peephole="yes")  # type: ignore[arg-type]


@pytest.mark.usefixtures("one_torch_thread")
def test_train_peephole_trains_them_into_the_model_and_refuses_them_for_a_gru(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`train --cell lstm --peephole` (quick, case I) writes a model whose config and plan
    say peephole and whose peepholes left zero; with `--cell gru` it is refused with exit 2
    before anything is written."""
    data = tmp_path / "episodes"
    write_synthetic_episodes(data)
    base = ["train", "--data", str(data), "--case", "I", "--preset", "quick", "--no-progress"]
    out = tmp_path / "lstm" / "m"
    assert main([*base, "--out", str(out), "--cell", "lstm", "--peephole"]) == 0
    header = read_model_header(out.with_suffix(".json"))
    assert header["config"]["peephole"] is True and header["config"]["cell"] == "lstm"
    assert header["meta"]["training"]["plan"]["model"]["peephole"] is True
    peep = load_model(out).model.state_dict()["recurrent.cells.0.peep_f"]
    assert peep.abs().max() > 0
    gru = tmp_path / "gru" / "m"
    assert main([*base, "--out", str(gru), "--cell", "gru", "--peephole"]) == 2
    assert "--peephole: the GRU cell has no peepholes" in capsys.readouterr().err
    assert not gru.parent.exists() or not any(gru.parent.iterdir())


@pytest.mark.parametrize("cell", ["cifg", "lstm"])
def test_a_model_with_peepholes_round_trips_through_its_files(tmp_path: Path, cell: str) -> None:
    """safetensors + JSON: the config says peephole, the peephole tensors are stored, and
    the reloaded model gives bit-identical outputs."""
    config = RCNNConfig(case="I", hidden=6, cell=cell, peephole=True)
    model = RCNN(config).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1 * torch.randn_like(p))  # peepholes away from their zero start
    files = save_model(tmp_path / "m", model)
    header = read_model_header(files.config)
    assert header["config"]["peephole"] is True and header["config"]["cell"] == cell
    peeps = sorted(k for k in header["tensors"] if ".peep_" in k)
    gates = ("i", "o") if cell == "cifg" else ("f", "i", "o")
    assert peeps == sorted(f"recurrent.cells.{n}.peep_{g}" for n in (0, 1) for g in gates)
    loaded, stored = load_model(files.tensors)
    assert RCNNConfig.from_dict(stored) == config
    tool = torch.randn(2, 7, config.tool_dim)
    with torch.no_grad():
        assert torch.equal(loaded(None, tool), model(None, tool))


@pytest.mark.parametrize("name", ["rcnn_compact_IIIA", "tool_lstm_IA"])
def test_the_shipped_models_still_load(name: str) -> None:
    """The shipped models (LSTM-CIFG without peepholes) load as before, every tensor used."""
    loaded, config = load_model(SHIPPED / name)
    assert config["cell"] == "cifg" and config["peephole"] is False
    assert not any("peep" in k for k in loaded.state_dict())

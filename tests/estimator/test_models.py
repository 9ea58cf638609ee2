"""Tests of the CNN backbones, the recurrent regressors and the RCNN."""

from __future__ import annotations

import dataclasses
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from estimator.exceptions import ModelFileError
from estimator.models import (
    PAPER_TABLE3,
    RCNN,
    CIFGCell,
    CompactCNN,
    RCNNConfig,
    RecurrentRegressor,
    VGG16Regressor,
    load_torchvision_weights,
)
from estimator.models.rcnn import tool_inputs

# torchvision.models.vgg16().state_dict().keys(), in order.
TORCHVISION_VGG16_KEYS = [
    f"features.{i}.{p}"
    for i in (0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28)
    for p in ("weight", "bias")
] + [f"classifier.{i}.{p}" for i in (0, 3, 6) for p in ("weight", "bias")]


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


@pytest.fixture(scope="module")
def vgg16() -> VGG16Regressor:
    torch.manual_seed(0)
    return VGG16Regressor().eval()


def _meta_vgg16() -> VGG16Regressor:
    with torch.device("meta"):
        return VGG16Regressor()


def _fake_torchvision_state(model: nn.Module) -> dict[str, torch.Tensor]:
    """A torchvision-shaped state dict: each tensor a distinct constant, stored as an expand."""
    state = {
        k: torch.full((1,), float(n)).expand(v.shape)
        for n, (k, v) in enumerate(model.state_dict().items())
    }
    state["classifier.6.weight"] = torch.zeros(1).expand(1000, 4096)
    state["classifier.6.bias"] = torch.zeros(1).expand(1000)
    return state


def test_vgg16_state_dict_keys_equal_torchvision() -> None:
    """VGG16Regressor's parameter names are torchvision vgg16's, in the same order."""
    assert list(_meta_vgg16().state_dict()) == TORCHVISION_VGG16_KEYS


def test_vgg16_shapes_match_figure_6() -> None:
    """13 3x3 convs up to 512 maps, FC6/FC7 of 4096 and a 6-output FC8."""
    sd = _meta_vgg16().state_dict()
    convs = [v for k, v in sd.items() if k.startswith("features") and k.endswith("weight")]
    assert len(convs) == 13 and all(w.shape[2:] == (3, 3) for w in convs)
    assert [w.shape[0] for w in convs][-1] == 512
    assert sd["classifier.0.weight"].shape == (4096, 512 * 7 * 7)
    assert sd["classifier.3.weight"].shape == (4096, 4096)
    assert sd["classifier.6.weight"].shape == (6, 4096)


def test_vgg16_forward_and_features_shapes(vgg16: VGG16Regressor) -> None:
    """At 32x32 the regressor gives (B, 6) and the FC7 feature (B, 4096) lies in [-1, 1]."""
    x = torch.randn(2, 3, 32, 32)
    with torch.no_grad():
        y, phi = vgg16(x), vgg16.features(x)
    assert y.shape == (2, 6)
    assert phi.shape == (2, 4096) and phi.abs().max() <= 1.0


def test_vgg16_features_are_tanh_of_fc7_and_forward_uses_relu(vgg16: VGG16Regressor) -> None:
    """features() is tanh(FC7 pre-activation); forward() is FC8(ReLU(FC7)) (eval mode)."""
    x = torch.randn(1, 3, 32, 32)
    c = vgg16.classifier
    with torch.no_grad():
        flat = torch.flatten(vgg16.avgpool(vgg16.conv_layers(x)), 1)
        fc7 = c[3](torch.relu(c[0](flat)))
        torch.testing.assert_close(vgg16.features(x), torch.tanh(fc7))
        torch.testing.assert_close(vgg16(x), c[6](torch.relu(fc7)))


def test_vgg16_dropout_is_half_on_fc_layers() -> None:
    """The two FC dropouts default to the paper's 50 %."""
    drops = [m.p for m in _meta_vgg16().classifier if isinstance(m, nn.Dropout)]
    assert drops == [0.5, 0.5]


def test_load_torchvision_weights_round_trip(tmp_path: Path) -> None:
    """A torchvision .pth loads every tensor but FC8, which keeps its own values."""
    model = _meta_vgg16().to_empty(device="cpu")
    head = model.classifier[6]
    assert isinstance(head, nn.Linear)
    nn.init.constant_(head.weight, 7.0)
    state = _fake_torchvision_state(model)
    path = tmp_path / "vgg16.pth"
    torch.save(state, path)
    report = load_torchvision_weights(model, path)
    assert report.loaded == sorted(TORCHVISION_VGG16_KEYS[:-2])
    assert report.skipped == ["classifier.6.bias", "classifier.6.weight"]
    own = model.state_dict()
    for k in report.loaded:
        assert torch.equal(own[k], state[k]), k
    assert torch.all(own["classifier.6.weight"] == 7.0)


def test_load_torchvision_weights_missing_file(tmp_path: Path) -> None:
    """A missing file raises ModelFileError naming it."""
    with pytest.raises(ModelFileError, match="nope.pth"):
        load_torchvision_weights(_meta_vgg16(), tmp_path / "nope.pth")


def test_load_torchvision_weights_corrupt_file(tmp_path: Path) -> None:
    """Bytes that are no torch file raise ModelFileError."""
    path = tmp_path / "bad.pth"
    path.write_bytes(b"not a state dict at all")
    with pytest.raises(ModelFileError, match="bad.pth"):
        load_torchvision_weights(_meta_vgg16(), path)


class _Payload:
    """An arbitrary class, which a weights-only load must refuse to unpickle."""


def test_load_torchvision_weights_refuses_arbitrary_pickles(tmp_path: Path) -> None:
    """A pickle holding a non-tensor object is refused (weights_only), not executed."""
    path = tmp_path / "evil.pth"
    with path.open("wb") as f:
        pickle.dump({"features.0.weight": _Payload()}, f, protocol=2)
    with pytest.raises(ModelFileError, match="evil.pth"):
        load_torchvision_weights(_meta_vgg16(), path)


def test_load_torchvision_weights_wrong_keys(tmp_path: Path) -> None:
    """A state dict of another network raises ModelFileError listing the missing keys."""
    path = tmp_path / "other.pth"
    torch.save({"conv1.weight": torch.zeros(3)}, path)
    with pytest.raises(
        ModelFileError, match=r"not a torchvision vgg16.*missing \[.classifier.0.bias"
    ):
        load_torchvision_weights(_meta_vgg16(), path)


def test_load_torchvision_weights_wrong_shape(tmp_path: Path) -> None:
    """A tensor of the wrong shape raises ModelFileError naming the tensor."""
    model = _meta_vgg16()
    state = _fake_torchvision_state(model)
    state["features.0.weight"] = torch.zeros(1).expand(64, 1, 3, 3)
    path = tmp_path / "gray.pth"
    torch.save(state, path)
    with pytest.raises(ModelFileError, match="features.0.weight"):
        load_torchvision_weights(model, path)


@pytest.mark.parametrize("size_px", [112, 64])
def test_compact_cnn_shapes(size_px: int) -> None:
    """CompactCNN maps (B, 3, H, W) to (B, 6) and to a (B, 256) feature in [-1, 1]."""
    model = CompactCNN().eval()
    x = torch.randn(2, 3, size_px, size_px)
    with torch.no_grad():
        assert model(x).shape == (2, 6)
        phi = model.features(x)
    assert phi.shape == (2, 256) and phi.abs().max() <= 1.0


def test_compact_cnn_features_are_tanh_and_forward_uses_relu() -> None:
    """features() is tanh of the FC layer; forward() applies the head to its ReLU."""
    model = CompactCNN(channels=(4, 8), feature_dim=16, batch_norm=False).eval()
    x = torch.randn(3, 3, 32, 32)
    with torch.no_grad():
        fc = model.fc7(torch.flatten(model.pool(model.convs(x)), 1))
        torch.testing.assert_close(model.features(x), torch.tanh(fc))
        torch.testing.assert_close(model(x), model.head(torch.relu(fc)))


def test_compact_cnn_inference_folds_batch_norm_and_follows_weight_changes() -> None:
    """In eval mode without autograd the convolutions run with each batch norm folded in:
    the same features as the plain stack (non-trivial running statistics) to float rounding,
    recomputed after the weights change in place (an optimizer step, load_state_dict), and
    untouched by training, which keeps the real batch norm layers."""
    torch.manual_seed(0)
    model = CompactCNN(channels=(8, 16, 32)).eval()
    for bn in (m for m in model.convs if isinstance(m, torch.nn.BatchNorm2d)):
        bn.running_mean.uniform_(-1.0, 1.0)
        bn.running_var.uniform_(0.5, 2.0)
        torch.nn.init.uniform_(bn.weight, 0.5, 1.5)
        torch.nn.init.uniform_(bn.bias, -0.5, 0.5)
    x = torch.randn(2, 3, 32, 32)
    plain = model.features(x).detach()  # autograd on: the plain stack
    with torch.no_grad():
        torch.testing.assert_close(model.features(x), plain, atol=1e-5, rtol=1e-5)
        other = CompactCNN(channels=(8, 16, 32)).eval()
        model.load_state_dict(other.state_dict())
        torch.testing.assert_close(
            model.features(x), other.features(x.clone()), atol=1e-5, rtol=1e-5
        )
        assert not torch.allclose(model.features(x), plain, atol=1e-3)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in model._inference_convs())
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in model.convs) == 3
    assert "_folded" not in "".join(model.state_dict())  # the copy is not saved


def test_compact_cnn_pool_size_keeps_where_things_are() -> None:
    """pool_size 4 feeds a 4x4 map to the feature layer: moving a blob changes the feature,
    which a global pool of a translation-equivariant net would not notice; it round-trips."""
    torch.manual_seed(0)
    model = CompactCNN(channels=(4, 8), feature_dim=16, batch_norm=False, pool_size=4).eval()
    assert model.fc7.in_features == 8 * 4 * 4
    a, b = torch.zeros(1, 3, 64, 64), torch.zeros(1, 3, 64, 64)
    a[..., 8:16, 8:16] = 1.0
    b[..., 40:48, 40:48] = 1.0  # same blob, elsewhere
    with torch.no_grad():
        assert not torch.allclose(model.features(a), model.features(b), atol=1e-4)
    again = CompactCNN.from_config(model.config_dict())
    assert again.pool_size == 4 and again.fc7.in_features == 128
    with pytest.raises(ValueError, match="pool_size"):
        CompactCNN(pool_size=0)


def test_tool_velocity_inputs_stream_like_the_sequence() -> None:
    """With tool_velocity_gain > 0, phi_tool gains gain * (P_t - P_{t-1}); forward over a
    sequence, `tool_inputs` on the arrays and step-by-step streaming give the same wrench."""
    torch.manual_seed(0)
    cfg = RCNNConfig(case="I", hidden=8, layers=1, tool_velocity_gain=20.0)
    assert cfg.recurrent_input_dim == 8 + 3
    model = RCNN(cfg).eval()
    tool = torch.randn(1, 12, 8)
    with torch.no_grad():
        batch = model(None, tool)[0]
        phi = tool_inputs(tool[0].numpy(), cfg)
        np.testing.assert_allclose(
            phi[1:, 8:], 20.0 * np.diff(tool[0, :, :3].numpy(), axis=0), rtol=1e-5
        )
        assert not phi[0, 8:].any()  # no step before the first
        arrays = model.recurrent(torch.from_numpy(phi)[None])[0]
    model.reset_state()
    streamed = torch.stack([model.step(None, tool[0, t]) for t in range(12)])
    torch.testing.assert_close(batch, arrays)
    torch.testing.assert_close(batch, streamed)
    model.reset_state()  # a reset forgets the last position: the first velocity is 0 again
    torch.testing.assert_close(
        model.step(None, tool[0, 5]),
        model.recurrent(torch.from_numpy(tool_inputs(tool[0, 5:6].numpy(), cfg))[None])[0, 0],
    )
    with pytest.raises(ValueError, match="tool_velocity_gain"):
        RCNNConfig(tool_velocity_gain=-1.0)


def test_tool_input_scale_multiplies_phi_tool_alike_in_batch_and_stream() -> None:
    """tool_input_scale multiplies all of phi_tool (X_tool and velocity inputs), not the
    video features; forward, `tool_inputs` on the arrays and streaming give the same wrench."""
    torch.manual_seed(0)
    cfg = RCNNConfig(case="III", hidden=8, layers=1, input_size_px=32, feature_dim=16,
                     tool_velocity_gain=20.0, tool_input_scale=4.0)  # fmt: skip
    model = RCNN(cfg).eval()
    frames, tool = torch.randn(1, 6, 3, 32, 32), torch.randn(1, 6, 8)
    with torch.no_grad():
        phi = model.encode(frames, tool)[0]
        plain = RCNN(dataclasses.replace(cfg, tool_input_scale=1.0))
        plain.load_state_dict(model.state_dict())
        phi1 = plain.eval().encode(frames, tool)[0]
        torch.testing.assert_close(phi[:, :16], phi1[:, :16])  # video untouched
        torch.testing.assert_close(phi[:, 16:], 4.0 * phi1[:, 16:])
        arrays = tool_inputs(tool[0].numpy(), cfg)
        np.testing.assert_allclose(arrays, phi[:, 16:].numpy(), rtol=1e-6, atol=1e-6)
        batch = model(frames, tool)[0]
    model.reset_state()
    streamed = torch.stack([model.step(frames[0, t], tool[0, t]) for t in range(6)])
    torch.testing.assert_close(batch, streamed, rtol=1e-4, atol=1e-5)
    for bad in (0.0, -1.0, True):
        with pytest.raises(ValueError, match="tool_input_scale"):
            RCNNConfig(tool_input_scale=bad)


def test_compact_cnn_five_stride_two_blocks() -> None:
    """The default net has five 3x3 stride-2 convs, 16 to 256 channels."""
    convs = [m for m in CompactCNN().modules() if isinstance(m, nn.Conv2d)]
    assert [c.out_channels for c in convs] == [16, 32, 64, 128, 256]
    assert all(c.stride == (2, 2) and c.kernel_size == (3, 3) for c in convs)


@pytest.mark.parametrize("peephole", [False, True])
def test_cifg_forget_gate_is_one_minus_input_gate(peephole: bool) -> None:
    """The CIFG gates obey f = 1 - i and c = f c_prev + i z, h = o tanh(c)."""
    cell = CIFGCell(5, 7, peephole=peephole)
    if peephole:
        assert cell.peep_i is not None and cell.peep_o is not None
        nn.init.normal_(cell.peep_i)
        nn.init.normal_(cell.peep_o)
    x, h, c = torch.randn(4, 5), torch.randn(4, 7), torch.randn(4, 7)
    h_new, c_new, g = cell.step_with_gates(x, h, c)
    assert torch.equal(g.f, 1.0 - g.i)
    assert g.i.min() > 0.0 and g.i.max() < 1.0
    torch.testing.assert_close(c_new, g.f * c + g.i * g.z)
    torch.testing.assert_close(h_new, g.o * torch.tanh(c_new))
    h2, c2 = cell(x, h, c)
    assert torch.equal(h2, h_new) and torch.equal(c2, c_new)


def test_cifg_has_three_gate_blocks() -> None:
    """CIFG has 3/4 of an LSTM's weights (no separate forget gate)."""
    d, hid = 5, 7
    n_cifg = sum(p.numel() for p in CIFGCell(d, hid).parameters())
    assert n_cifg == 3 * (d * hid + hid * hid + hid)
    n_lstm = sum(p.numel() for p in nn.LSTMCell(d, hid, bias=False).parameters())
    assert n_cifg - 3 * hid == n_lstm * 3 // 4


def test_cifg_zero_peepholes_equal_no_peepholes() -> None:
    """With zero peephole weights the peephole cell equals the plain cell."""
    plain, peep = CIFGCell(3, 4), CIFGCell(3, 4, peephole=True)
    peep.load_state_dict(plain.state_dict(), strict=False)
    x, h, c = torch.randn(2, 3), torch.randn(2, 4), torch.randn(2, 4)
    for a, b in zip(plain(x, h, c), peep(x, h, c), strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize("cell", ["cifg", "lstm", "gru"])
def test_recurrent_is_causal(cell: str) -> None:
    """Changing inputs after step t leaves every output up to t unchanged."""
    model = RecurrentRegressor(5, 8, layers=2, cell=cell, dropout=0.5).eval()
    x = torch.randn(2, 10, 5)
    x2 = x.clone()
    x2[:, 6:] = torch.randn(2, 4, 5)
    with torch.no_grad():
        y, y2 = model(x), model(x2)
    assert y.shape == (2, 10, 6)
    assert torch.equal(y[:, :6], y2[:, :6])
    assert not torch.allclose(y[:, 6:], y2[:, 6:])


@pytest.mark.parametrize("cell", ["cifg", "lstm", "gru"])
def test_recurrent_step_equals_forward(cell: str) -> None:
    """Streaming with step() from initial_state() reproduces forward() exactly."""
    model = RecurrentRegressor(3, 6, layers=2, cell=cell).eval()
    x = torch.randn(2, 5, 3)
    with torch.no_grad():
        y = model(x)
        state = model.initial_state(2)
        assert state.h.shape == (2, 2, 6)
        steps = []
        for t in range(5):
            y_t, state = model.step(x[:, t], state)
            steps.append(y_t)
    assert torch.equal(torch.stack(steps, 1), y)


def test_recurrent_rejects_unknown_cell_and_gru_peepholes() -> None:
    """Unknown cell names and peepholes on the GRU (which has none) raise ValueError; the
    LSTM-CIFG and the vanilla LSTM take them (tests/estimator/test_peephole.py)."""
    with pytest.raises(ValueError, match="unknown cell"):
        RecurrentRegressor(3, 4, cell="rnn")
    with pytest.raises(ValueError, match="peephole"):
        RecurrentRegressor(3, 4, cell="gru", peephole=True)
    assert RecurrentRegressor(3, 4, cell="lstm", peephole=True).peephole


def test_paper_table3_defaults() -> None:
    """Case defaults are table 3's: 2 layers, T = 64, 64/256/256 cells, 75/25/25 % dropout."""
    assert {k: (v.hidden, v.dropout) for k, v in PAPER_TABLE3.items()} == {
        "I": (64, 0.75),
        "II": (256, 0.25),
        "III": (256, 0.25),
    }
    assert all(v.layers == 2 and v.time_steps == 64 for v in PAPER_TABLE3.values())


@pytest.mark.parametrize(
    ("case", "input_dim"), [("I", 8), ("II", 32), ("III", 40)]
)  # fmt: skip
def test_rcnn_shapes_per_case(case: str, input_dim: int) -> None:
    """Each case feeds the right Phi width to the LSTM and yields (B, T, 6)."""
    config = RCNNConfig(case=case, input_size_px=32, feature_dim=32, hidden=16)
    model = RCNN(config).eval()
    assert model.recurrent.input_dim == input_dim
    assert (model.backbone is None) == (case == "I")
    frames, tool = torch.randn(2, 3, 3, 32, 32), torch.randn(2, 3, 8)
    with torch.no_grad():
        assert model.encode(frames, tool).shape == (2, 3, input_dim)
        assert model(frames, tool).shape == (2, 3, 6)


def test_rcnn_case_iii_concatenates_video_then_tool() -> None:
    """Phi for case III is [phi_video, phi_tool] in that order."""
    model = RCNN(RCNNConfig(case="III", input_size_px=32, feature_dim=16, hidden=8)).eval()
    frames, tool = torch.randn(1, 2, 3, 32, 32), torch.randn(1, 2, 8)
    cnn = model.backbone
    assert isinstance(cnn, CompactCNN)
    with torch.no_grad():
        phi = model.encode(frames, tool)
        assert torch.equal(phi[..., 16:], tool)
        torch.testing.assert_close(phi[..., :16], cnn.features(frames[0]).unsqueeze(0))


def test_rcnn_vgg16_case_iii_shapes() -> None:
    """The paper's VGG16 RCNN feeds a 4096 + 8 wide Phi and outputs (B, T, 6)."""
    model = RCNN(RCNNConfig.paper("III")).eval()
    assert model.recurrent.input_dim == 4096 + 8 and model.recurrent.hidden == 256
    with torch.no_grad():
        y = model(torch.randn(1, 2, 3, 32, 32), torch.randn(1, 2, 8))
    assert y.shape == (1, 2, 6)


def test_rcnn_step_streams_forward_and_reset_restarts() -> None:
    """step() over a sequence reproduces forward(); reset_state() starts a new episode."""
    model = RCNN(RCNNConfig(input_size_px=32, feature_dim=16, hidden=8)).eval()
    frames, tool = torch.randn(1, 4, 3, 32, 32), torch.randn(1, 4, 8)
    with torch.no_grad():
        y = model(frames, tool)[0]  # (4, 6)
    for _ in range(2):
        model.reset_state()
        steps = torch.stack([model.step(frames[0, t], tool[0, t]) for t in range(4)])
        assert steps.shape == (4, 6)
        torch.testing.assert_close(steps, y)


def test_rcnn_step_requires_the_case_inputs() -> None:
    """A missing frame (case II/III) or tool vector (case I/III) raises ValueError."""
    model = RCNN(RCNNConfig(input_size_px=32, feature_dim=16, hidden=8)).eval()
    with pytest.raises(ValueError, match="frames"):
        model.step(None, torch.zeros(8))
    with pytest.raises(ValueError, match="tool"):
        model.step(torch.zeros(3, 32, 32), None)
    with pytest.raises(ValueError, match="8"):
        model.step(torch.zeros(3, 32, 32), torch.zeros(4))
    tool_only = RCNN(RCNNConfig(case="I", hidden=8)).eval()
    assert tool_only.step(None, torch.zeros(8)).shape == (6,)


def test_rcnn_config_paper_and_round_trip() -> None:
    """paper() gives tables 2-3's settings; to_dict/from_dict round-trips."""
    config = RCNNConfig.paper("I")
    assert (config.backbone, config.input_size_px, config.feature_dim) == ("vgg16", 224, 4096)
    assert (config.hidden, config.layers, config.dropout, config.cnn_dropout) == (64, 2, 0.75, 0.5)
    assert config.cell == "cifg" and config.peephole  # the paper's LSTM has peepholes
    custom = dataclasses.replace(config, normalization={"wrench_scale": [2.0] * 6})
    assert RCNNConfig.from_dict(custom.to_dict()) == custom


@pytest.mark.parametrize(
    ("changes", "key"),
    [
        ({"backbone": "resnet"}, "backbone"),
        ({"case": "IV"}, "case"),
        ({"cell": "rnn"}, "cell"),
        ({"hidden": 0}, "hidden"),
        ({"dropout": 1.0}, "dropout"),
        ({"backbone": "vgg16", "feature_dim": 256}, "feature_dim"),
        ({"normalization": {"tool_scale": [1.0]}}, "normalization.tool_scale"),
        ({"normalization": {"gain": [1.0]}}, "normalization.gain"),
        ({"normalization": [1.0]}, "normalization"),
        ({"normalization": {"tool_scale": ["a"] * 8}}, "normalization"),
        ({"peephole": "yes"}, "peephole"),
        ({"cell": "gru", "peephole": True}, "peephole"),
        ({"colour": "red"}, "colour"),
    ],
)
def test_rcnn_config_rejects_invalid_values(changes: dict[str, object], key: str) -> None:
    """Invalid or unknown config values raise ValueError naming the key."""
    with pytest.raises(ValueError, match=f"^{key}"):
        RCNNConfig.from_dict({**RCNNConfig().to_dict(), **changes})


def test_tool_readout_starts_as_the_paper_head_and_adds_state_set_gains_on_the_tool() -> None:
    """With `readout_inputs` m the head adds G(h) z over the last m input columns: zero at
    initialization (the paper's model exactly); after it, y = W h + b + G(h) z at every step,
    which grows with z without bound, where the paper's head stays within |W| |h| + |b|."""
    torch.manual_seed(0)
    paper = RecurrentRegressor(5, 8, layers=2, readout_inputs=0).eval()
    gated = RecurrentRegressor(5, 8, layers=2, readout_inputs=2).eval()
    gated.load_state_dict(paper.state_dict(), strict=False)
    x = torch.randn(3, 7, 5)
    with torch.no_grad():
        assert torch.equal(paper(x), gated(x))  # G = 0 at initialization
        assert gated.readout_gain is not None
        gated.readout_gain.weight.normal_()
        gated.readout_gain.bias.normal_()
        state = None
        for t in range(7):
            y, state = gated.step(x[:, t], state)
            h = state.h[-1]  # the last layer's output (eval: no dropout)
            gain = gated.readout_gain(h).view(3, 6, 2)
            expected = gated.head(h) + (gain @ x[:, t, 3:, None])[..., 0]
            torch.testing.assert_close(y, expected)
        bound = paper.head.weight.abs().sum(1) + paper.head.bias.abs()
        huge = 1e4 * torch.randn(2, 5, 5)
        assert (paper(huge).abs() <= bound + 1e-5).all()
        assert (gated(huge).abs() > 10 * bound).any()
    with pytest.raises(ValueError, match="readout_inputs"):
        RecurrentRegressor(3, 4, readout_inputs=4)


def test_rcnn_tool_readout_streams_like_the_sequence_and_round_trips() -> None:
    """An RCNN with tool_readout reads phi_tool (the trailing columns of Phi, velocity
    inputs included) in its head; forward and streaming agree, the config rebuilds it, and
    a case without tool data refuses it."""
    torch.manual_seed(1)
    cfg = RCNNConfig(case="III", hidden=8, layers=1, input_size_px=32, feature_dim=16,
                     tool_velocity_gain=20.0, tool_input_scale=4.0, tool_readout=True)  # fmt: skip
    model = RCNN(cfg).eval()
    assert model.recurrent.readout_inputs == 8 + 3
    assert model.recurrent.readout_gain is not None
    with torch.no_grad():
        model.recurrent.readout_gain.weight.normal_()
    frames, tool = torch.randn(1, 6, 3, 32, 32), torch.randn(1, 6, 8)
    with torch.no_grad():
        batch = model(frames, tool)[0]
    model.reset_state()
    streamed = torch.stack([model.step(frames[0, t], tool[0, t]) for t in range(6)])
    torch.testing.assert_close(batch, streamed)
    again = RCNN.from_config(model.config_dict())
    assert again.config.tool_readout and again.recurrent.readout_inputs == 11
    assert "readout_gain.weight" in dict(again.recurrent.named_parameters())
    paper = RCNN(RCNNConfig(case="III", input_size_px=32, feature_dim=16))
    assert paper.recurrent.readout_inputs == 0 and paper.recurrent.readout_gain is None
    with pytest.raises(ValueError, match="tool_readout: case II"):
        RCNNConfig(case="II", tool_readout=True)
    with pytest.raises(ValueError, match="tool_readout: must be true or false"):
        RCNNConfig.from_dict({"tool_readout": "yes"})


def test_rcnn_config_bounds_are_declared_on_its_fields() -> None:
    """RCNNConfig's value checks are the one config system's (`robots.config.field` bounds,
    checked by `check_fields`), with the field named first, in code as from JSON."""
    bounds = {f.name: dict(f.metadata) for f in dataclasses.fields(RCNNConfig)}
    assert bounds["dropout"] == {"min": 0.0, "lt": 1.0} and bounds["hidden"] == {"min": 1}
    with pytest.raises(ValueError, match=r"^dropout: must be < 1.0, got 1.0"):
        RCNNConfig(dropout=1.0)
    with pytest.raises(ValueError, match=r"^cell: must be one of 'cifg', "):
        RCNNConfig.from_dict({"cell": "rnn"})
    with pytest.raises(ValueError, match=r"^hidden: must be an integer"):
        RCNNConfig(hidden=2.5)  # type: ignore[arg-type]

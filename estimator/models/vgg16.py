"""`VGG16Regressor`: the paper's VGG16 (figure 6) with FC8 replaced by a 6-D wrench head.

The layer layout and parameter names follow torchvision's ``vgg16`` exactly
(``features.0.weight`` ... ``features.28.bias``, ``classifier.0`` = FC6, ``classifier.3`` = FC7,
``classifier.6`` = FC8), so ImageNet weights saved from torchvision load without renaming.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import torch
from torch import Tensor, nn

from estimator.exceptions import ModelFileError

#: Output channels of the 13 convolutions; "M" is a 2x2 max pool (configuration "D").
VGG16_LAYOUT: tuple[int | str, ...] = (
    64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M",
)  # fmt: skip
FC_DIM = 4096  # FC6 and FC7 width
WRENCH_DIM = 6  # [Fx Fy Fz Tx Ty Tz]
_HEAD_PREFIX = "classifier.6."  # FC8: 1000 ImageNet classes there, 6 wrench components here


def _conv_layers(in_channels: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    channels = in_channels
    for item in VGG16_LAYOUT:
        if item == "M":
            layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
        else:
            assert isinstance(item, int)
            layers += [nn.Conv2d(channels, item, kernel_size=3, padding=1), nn.ReLU(inplace=True)]
            channels = item
    return nn.Sequential(*layers)


class VGG16Regressor(nn.Module):
    """VGG16 regressing a wrench from a space-time frame.

    Args:
        dropout: Dropout probability after FC6 and FC7 (the paper: 0.5).
        in_channels: Input channels (3: the space-time frame's three grayscale frames).

    Inputs are (B, in_channels, H, W) with H, W >= 32; the adaptive pool makes any such size
    work (the paper uses 224x224).
    """

    feature_dim: int = FC_DIM

    def __init__(self, dropout: float = 0.5, in_channels: int = 3) -> None:
        super().__init__()
        self.dropout = dropout
        self.in_channels = in_channels
        # The trunk is registered as "features" for torchvision's parameter names, while the
        # class method `features(x)` (the backbone contract) shadows the attribute; reach the
        # trunk through `conv_layers`.
        self._modules["features"] = _conv_layers(in_channels)
        self.avgpool = nn.AdaptiveAvgPool2d((7, 7))
        self.classifier = nn.Sequential(
            nn.Linear(512 * 7 * 7, FC_DIM),  # FC6
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(FC_DIM, FC_DIM),  # FC7
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(FC_DIM, WRENCH_DIM),  # FC8 -> 6 (linear output "O9")
        )

    @property
    def conv_layers(self) -> nn.Sequential:
        """The 13 convolutions and 5 pools (torchvision's ``features`` submodule)."""
        trunk = self._modules["features"]
        assert isinstance(trunk, nn.Sequential)
        return trunk

    def _fc7_preactivation(self, x: Tensor) -> Tensor:
        x = self.conv_layers(x)  # (B, 512, H/32, W/32)
        x = torch.flatten(self.avgpool(x), 1)  # (B, 25088)
        x = self.classifier[2](self.classifier[1](self.classifier[0](x)))  # FC6 (B, 4096)
        return self.classifier[3](x)  # FC7 before its non-linearity, (B, 4096)

    def forward(self, x: Tensor) -> Tensor:
        """Wrench on the normalized scale, (B, 6), from frames (B, C, H, W)."""
        h = self.classifier[5](self.classifier[4](self._fc7_preactivation(x)))
        return self.classifier[6](h)

    def features(self, x: Tensor) -> Tensor:
        """FC7 feature phi_video in [-1, 1], (B, 4096): tanh replaces ReLU at extraction."""
        return torch.tanh(self._fc7_preactivation(x))

    def config_dict(self) -> dict[str, Any]:
        """Keyword arguments that rebuild this model (stored next to checkpoints)."""
        return {"dropout": self.dropout, "in_channels": self.in_channels}

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> VGG16Regressor:
        """Build from `config_dict()` output."""
        return cls(**config)


class LoadReport(NamedTuple):
    """Which keys of a torchvision state dict went into the model.

    Attributes:
        loaded: Keys copied into the model.
        skipped: Keys deliberately left out (FC8, whose shape differs).
    """

    loaded: list[str]
    skipped: list[str]


def load_torchvision_weights(model: VGG16Regressor, path: str | Path) -> LoadReport:
    """Copy ImageNet weights from a torchvision ``vgg16`` state dict file into `model`.

    The file is read with ``torch.load(weights_only=True)``, so it may hold tensors only,
    never arbitrary pickled objects. FC8 (``classifier.6``) is skipped: it has 1000 outputs.

    Args:
        model: The regressor to fill; its FC8 head keeps its own initialization.
        path: A ``.pth`` file holding torchvision's ``vgg16().state_dict()``.

    Returns:
        The loaded and skipped keys.

    Raises:
        ModelFileError: If the file is missing, unreadable, not a state dict, or its keys or
            shapes differ from VGG16's.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"{path}: VGG16 weights file not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt or unsafe files
        raise ModelFileError(f"{path}: cannot read as a tensor-only state dict ({exc})") from exc
    if not isinstance(state, Mapping) or not all(isinstance(v, Tensor) for v in state.values()):
        raise ModelFileError(
            f"{path}: expected a state dict of tensors, got {type(state).__name__}"
        )

    own = model.state_dict()
    expected = {k for k in own if not k.startswith(_HEAD_PREFIX)}
    given = {str(k) for k in state if not str(k).startswith(_HEAD_PREFIX)}
    missing, unexpected = sorted(expected - given), sorted(given - expected)
    if missing or unexpected:
        raise ModelFileError(
            f"{path}: not a torchvision vgg16 state dict (missing {missing[:4]}"
            f"{'...' if len(missing) > 4 else ''}, unexpected {unexpected[:4]}"
            f"{'...' if len(unexpected) > 4 else ''})"
        )
    wrong = [k for k in sorted(expected) if tuple(state[k].shape) != tuple(own[k].shape)]
    if wrong:
        k = wrong[0]
        raise ModelFileError(
            f"{path}: shape of {k} is {tuple(state[k].shape)}, VGG16 needs {tuple(own[k].shape)}"
            f" ({len(wrong)} tensor(s) differ; in_channels={model.in_channels}?)"
        )
    loaded = sorted(expected)
    model.load_state_dict({k: state[k] for k in loaded}, strict=False)
    return LoadReport(loaded=loaded, skipped=sorted(str(k) for k in state if k not in expected))

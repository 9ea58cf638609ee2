"""`CompactCNN`: the default backbone, a 5-block stride-2 conv net fast enough for CPU real time.

Same contract as `VGG16Regressor`: `forward(x)` regresses the wrench (CNN stage of the
training) and `features(x)` returns the tanh-squashed "FC7-equivalent" feature for the LSTM.
Plain 3x3 convolutions: depthwise-separable ones were 4-5x slower per FLOP on these CPUs.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

WRENCH_DIM = 6  # [Fx Fy Fz Tx Ty Tz]
DEFAULT_CHANNELS = (16, 32, 64, 128, 256)


class CompactCNN(nn.Module):
    """Five stride-2 conv blocks, global average pool, one FC feature layer and a 6-D head.

    Args:
        channels: Output channels of each conv block (each halves the resolution).
        feature_dim: Width of the FC feature layer (the FC7 equivalent).
        dropout: Dropout probability before and after the feature layer.
        batch_norm: Batch normalization after each convolution.
        in_channels: Input channels (3: the space-time frame's three grayscale frames).
        pool_size: Side of the adaptive average pool after the convolutions: 1 is a global
            pool (where things are is lost); 4 keeps a 4x4 map, so the feature layer sees
            where the tool and the tissue deformation are in the window.

    Inputs are (B, in_channels, H, W), designed for 112x112 (3.5x3.5 after the five blocks);
    any size works thanks to the global pool.
    """

    def __init__(
        self,
        channels: Sequence[int] = DEFAULT_CHANNELS,
        feature_dim: int = 256,
        dropout: float = 0.5,
        batch_norm: bool = True,
        in_channels: int = 3,
        pool_size: int = 1,
    ) -> None:
        super().__init__()
        if not channels:
            raise ValueError("CompactCNN needs at least one conv block")
        self.channels = tuple(int(c) for c in channels)
        self.feature_dim = feature_dim
        self.dropout = dropout
        self.batch_norm = batch_norm
        self.in_channels = in_channels
        if pool_size < 1:
            raise ValueError(f"pool_size must be >= 1, got {pool_size}")
        self.pool_size = pool_size
        blocks: list[nn.Module] = []
        c_in = in_channels
        for c_out in self.channels:
            blocks.append(nn.Conv2d(c_in, c_out, 3, stride=2, padding=1, bias=not batch_norm))
            if batch_norm:
                blocks.append(nn.BatchNorm2d(c_out))
            blocks.append(nn.ReLU(inplace=True))
            c_in = c_out
        self.convs = nn.Sequential(*blocks)
        self.pool = nn.AdaptiveAvgPool2d(pool_size)
        self.drop_in = nn.Dropout(dropout)
        self.fc7 = nn.Linear(c_in * pool_size * pool_size, feature_dim)
        self.drop_out = nn.Dropout(dropout)
        self.head = nn.Linear(feature_dim, WRENCH_DIM)
        # inference copy of `convs` (see `_inference_convs`) and the weight versions it is of
        self._folded: tuple[tuple[int, ...], nn.Sequential] | None = None

    def _fold_key(self) -> tuple[int, ...]:
        """Version and storage of every weight and statistic of `convs` (cheap: `parameters()`
        walks the module tree and cost more than the folded convolutions saved)."""
        key: list[int] = []
        for m in self.convs:
            if isinstance(m, nn.Conv2d | nn.BatchNorm2d):
                for t in (m.weight, m.bias, getattr(m, "running_mean", None)):
                    if t is not None:
                        key += (t._version, t.data_ptr())
                if isinstance(m, nn.BatchNorm2d) and m.running_var is not None:
                    key += (m.running_var._version, m.running_var.data_ptr())
        return tuple(key)

    def _inference_convs(self) -> nn.Sequential:
        """`convs` for inference: each batch norm folded into its convolution (eval-mode
        arithmetic, equal to float rounding), weights in channels-last order: 0.69 instead of
        0.79 ms per frame at batch 1 on one core here, the check of the weights included.
        Rebuilt whenever a weight or running statistic of `convs` changed (in place or
        moved)."""
        key = self._fold_key()
        if self._folded is None or self._folded[0] != key:
            mods, i = list(self.convs), 0
            out: list[nn.Module] = []
            while i < len(mods):
                m = mods[i]
                if isinstance(m, nn.Conv2d) and i + 1 < len(mods):
                    bn = mods[i + 1]
                    if isinstance(bn, nn.BatchNorm2d):
                        out.append(fuse_conv_bn_eval(m, bn))
                        i += 2
                        continue
                out.append(m)
                i += 1
            folded = nn.Sequential(*out).eval()
            for conv in folded:
                if isinstance(conv, nn.Conv2d):
                    conv.weight.data = conv.weight.data.contiguous(
                        memory_format=torch.channels_last
                    )
            self._folded = (key, folded)
        return self._folded[1]

    def _fc7_preactivation(self, x: Tensor) -> Tensor:
        if self.training or torch.is_grad_enabled() or self.convs.training:
            x = self.convs(x)  # (B, channels[-1], H/32, W/32)
        else:  # inference (eval mode, no autograd): the folded, channels-last copy
            x = self._inference_convs()(x.contiguous(memory_format=torch.channels_last))
        x = torch.flatten(self.pool(x), 1)  # (B, channels[-1] * pool_size^2)
        return self.fc7(self.drop_in(x))  # (B, feature_dim)

    def forward(self, x: Tensor) -> Tensor:
        """Wrench on the normalized scale, (B, 6), from frames (B, C, H, W)."""
        return self.head(self.drop_out(torch.relu(self._fc7_preactivation(x))))

    def features(self, x: Tensor) -> Tensor:
        """Feature phi_video in [-1, 1], (B, feature_dim): tanh replaces ReLU at extraction."""
        return torch.tanh(self._fc7_preactivation(x))

    def config_dict(self) -> dict[str, Any]:
        """Keyword arguments that rebuild this model (stored next to checkpoints)."""
        return {
            "channels": list(self.channels),
            "feature_dim": self.feature_dim,
            "dropout": self.dropout,
            "batch_norm": self.batch_norm,
            "in_channels": self.in_channels,
            "pool_size": self.pool_size,
        }

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> CompactCNN:
        """Build from `config_dict()` output."""
        return cls(**config)

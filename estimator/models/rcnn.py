"""`RCNN`: a CNN backbone feeding an LSTM-CIFG, the paper's force estimation model (figure 5).

Per time step the input vector Phi_t depends on the case (section 5.1):
I tool only (Phi = phi_tool), II video only (Phi = phi_video), III both
(Phi = [phi_video, phi_tool]). The recurrent net maps the sequence of Phi to wrenches on the
normalized scale; mapping to and from physical units (N, N m) is the estimator's job, with the
scales stored in `RCNNConfig.normalization`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, cast

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor, nn

from estimator.models.compact import CompactCNN
from estimator.models.recurrent import CELLS, PAPER_TABLE3, RecurrentRegressor, RecurrentState
from estimator.models.vgg16 import FC_DIM, VGG16Regressor
from estimator.observation import TOOL_DIM
from robots.config import check_fields
from robots.config import field as config_field

#: Input cases of the paper and whether each uses (video, tool).
CASES: dict[str, tuple[bool, bool]] = {"I": (False, True), "II": (True, False), "III": (True, True)}

#: Keys allowed in `RCNNConfig.normalization` and the length each must have ("tool" = tool_dim).
NORMALIZATION_KEYS: dict[str, str] = {
    "tool_offset": "tool",
    "tool_scale": "tool",
    "wrench_offset": "wrench",
    "wrench_scale": "wrench",
}


class Backbone(Protocol):
    """What the RCNN needs of a CNN: its feature width and a tanh-squashed feature map."""

    feature_dim: int

    def features(self, x: Tensor) -> Tensor:
        """Features in [-1, 1], (B, feature_dim), from frames (B, C, H, W)."""
        ...


@dataclass(frozen=True)
class RCNNConfig:
    """Everything that rebuilds an `RCNN`; stored next to its weights.

    Attributes:
        backbone: CNN name in `BACKBONES`: "vgg16" (the paper) or "compact" (CPU real time).
        case: Input case: "I" tool only, "II" video only, "III" video + tool.
        input_size_px: Side of the square space-time frame fed to the CNN [px]
            (paper: 224; compact: 112).
        in_channels: Channels of that frame (3 grayscale frames of the space-time transform).
        feature_dim: Width of phi_video; must be 4096 (FC7) for "vgg16".
        cnn_dropout: Dropout on the CNN's FC layers (paper: 0.5).
        cnn_pool_size: Compact CNN only: side of the pooled map its feature layer reads
            (1: global average pool; 4: a 4x4 map that keeps where things are).
        hidden: Recurrent cells per layer (paper: 64 for I, 256 for II and III).
        layers: Recurrent layers (paper: 2).
        cell: Recurrent cell in `CELLS`: "cifg" (paper), "lstm" or "gru".
        dropout: Dropout at each recurrent layer's output (paper: 0.75 for I, 0.25 else).
        peephole: Diagonal peephole connections in the "cifg" and "lstm" cells (the paper's
            LSTM had them); the "gru" cell has none, so it is refused there.
        tool_dim: Width of phi_tool (8: [P, Lambda, theta, s]; the paper used 4).
        time_steps: Training sequence length T (paper: 64); the model itself runs any length.
        tool_velocity_gain: 0 (the paper): phi_tool is the normalized X_tool. > 0: three more
            inputs, gain * (P_t - P_{t-1}) of the normalized tip position (causal; 0 at the
            first step), so the recurrent net need not learn to differentiate a position that
            moves ~0.01 normalized units per step (see `tool_inputs`).
        tool_input_scale: 1 (the paper): phi_tool as above. Otherwise phi_tool (X_tool and
            the velocity inputs) is multiplied by it before it joins phi_video: 11 tool
            inputs of about unit size beside 256 video features get a small share of the
            first layer's input, and the video-first fit learned the pulling forces' lateral
            components (which the tool path determines, in world axes, whatever the view)
            poorly; see docs/results/training_log.md.
        tool_readout: False (the paper): the wrench is a linear function of the last
            recurrent layer's output. True (case I and III): plus phi_tool times a matrix
            that output sets (`RecurrentRegressor`'s `readout_inputs`), so the estimate can
            grow with the tool's travel beyond the forces of training; see
            docs/results/training_log.md.
        normalization: Placeholder for the scales the estimator applies outside the model,
            normalized = (physical - offset) * scale, per key in `NORMALIZATION_KEYS`
            (tool_* of length tool_dim, wrench_* of length 6). Empty: identity.
    """

    backbone: str = "compact"  # a key of BACKBONES (checked in __post_init__)
    case: str = config_field("III", choices=tuple(CASES))
    input_size_px: int = config_field(112, min=32)  # [px] five 2x downsamplings
    in_channels: int = config_field(3, min=1)
    feature_dim: int = config_field(256, min=1)
    cnn_dropout: float = config_field(0.5, min=0.0, lt=1.0)
    cnn_pool_size: int = config_field(1, min=1)
    hidden: int = config_field(256, min=1)
    layers: int = config_field(2, min=1)
    cell: str = config_field("cifg", choices=tuple(CELLS))
    dropout: float = config_field(0.25, min=0.0, lt=1.0)
    peephole: bool = config_field(
        False,
        help="diagonal peephole connections in the LSTM-CIFG or vanilla LSTM cell (the paper's; "
        "the GRU has none)",
    )
    tool_dim: int = config_field(TOOL_DIM, min=1)
    time_steps: int = config_field(
        64,
        min=2,
        help="stage 2: window length T of the training sequences; the trained model runs "
        "over whole episodes whatever T",
    )
    tool_velocity_gain: float = config_field(0.0, min=0.0, lt=1e6)
    tool_input_scale: float = config_field(1.0, gt=0.0, lt=1e6)
    tool_readout: bool = config_field(
        False,
        help="case I/III: add a head term linear in the tool inputs, its gains set by the "
        "LSTM state, so estimates can exceed the forces of training (not the paper's; see "
        "docs/training.md)",
    )
    normalization: dict[str, list[float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_fields(self)  # types and the bounds declared on the fields
        if self.backbone not in BACKBONES:
            raise ValueError(
                f"backbone: unknown {self.backbone!r}; choose from {sorted(BACKBONES)}"
            )
        if self.backbone == "vgg16" and self.feature_dim != FC_DIM:
            raise ValueError(
                f"feature_dim: vgg16 extracts FC7, so it must be {FC_DIM}, got {self.feature_dim}"
            )
        if self.peephole and self.cell == "gru":
            raise ValueError("peephole: the 'gru' cell has no peepholes; use cell 'cifg' or 'lstm'")
        if self.tool_readout and not self.uses_tool:
            raise ValueError(f"tool_readout: case {self.case} has no tool data to read out")
        lengths = {"tool": self.tool_dim, "wrench": 6}
        for key, values in self.normalization.items():
            if key not in NORMALIZATION_KEYS:
                raise ValueError(
                    f"normalization.{key}: unknown key; allowed {sorted(NORMALIZATION_KEYS)}"
                )
            n = lengths[NORMALIZATION_KEYS[key]]
            if len(values) != n:
                raise ValueError(f"normalization.{key}: needs {n} values, got {len(values)}")

    @property
    def uses_video(self) -> bool:
        """Whether the case feeds phi_video (and so needs the CNN)."""
        return CASES[self.case][0]

    @property
    def uses_tool(self) -> bool:
        """Whether the case feeds phi_tool."""
        return CASES[self.case][1]

    @property
    def recurrent_input_dim(self) -> int:
        """Width of Phi_t for this case."""
        return self.feature_dim * self.uses_video + self.tool_input_dim * self.uses_tool

    @property
    def tool_input_dim(self) -> int:
        """Width of phi_tool: tool_dim, plus 3 velocity inputs when tool_velocity_gain > 0."""
        return self.tool_dim + (VELOCITY_DIM if self.tool_velocity_gain > 0 else 0)

    @classmethod
    def paper(cls, case: str = "III", backbone: str = "vgg16") -> RCNNConfig:
        """The paper's settings for `case` (tables 2 and 3, the LSTM-CIFG with peepholes);
        "compact" keeps its own CNN size."""
        if case not in PAPER_TABLE3:
            raise ValueError(f"case: unknown {case!r}; choose from {sorted(PAPER_TABLE3)}")
        rec = PAPER_TABLE3[case]
        vgg = backbone == "vgg16"
        return cls(
            backbone=backbone,
            case=case,
            input_size_px=224 if vgg else cls.input_size_px,
            feature_dim=FC_DIM if vgg else cls.feature_dim,
            hidden=rec.hidden,
            layers=rec.layers,
            dropout=rec.dropout,
            time_steps=rec.time_steps,
            peephole=True,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict that `from_dict` turns back into this config."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RCNNConfig:
        """Build from `to_dict()` output; missing keys take defaults, unknown keys are refused.

        Raises:
            ValueError: On an unknown key or an invalid value, naming the key.
        """
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{unknown[0]}: unknown RCNNConfig key (known: {sorted(known)})")
        values = dict(data)
        if "normalization" in values:
            scales = values["normalization"]
            if not isinstance(scales, Mapping):
                raise ValueError("normalization: must be an object of name -> list of numbers")
            try:
                values["normalization"] = {
                    str(k): [float(v) for v in vs] for k, vs in scales.items()
                }
            except (TypeError, ValueError) as exc:
                raise ValueError(f"normalization: values must be lists of numbers ({exc})") from exc
        return cls(**values)


def _build_vgg16(config: RCNNConfig) -> nn.Module:
    return VGG16Regressor(dropout=config.cnn_dropout, in_channels=config.in_channels)


def _build_compact(config: RCNNConfig) -> nn.Module:
    return CompactCNN(
        feature_dim=config.feature_dim,
        dropout=config.cnn_dropout,
        in_channels=config.in_channels,
        pool_size=config.cnn_pool_size,
    )


#: CNN backbones by name; each builds an nn.Module that satisfies `Backbone`.
BACKBONES: dict[str, Callable[[RCNNConfig], nn.Module]] = {
    "vgg16": _build_vgg16,
    "compact": _build_compact,
}


VELOCITY_DIM = 3  # the tip position's three coordinates


def with_velocity(tool: Tensor, gain: float, previous: Tensor | None = None) -> Tensor:
    """(B, T, tool_dim) -> (B, T, tool_dim + 3): the causal first difference of the tip
    position (the first three columns) times `gain` appended; `previous` (B, 1, tool_dim) is
    the step before `tool[:, 0]` (None: the first step's difference is 0)."""
    first = tool[:, :1] if previous is None else previous
    prev = torch.cat([first, tool[:, :-1]], dim=1)
    return torch.cat([tool, gain * (tool[..., :VELOCITY_DIM] - prev[..., :VELOCITY_DIM])], dim=-1)


def phi_tool(tool: Tensor, config: RCNNConfig, previous: Tensor | None = None) -> Tensor:
    """phi_tool (B, T, tool_input_dim) of normalized tool data (B, T, tool_dim), the one place
    it is formed: with `config.tool_velocity_gain` > 0 `with_velocity` of it (`previous` as
    there), all times `config.tool_input_scale`."""
    if config.tool_velocity_gain > 0:
        tool = with_velocity(tool, config.tool_velocity_gain, previous)
    return tool if config.tool_input_scale == 1.0 else tool * config.tool_input_scale


def tool_inputs(tool: npt.NDArray[np.floating[Any]], config: RCNNConfig) -> npt.NDArray[np.float32]:
    """`phi_tool` of a whole normalized tool sequence (N, tool_dim), as `RCNN.encode` forms it
    (the arrays the training and offline paths feed the recurrent net)."""
    x = np.asarray(tool, np.float32)
    if x.ndim != 2:
        raise ValueError(f"tool must be (N, tool_dim), got {x.shape}")
    return phi_tool(torch.from_numpy(x)[None], config)[0].numpy()


class RCNN(nn.Module):
    """CNN features and tool data, per the config's case, into a recurrent wrench regressor.

    Batch use goes through `forward`; streaming use (one observation at a time, causal) goes
    through `reset_state` and `step`. Call `eval()` before streaming so dropout is off.

    Args:
        config: The architecture; see `RCNNConfig`.
    """

    def __init__(self, config: RCNNConfig) -> None:
        super().__init__()
        self.config = config
        # Case I never looks at video, so it carries no CNN at all.
        self.backbone: nn.Module | None = (
            BACKBONES[config.backbone](config) if config.uses_video else None
        )
        self.recurrent = RecurrentRegressor(
            input_dim=config.recurrent_input_dim,
            hidden=config.hidden,
            layers=config.layers,
            cell=config.cell,
            dropout=config.dropout,
            peephole=config.peephole,
            readout_inputs=config.tool_input_dim if config.tool_readout else 0,
        )
        self._state: RecurrentState | None = None
        self._prev_tool: Tensor | None = None  # last streamed tool vector (velocity inputs)

    def _video_features(self, frames: Tensor) -> Tensor:
        assert self.backbone is not None
        return cast(Backbone, self.backbone).features(frames)

    def encode(
        self, frames: Tensor | None, tool: Tensor | None, previous_tool: Tensor | None = None
    ) -> Tensor:
        """Phi, (B, T, recurrent_input_dim), from frames (B, T, C, H, W) and tool (B, T, tool_dim).

        Inputs the case does not use may be None (and are ignored otherwise). `previous_tool`
        (B, 1, tool_dim) is the tool vector before `tool[:, 0]` for the velocity inputs
        (`RCNNConfig.tool_velocity_gain`); None: the first step's velocity is 0.
        """
        parts = []
        if self.config.uses_video:
            if frames is None:
                raise ValueError(f"case {self.config.case} needs frames")
            b, t = frames.shape[:2]
            phi_video = self._video_features(frames.flatten(0, 1))  # (B*T, feature_dim)
            parts.append(phi_video.view(b, t, -1))  # (B, T, feature_dim)
        if self.config.uses_tool:
            if tool is None:
                raise ValueError(f"case {self.config.case} needs tool data")
            if tool.shape[-1] != self.config.tool_dim:
                raise ValueError(
                    f"tool data has {tool.shape[-1]} values, config says {self.config.tool_dim}"
                )
            parts.append(phi_tool(tool, self.config, previous_tool))  # (B, T, tool_input_dim)
        return torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0]  # (B, T, D)

    def forward(self, frames: Tensor | None, tool: Tensor | None = None) -> Tensor:
        """Wrench at every step, (B, T, 6), normalized scale; see `encode` for the inputs."""
        return self.recurrent(self.encode(frames, tool))

    def reset_state(self) -> None:
        """Forget the streaming state (call at the start of each episode)."""
        self._state = None
        self._prev_tool = None

    def step(self, frame: Tensor | None, tool: Tensor | None = None) -> Tensor:
        """Advance the streaming state by one observation and return its wrench, (6,).

        Args:
            frame: Space-time frame (C, H, W), or None for case I.
            tool: Normalized tool vector (tool_dim,), or None for case II.
        """
        with torch.inference_mode():
            frames = None if frame is None else frame.reshape(1, 1, *frame.shape[-3:])
            tools = None if tool is None else tool.reshape(1, 1, -1)
            phi = self.encode(frames, tools, previous_tool=self._prev_tool)[:, 0]  # (1, D)
            self._prev_tool = tools
            y, self._state = self.recurrent.step(phi, self._state)  # (1, 6)
        return y[0]

    def config_dict(self) -> dict[str, Any]:
        """The config as a JSON-able dict (stored next to checkpoints)."""
        return self.config.to_dict()

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> RCNN:
        """Build from `config_dict()` output."""
        return cls(RCNNConfig.from_dict(config))

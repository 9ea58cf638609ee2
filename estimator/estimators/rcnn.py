"""`rcnn`, `tool-lstm`, `video-lstm`: the paper's RCNN (cases III, I, II) run causally.

Per observation: the normalized tool vector (case I, III) and the causal space-time frame of the
model's camera through `RealtimePreprocessor` (case II, III: running mean of past frames,
frames t - 2k, t - k, t) go into `RCNN.step`, whose recurrent state carries over between
calls; the normalized output is mapped back to N and N m. `reset()` clears the recurrent state,
the running mean and the space-time buffer.

The model file is a checkpoint written by `estimator train` (safetensors + JSON): its
`RCNNConfig.normalization` holds the signal scales and its meta the preprocessing config and
camera index, so the estimator needs nothing from the training run.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar, NamedTuple

import numpy as np
import numpy.typing as npt
import torch

from estimator.base import DEFAULT_MAX_FRAME_PX, Estimator, InputNeeds
from estimator.checkpoint import load_model, read_model_header
from estimator.exceptions import ModelFileError
from estimator.model_info import CASE_ESTIMATORS, parse_frame_size
from estimator.models.rcnn import RCNN
from estimator.normalization import Normalizer
from estimator.observation import TOOL_DIM, FloatArray, Observation
from estimator.preprocessing import PreprocessConfig, RealtimePreprocessor
from estimator.registry import register


class SignalScaling(NamedTuple):
    """Affine maps normalized = (physical - offset) * scale for the tool vector and the wrench.

    The same numbers as a fitted `Normalizer`, in the layout of `RCNNConfig.normalization`.

    Attributes:
        tool_offset: (8,) [m, m, m, 1, 1, 1, rad, 1].
        tool_scale: (8,) normalized units per physical unit.
        wrench_offset: (6,) [N, N, N, N m, N m, N m].
        wrench_scale: (6,) normalized units per N or N m (the paper's +/-5 scale).
    """

    tool_offset: FloatArray
    tool_scale: FloatArray
    wrench_offset: FloatArray
    wrench_scale: FloatArray

    @classmethod
    def from_normalizer(cls, normalizer: Normalizer) -> SignalScaling:
        """The maps of `normalizer` (theta / pi, Lambda and s unchanged)."""
        tool_offset = np.zeros(TOOL_DIM)
        tool_offset[:3] = normalizer.tool_mean_m
        tool_scale = np.ones(TOOL_DIM)
        tool_scale[:3] = 1.0 / np.asarray(normalizer.tool_half_range_m)
        tool_scale[6] = 1.0 / np.pi
        return cls(
            tool_offset=tool_offset,
            tool_scale=tool_scale,
            wrench_offset=np.asarray(normalizer.wrench_offset, np.float64),
            wrench_scale=np.asarray(normalizer.wrench_scale, np.float64),
        )

    @classmethod
    def from_mapping(cls, data: Mapping[str, Sequence[float]]) -> SignalScaling:
        """From `to_mapping` output (an `RCNNConfig.normalization`); missing keys: identity."""
        return cls(
            tool_offset=np.asarray(data.get("tool_offset", np.zeros(TOOL_DIM)), np.float64),
            tool_scale=np.asarray(data.get("tool_scale", np.ones(TOOL_DIM)), np.float64),
            wrench_offset=np.asarray(data.get("wrench_offset", np.zeros(6)), np.float64),
            wrench_scale=np.asarray(data.get("wrench_scale", np.ones(6)), np.float64),
        )

    @classmethod
    def from_stored(cls, data: object) -> SignalScaling:
        """From a model file's normalization: every key there, of its length, finite, and
        scales other than 0 (a model without them would run, silently wrong).

        Raises:
            ValueError: Naming the key and what is wrong with it.
        """
        if not isinstance(data, Mapping):
            raise ValueError("normalization: missing or not an object (estimator train writes it)")
        lengths = {"tool_offset": TOOL_DIM, "tool_scale": TOOL_DIM}
        lengths |= {"wrench_offset": 6, "wrench_scale": 6}
        for key, n in lengths.items():
            if key not in data:
                raise ValueError(f"normalization.{key}: missing (estimator train writes it)")
            try:
                v = np.asarray(data[key], np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"normalization.{key}: not a list of numbers") from None
            if v.shape != (n,):
                raise ValueError(f"normalization.{key}: needs {n} values, got shape {v.shape}")
            if not np.all(np.isfinite(v)):
                raise ValueError(f"normalization.{key}: contains NaN or inf")
            if key.endswith("_scale") and np.any(v == 0.0):
                raise ValueError(f"normalization.{key}: a scale of 0 cannot be inverted")
        return cls.from_mapping(data)

    def to_mapping(self) -> dict[str, list[float]]:
        """JSON-able dict in the layout of `RCNNConfig.normalization`."""
        return {k: [float(x) for x in v] for k, v in self._asdict().items()}

    def normalize_tool(self, x_tool: npt.ArrayLike) -> FloatArray:
        """(..., 8) physical tool vectors -> normalized."""
        return (np.asarray(x_tool, np.float64) - self.tool_offset) * self.tool_scale

    def normalize_wrench(self, wrench: npt.ArrayLike) -> FloatArray:
        """(..., 6) wrenches [N, N m] -> the paper's +/-5 scale."""
        return (np.asarray(wrench, np.float64) - self.wrench_offset) * self.wrench_scale

    def denormalize_wrench(self, wrench_norm: npt.ArrayLike) -> FloatArray:
        """(..., 6) normalized wrenches -> [N, N m]."""
        return np.asarray(wrench_norm, np.float64) / self.wrench_scale + self.wrench_offset


class LoadedRCNN(NamedTuple):
    """An RCNN checkpoint with what running it needs.

    Attributes:
        model: The RCNN, eval mode, on the CPU.
        scaling: Its signal scales.
        preprocess: Its preprocessing settings.
        camera: Index of the camera it was trained on.
        meta: The checkpoint's meta (training run, data, label).
    """

    model: RCNN
    scaling: SignalScaling
    preprocess: PreprocessConfig
    camera: int
    meta: dict[str, Any]


def load_rcnn(path: str | os.PathLike[str]) -> LoadedRCNN:
    """Load an RCNN checkpoint written by `estimator train`.

    Raises:
        ModelFileError: The files are missing or invalid, hold another model type, or lack
            the preprocessing config; the message names the file.
    """
    header = read_model_header(Path(path))
    loaded = load_model(Path(path))
    if not isinstance(loaded.model, RCNN):
        raise ModelFileError(
            f"{path}: holds a {header.get('model_type')!r} model, not an RCNN "
            "(train one with `estimator train`)"
        )
    meta = header.get("meta") or {}
    try:
        preprocess = PreprocessConfig.from_dict(dict(meta["preprocessing"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelFileError(f"{path}: meta.preprocessing is missing or invalid ({exc})") from exc
    camera = meta.get("camera", 0)
    if isinstance(camera, bool) or not isinstance(camera, int) or camera < 0:
        raise ModelFileError(f"{path}: meta.camera must be a camera index >= 0, got {camera!r}")
    model = loaded.model
    if model.config.uses_video and preprocess.out_size != model.config.input_size_px:
        raise ModelFileError(
            f"{path}: preprocessing out_size {preprocess.out_size} differs from the model's "
            f"input_size_px {model.config.input_size_px}"
        )
    try:
        scaling = SignalScaling.from_stored(model.config.normalization)
    except ValueError as exc:
        raise ModelFileError(f"{path}: config.{exc}") from None
    return LoadedRCNN(model, scaling, preprocess, camera, dict(meta))


@register("rcnn")
class RCNNEstimator(Estimator):
    """The paper's RCNN, case III (video + tool), causal and stateful; option model=PATH.

    Args:
        model: Checkpoint written by `estimator train` (either file or their stem).
        device: Torch device to run on ("cpu", "cuda", ...).

    Raises:
        ModelFileError: No model given, or the file is missing, invalid or of another case.
    """

    #: Cases of the paper this name runs.
    cases: ClassVar[tuple[str, ...]] = ("III",)
    takes_model = True

    def __init__(
        self, model: str | os.PathLike[str] | None = None, device: str = "cpu", **_: Any
    ) -> None:
        label = type(self).name or "rcnn"
        if model is None or str(model) == "":
            raise ModelFileError(f"{label}: needs model=PATH (a checkpoint of `estimator train`)")
        loaded = load_rcnn(model)
        case = loaded.model.config.case
        if case not in self.cases:
            raise ModelFileError(
                f"{model}: a case {case} model; {label!r} runs case {'/'.join(self.cases)} "
                f"(use estimator {CASE_ESTIMATORS[case]!r})"
            )
        self.model_path = str(model)
        self.device = torch.device(device)
        self.model = loaded.model.to(self.device).eval()
        self.scaling = loaded.scaling
        self.camera = loaded.camera
        self.meta = loaded.meta
        cfg = self.model.config
        self._preprocessor = RealtimePreprocessor(loaded.preprocess) if cfg.uses_video else None
        self.last_normalized: FloatArray = np.zeros(6)  # last output on the +/-5 scale
        self.reset()

    def input_needs(self) -> InputNeeds:
        """Its camera's frames (any size: the region of interest is a fraction of the frame;
        `frame_hw` is the size it was trained on, if its meta says) and the tool vector."""
        cfg = self.model.config
        if not cfg.uses_video:
            return InputNeeds(cameras=(), max_frame_px=0, tool=cfg.uses_tool)
        wh = parse_frame_size(self.meta.get("frame_size"))  # [width, height]
        hw = (wh[1], wh[0]) if wh is not None else None
        return InputNeeds(
            cameras=(self.camera,),
            frame_hw=hw,
            max_frame_px=DEFAULT_MAX_FRAME_PX,
            tool=cfg.uses_tool,
        )

    def reset(self) -> None:
        self.model.reset_state()
        if self._preprocessor is not None:
            self._preprocessor.reset()

    def update(self, observation: Observation) -> FloatArray:
        cfg = self.model.config
        frame = tool = None
        if self._preprocessor is not None:
            if not 0 <= self.camera < len(observation.frames):
                raise ValueError(
                    f"the model reads camera {self.camera}; the observation has "
                    f"{len(observation.frames)} frame(s)"
                )
            st = self._preprocessor.process(observation.frames[self.camera])  # (3, S, S)
            frame = torch.from_numpy(st).to(self.device)
        if cfg.uses_tool:
            x = np.asarray(observation.x_tool, np.float64)
            if x.shape != (cfg.tool_dim,):
                raise ValueError(f"x_tool must be ({cfg.tool_dim},), got {x.shape}")
            tool = torch.from_numpy(self.scaling.normalize_tool(x).astype(np.float32))
            tool = tool.to(self.device)
        y = self.model.step(frame, tool)  # (6,) normalized
        self.last_normalized = y.detach().cpu().numpy().astype(np.float64)
        return self.scaling.denormalize_wrench(self.last_normalized)

    def describe(self) -> dict[str, Any]:
        cfg = self.model.config
        training = self.meta.get("training") or {}
        return {
            "name": self.name,
            "model": self.model_path,
            "case": cfg.case,
            "backbone": cfg.backbone if cfg.uses_video else None,
            "label": training.get("label", ""),
        }


@register("tool-lstm")
class ToolLSTMEstimator(RCNNEstimator):
    """The paper's case I: LSTM-CIFG on tool data only; option model=PATH."""

    cases = ("I",)


@register("video-lstm")
class VideoLSTMEstimator(RCNNEstimator):
    """The paper's case II: RCNN on video only (no tool data); option model=PATH."""

    cases = ("II",)

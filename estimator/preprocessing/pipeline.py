"""The paper's video preprocessing chain: mean removal -> ROI -> space-time frame -> resize.

Frames are converted to grayscale first. Every step before the space-time frame is linear
per pixel or spatial, and the space-time frame keeps only grayscale, so removing the mean of
gray frames equals removing the mean of the RGB channels (as the paper does) and converting
afterwards, at a third of the cost (up to OpenCV's rounding of gray levels to integers).

All three channels of one space-time frame are cut with the window of the newest frame and
have the same mean frame removed, so their differences show scene motion only, not window
motion. Offline the mean is that of the whole sequence; in real time it is the mean of the
frames before the newest one (mean_removal.RunningMeanRemover).

`RealtimePreprocessor.process` is causal and cheap (OpenCV on whole arrays, no per-pixel
Python); `preprocess_offline` is the paper's offline mode for a whole sequence.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np
import numpy.typing as npt

from estimator.preprocessing.mean_removal import DEFAULT_PIXEL_SCALE, RunningMeanRemover
from estimator.preprocessing.resize import aspect_crop, fit_resize
from estimator.preprocessing.roi import Roi, RoiConfig, RoiTracker, roi_size
from estimator.preprocessing.spacetime import (
    PAPER_K,
    SpaceTimeBuffer,
    spacetime_indices_offline,
)
from robots.config import check_fields, field

Float32Array = npt.NDArray[np.float32]
ImageArray = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class PreprocessConfig:
    """Settings of the video preprocessing (stored with every model that was trained on it)."""

    # Spacing between the channels of a space-time frame [frames] (paper: 15 at 50 fps).
    k: int = field(PAPER_K, min=1)
    # Side of the square CNN input [px] (VGG16: 224; compact backbones: e.g. 112).
    out_size: int = field(224, min=8)
    # Mean-removed pixels are pixel_scale * (frame - mean); 1/255 gives [-1, 1].
    pixel_scale: float = field(DEFAULT_PIXEL_SCALE, gt=0.0)
    # Real-time mean: 0 averages all past frames (paper); n > 0 forgets with weight 1/n.
    mean_horizon_frames: int = field(0, min=0)
    # Region-of-interest window size (fraction_hw; (1, 1) = whole frame) and tracker tuning.
    roi: RoiConfig = field(default_factory=RoiConfig)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError on values the preprocessing cannot use."""
        check_fields(self)  # types and the bounds declared on the fields (and the roi's)

    @property
    def output_shape(self) -> tuple[int, int, int]:
        """Shape of one preprocessed frame, (3, out_size, out_size)."""
        return (3, self.out_size, self.out_size)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (tuples become lists); `from_dict` inverts it."""
        return _plain(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PreprocessConfig:
        """Rebuild from `to_dict` output; unknown keys raise ValueError."""
        data = dict(data)
        roi = _build(RoiConfig, data.pop("roi", {}), "roi")
        return _build(cls, {**data, "roi": roi}, "")


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def _build(cls: Any, data: dict[str, Any], prefix: str) -> Any:
    known = {f.name: f for f in dataclasses.fields(cls)}
    for key in data:
        if key not in known:
            where = f"{prefix}.{key}" if prefix else key
            raise ValueError(f"unknown preprocessing key {where!r} (known: {sorted(known)})")
    kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    return cls(**kwargs)


def _check_rgb(frame: npt.NDArray[np.generic]) -> None:
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"expected a uint8 (H, W, 3) RGB frame, got {frame.dtype} {frame.shape}")


def _input_box(roi: Roi, out_size: int) -> Roi:
    """The part of `roi` the CNN sees: its centred crop to a square (resize.aspect_crop)."""
    y0, x0, h, w = aspect_crop(roi.height, roi.width, (out_size, out_size))
    return Roi(roi.y0 + y0, roi.x0 + x0, h, w)


def _channel(
    gray: npt.NDArray[Any], mean: Float32Array, box: Roi, scale: float, out: Float32Array
) -> None:
    """out <- resize(scale * (gray - mean) on box); box already has the output's aspect."""
    diff = np.subtract(box.crop(gray), box.crop(mean), dtype=np.float32)
    diff *= np.float32(scale)
    fit_resize(diff, (out.shape[0], out.shape[1]), out=out)


class RealtimePreprocessor:
    """Causal preprocessing of one camera, frame by frame.

    Per frame: grayscale, running mean removal (past frames only), window tracking, causal
    space-time frame (t - 2k, t - k, t) cut with the newest window, square crop and resize.

    Args:
        config: Preprocessing settings.
    """

    def __init__(self, config: PreprocessConfig | None = None) -> None:
        self.config = config or PreprocessConfig()
        c = self.config
        self._remover = RunningMeanRemover(c.pixel_scale, c.mean_horizon_frames)
        self._tracker = RoiTracker(c.roi, c.pixel_scale)
        self._buffer = SpaceTimeBuffer(c.k)
        self._whole_frame = tuple(c.roi.fraction_hw) == (1.0, 1.0)
        self._roi: Roi | None = None

    def reset(self) -> None:
        """Forget everything (start of an episode)."""
        self._remover.reset()
        self._tracker.reset()
        self._buffer.reset()
        self._roi = None

    @property
    def roi(self) -> Roi | None:
        """Window used for the last frame [px of the input frame], None before the first."""
        return self._roi

    def process(self, rgb: ImageArray) -> Float32Array:
        """Preprocess the newest frame.

        Args:
            rgb: RGB frame, uint8 (H, W, 3), the same size for a whole episode.

        Returns:
            The space-time frame, float32 (3, S, S), channels (t - 2k, t - k, t).
        """
        rgb = np.asarray(rgb)
        _check_rgb(rgb)
        c = self.config
        gray = np.asarray(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), np.uint8)  # (H, W)
        if self._whole_frame:
            hw = (gray.shape[0], gray.shape[1])
            self._roi = Roi(0, 0, *roi_size(hw, (1.0, 1.0)))
            self._remover.remove(gray)  # seeds the mean on the first frame
        else:
            self._roi = self._tracker.update(gray, self._remover.remove(gray))
        mean = self._remover.mean  # of the frames before this one
        assert mean is not None
        self._buffer.push(gray)
        box = _input_box(self._roi, c.out_size)
        out = np.empty(c.output_shape, np.float32)
        for i, frame in enumerate(self._buffer.triplet()):
            _channel(frame, mean, box, c.pixel_scale, out[i])
        self._remover.update(gray)
        return out


class FrameSequence(Protocol):
    """RGB frames read one at a time, with a length: an array (N, H, W, 3), a list of
    frames, or an episode file's frames (`estimator.data.episode_file.FrameReader`)."""

    def __len__(self) -> int: ...

    def __getitem__(self, index: int, /) -> Any: ...


def preprocess_offline(
    frames: FrameSequence,
    config: PreprocessConfig | None = None,
    out: Float32Array | None = None,
) -> Float32Array:
    """The paper's offline preprocessing of a whole sequence of one camera.

    Mean of all frames, windows tracked over the whole sequence (zero lag), space-time frames
    (t - k, t, t + k) clamped at both ends. Memory: the gray frames (N, H, W) uint8 plus the
    output.

    Args:
        frames: RGB frames, uint8 (N, H, W, 3): an array, or anything indexable per frame
            with a length (an h5py dataset is read once, frame by frame).
        config: Preprocessing settings.
        out: Optional destination, float32 (N, 3, S, S).

    Returns:
        float32 (N, 3, S, S).
    """
    c = config or PreprocessConfig()
    n = len(frames)
    if n == 0:
        raise ValueError("preprocess_offline needs at least one frame")
    first = np.asarray(frames[0])
    _check_rgb(first)
    h, w = first.shape[:2]
    grays = np.empty((n, h, w), np.uint8)
    total = np.zeros((h, w), np.float64)
    for i in range(n):
        f = first if i == 0 else np.asarray(frames[i])
        if f.shape != first.shape or f.dtype != np.uint8:
            raise ValueError(f"frame {i} is {f.dtype} {f.shape}, frame 0 is uint8 {first.shape}")
        cv2.cvtColor(f, cv2.COLOR_RGB2GRAY, dst=grays[i])
        total += grays[i]
    mean = (total / n).astype(np.float32)
    if tuple(c.roi.fraction_hw) == (1.0, 1.0):
        rois = [Roi(0, 0, h, w)] * n
    else:
        tracker = RoiTracker(c.roi, c.pixel_scale)
        scale = np.float32(c.pixel_scale)
        targets = [
            tracker.measure(g, np.subtract(g, mean, dtype=np.float32) * scale) for g in grays
        ]
        rois = tracker.smooth_offline(targets, (h, w))
    if out is None:
        out = np.empty((n, *c.output_shape), np.float32)
    elif out.shape != (n, *c.output_shape) or out.dtype != np.float32:
        raise ValueError(f"out must be float32 {(n, *c.output_shape)}, got {out.dtype} {out.shape}")
    for t in range(n):
        box = _input_box(rois[t], c.out_size)
        for i, j in enumerate(spacetime_indices_offline(t, n, c.k)):
            _channel(grays[j], mean, box, c.pixel_scale, out[t, i])
    return out

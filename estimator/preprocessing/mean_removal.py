"""Mean frame removal (paper §3, step 1): subtract the sequence's mean frame, keep negatives.

The paper subtracts a per-sequence mean frame from every raw frame and "scales the pixel values
properly, to conserve negative values" without giving the factor. We return float32
``pixel_scale * (frame - mean)``; the default ``pixel_scale = 1/255`` maps raw levels 0..255 to a
difference in [-1, 1] (0 = background, sign kept), the range a CNN input expects.

Two modes, as in the paper's robustness experiment (§4.3):

- offline: the mean of *all* frames of the sequence (`mean_frame`, `remove_mean`);
- real-time: the running mean of *past* frames only (`RunningMeanRemover`). At the first frame
  there is no past, so the mean is seeded with that frame and the first output is zero.
"""

from __future__ import annotations

from collections.abc import Iterable

import cv2
import numpy as np
import numpy.typing as npt

Float32Array = npt.NDArray[np.float32]

#: Default scaling of mean-removed pixels: raw levels 0..255 -> differences in [-1, 1].
DEFAULT_PIXEL_SCALE = 1.0 / 255.0


def mean_frame(frames: Iterable[npt.NDArray[np.generic]]) -> Float32Array:
    """Mean of all frames with equal weight (the offline mean frame).

    Args:
        frames: Frames of one sequence, each (H, W) or (H, W, C), any numeric dtype.

    Returns:
        The mean frame, float32, same shape as one frame.

    Raises:
        ValueError: No frames, or frames of different shapes.
    """
    total: npt.NDArray[np.float64] | None = None
    n = 0
    for frame in frames:
        f = np.asarray(frame)
        if total is None:
            total = np.zeros(f.shape, np.float64)
        elif f.shape != total.shape:
            raise ValueError(f"frame {n} has shape {f.shape}, expected {total.shape}")
        total += f  # float64 accumulator: no drift over long sequences
        n += 1
    if total is None:
        raise ValueError("mean_frame needs at least one frame")
    return (total / n).astype(np.float32)


def remove_mean(
    frames: npt.NDArray[np.generic],
    mean: npt.NDArray[np.floating] | None = None,
    pixel_scale: float = DEFAULT_PIXEL_SCALE,
) -> Float32Array:
    """Offline mean frame removal of a whole sequence.

    Args:
        frames: (N, H, W) or (N, H, W, C) frames.
        mean: Mean frame to subtract, (H, W[, C]); by default the mean of `frames`.
        pixel_scale: Factor applied to the difference.

    Returns:
        float32 array of the shape of `frames`: ``pixel_scale * (frames - mean)``.
    """
    frames = np.asarray(frames)
    m = mean_frame(frames) if mean is None else np.asarray(mean, np.float32)
    if m.shape != frames.shape[1:]:
        raise ValueError(f"mean frame has shape {m.shape}, frames are {frames.shape[1:]}")
    out = np.subtract(frames, m, dtype=np.float32)
    out *= np.float32(pixel_scale)
    return out


class RunningMeanRemover:
    """Real-time mean frame removal: subtracts the mean of the frames seen *before* this one.

    `apply(frame)` returns ``pixel_scale * (frame - mean(previous frames))`` and then adds the
    frame to the mean. `remove` and `update` do the two halves separately, for callers that
    need the mean of the past frames after computing the output.

    Args:
        pixel_scale: Factor applied to the difference.
        horizon_frames: 0 for the cumulative mean of all past frames (the paper); n > 0 turns
            the mean into an exponential average with weight 1/n once n frames were seen, so
            a long stream's background can still change.
    """

    def __init__(self, pixel_scale: float = DEFAULT_PIXEL_SCALE, horizon_frames: int = 0) -> None:
        if horizon_frames < 0:
            raise ValueError(f"horizon_frames must be >= 0, got {horizon_frames}")
        self.pixel_scale = float(pixel_scale)
        self.horizon_frames = int(horizon_frames)
        self._mean: Float32Array | None = None
        self._count = 0

    def reset(self) -> None:
        """Forget the mean (start of an episode)."""
        self._mean = None
        self._count = 0

    @property
    def count(self) -> int:
        """Number of frames averaged into the mean so far."""
        return self._count

    @property
    def mean(self) -> Float32Array | None:
        """The current mean frame (0..255 levels, float32), None before the first frame."""
        return self._mean

    def remove(self, frame: npt.NDArray[np.generic]) -> Float32Array:
        """Mean-removed `frame` with the mean of past frames; does not update the mean."""
        frame = np.asarray(frame)
        if self._mean is None:
            self._mean = np.asarray(frame, np.float32).copy()  # no past: seed, output zero
        elif frame.shape != self._mean.shape:
            raise ValueError(f"frame has shape {frame.shape}, expected {self._mean.shape}")
        out = np.subtract(frame, self._mean, dtype=np.float32)
        out *= np.float32(self.pixel_scale)
        return out

    def update(self, frame: npt.NDArray[np.generic]) -> None:
        """Add `frame` to the mean."""
        frame = np.asarray(frame)
        if self._mean is None:
            self._mean = np.asarray(frame, np.float32).copy()
        elif frame.shape != self._mean.shape:
            raise ValueError(f"frame has shape {frame.shape}, expected {self._mean.shape}")
        self._count += 1
        n = self._count if self.horizon_frames == 0 else min(self._count, self.horizon_frames)
        # mean <- (1 - 1/n) mean + (1/n) frame: the cumulative mean, in one OpenCV pass
        src = np.ascontiguousarray(frame)
        if src.dtype not in (np.uint8, np.uint16, np.float32):
            src = src.astype(np.float32)  # the dtypes accumulateWeighted takes into float32
        cv2.accumulateWeighted(src, self._mean, 1.0 / n)

    def apply(self, frame: npt.NDArray[np.generic]) -> Float32Array:
        """`remove(frame)` then `update(frame)`."""
        out = self.remove(frame)
        self.update(frame)
        return out

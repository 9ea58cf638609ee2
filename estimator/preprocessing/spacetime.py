"""Space-time frames (paper §3, step 3; Owens et al. 2015): three grayscale frames, k apart.

A space-time frame stacks three grayscale frames as the three channels of one image, so a
2D CNN sees motion and tissue deformation without optical flow. The paper takes frames 15
samples apart at 50 fps (k = 15, 0.3 s), because the tool moves slowly.

- Offline (the paper's training data): channels (t - k, t, t + k), `spacetime_offline`.
- Real-time (causal): channels (t - 2k, t - k, t), `SpaceTimeBuffer`. This is the offline frame
  of time t - k: the visual input lags by k frames, the price of not seeing the future.

Channel 0 is always the oldest frame. Edges: an index before the first frame is clamped to
frame 0 (and, offline, one after the last frame to frame N - 1), so the first frames of an
episode repeat frame 0 in their older channels instead of reading anything that does not exist.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

#: The paper's spacing between the channels of a space-time frame [frames at 50 fps].
PAPER_K = 15


def spacetime_indices_offline(t: int, n: int, k: int) -> tuple[int, int, int]:
    """Frame indices (t - k, t, t + k) of the offline space-time frame at t, clamped to [0, n)."""
    return (max(0, t - k), t, min(n - 1, t + k))


def spacetime_indices_causal(t: int, k: int) -> tuple[int, int, int]:
    """Frame indices (t - 2k, t - k, t) of the causal space-time frame at t, clamped at 0."""
    return (max(0, t - 2 * k), max(0, t - k), t)


def spacetime_offline(frames: npt.NDArray[np.generic], k: int = PAPER_K) -> npt.NDArray[np.generic]:
    """Offline space-time frames of a whole sequence.

    Args:
        frames: Grayscale frames, (N, H, W).
        k: Spacing between channels [frames].

    Returns:
        (N, 3, H, W) of the same dtype: for each t the frames (t - k, t, t + k), clamped.
    """
    frames = np.asarray(frames)
    if frames.ndim != 3:
        raise ValueError(f"frames must be (N, H, W), got {frames.shape}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    n = frames.shape[0]
    t = np.arange(n)
    idx = np.stack([np.maximum(t - k, 0), t, np.minimum(t + k, n - 1)], axis=1)  # (N, 3)
    return frames[idx]


class SpaceTimeBuffer:
    """Ring buffer of the last 2k + 1 frames for causal space-time frames.

    `push(frame)` stores a copy of frame t; `triplet()` then gives the frames
    (t - 2k, t - k, t), clamped to the first frame pushed since `reset()`. Nothing later than
    the last push can be returned: the buffer only holds what it was given.

    Args:
        k: Spacing between channels [frames].
    """

    def __init__(self, k: int = PAPER_K) -> None:
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        self.k = int(k)
        self._capacity = 2 * self.k + 1
        self._ring: npt.NDArray[np.generic] | None = None  # (2k + 1, H, W)
        self._count = 0

    def reset(self) -> None:
        """Forget all frames (start of an episode)."""
        self._count = 0

    @property
    def count(self) -> int:
        """Frames pushed since the last reset."""
        return self._count

    def push(self, frame: npt.NDArray[np.generic]) -> None:
        """Store (a copy of) the newest frame, (H, W)."""
        frame = np.asarray(frame)
        if frame.ndim != 2:
            raise ValueError(f"frame must be (H, W), got {frame.shape}")
        ring = self._ring
        if ring is None or ring.shape[1:] != frame.shape or ring.dtype != frame.dtype:
            if ring is not None and self._count > 0:
                raise ValueError(
                    f"frame {frame.dtype} {frame.shape} differs from the buffer's "
                    f"{ring.dtype} {ring.shape[1:]}; reset() between episodes"
                )
            ring = self._ring = np.empty((self._capacity, *frame.shape), frame.dtype)
        ring[self._count % self._capacity] = frame
        self._count += 1

    def frame(self, lag: int) -> npt.NDArray[np.generic]:
        """The frame pushed `lag` pushes ago (0: newest), clamped to the first; a view."""
        if self._ring is None or self._count == 0:
            raise ValueError("no frame pushed since reset()")
        if not 0 <= lag < self._capacity:
            raise ValueError(f"lag must lie in [0, {self._capacity}), got {lag}")
        t = max(self._count - 1 - lag, 0)
        return self._ring[t % self._capacity]

    def triplet(
        self,
    ) -> tuple[npt.NDArray[np.generic], npt.NDArray[np.generic], npt.NDArray[np.generic]]:
        """Frames (t - 2k, t - k, t), oldest first; views into the ring."""
        return (self.frame(2 * self.k), self.frame(self.k), self.frame(0))

    def stack(self) -> npt.NDArray[np.generic]:
        """The causal space-time frame, (3, H, W), a copy."""
        return np.stack(self.triplet())

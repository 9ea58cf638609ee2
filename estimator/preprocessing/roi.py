"""Region-of-interest tracking (paper §3, step 2): a fixed-size window around the tool tip.

The paper extracts a 200x300 window (h x w) from 480x640 frames around the tool-tissue
interaction, found from a foreground mask built from the mean-normalized and the raw frames
with filtering, foreground extraction and morphology. Our version, on a grayscale copy
halved down to about `analysis_width_px` (by default a 320-wide frame is used whole, about
1 ms per frame; see "Thresholds" below):

1. Downscale the raw and the mean-normalized frame by repeated halving to about
   `analysis_width_px` wide, and Gaussian-blur both (noise, specular speckle).
2. Foreground = differs from the mean frame (``|mean-normalized| > mean_threshold``) AND lies
   near present motion (``|raw_t - raw_{t-L}| > diff_threshold``, dilated, L =
   `motion_lag_frames`). Requiring motion rejects "ghosts" where the tool used to rest and is
   still in the running mean. The lag matters: a tool moving slowly (under a pixel per frame
   of the downscaled copy, as while pressing) shows almost no difference to the previous
   frame, so with L = 1 only a fragment of the shaft's border was found, not the tip.
3. Morphological closing (join the tool's pieces: a slow tool differs from the mean only
   along its edges) then opening (drop speckle).
4. The largest blob is the tool. Where it touches the image border the shaft enters; its
   extreme point away from that border is the tip, the window's target. A blob touching no
   border (only the tip is in view) is targeted at its centroid. Blobs smaller than
   `min_area_fraction` or larger than `max_area_fraction` (a global lighting change) give no
   target, and the window stays where it is.

Stability. Causal (`RoiTracker.update`): the window jumps to the first target, then moves with
hysteresis: it starts moving only when the target is more than `enter_deadband` window sizes
away, then follows it with gain `smoothing` per frame and at most `max_step_fraction` of the
frame per frame, and stops once within `exit_deadband`. With nothing moving it never moves.
Offline (`RoiTracker.track_offline`): targets of the whole sequence, gaps filled by linear
interpolation, then a centred moving average of `offline_span_frames` (zero lag).

The window has the paper's size in proportion to the frame (`fraction_hw`) and always lies
inside the frame.

Thresholds. The first defaults (80 px copy, thresholds 20 / 6 gray levels) were tuned on
synthetic bars. On the recorded episodes (docs/dataset.md) the gray shaft differs from the
running mean by 5-15 gray levels after the downscaling and blur, so the mask was empty in most
frames, and the wrist at the top of the frame became the target when the tool dragged. In
contact frames the projected tool tip then lay inside the CNN's square in 38 % of them
(9 episodes). A full-resolution copy with thresholds 3.5 / 2.5 raised that to 95 %, and to
93 % on 14 other episodes (train and test, all four views), for about 1 ms more per 320x240
frame (`bench/estimator.py`).
"""

from __future__ import annotations

import collections
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import cv2
import numpy as np
import numpy.typing as npt

from estimator.preprocessing.mean_removal import DEFAULT_PIXEL_SCALE
from robots.config import check_fields, field

#: The paper's window, 200x300 (h x w) out of 480x640.
PAPER_ROI_FRACTION_HW = (200.0 / 480.0, 300.0 / 640.0)


@dataclass(frozen=True)
class RoiConfig:
    """Settings of the region-of-interest tracker (field metadata holds the valid bounds)."""

    # Window height and width as fractions of the frame's (paper: 200/480, 300/640).
    fraction_hw: tuple[float, float] = field(PAPER_ROI_FRACTION_HW, gt=0.0, max=1.0, length=2)
    # Width [px] of the downscaled copy the mask is computed on (reached by halving: approx.);
    # 320 keeps a 320-wide frame whole: a shaft a few pixels wide vanishes in a 4x smaller copy.
    analysis_width_px: int = field(320, min=16)
    # Gaussian blur before thresholding [px of the downscaled copy].
    blur_sigma_px: float = field(1.0, min=0.0)
    # |frame - mean frame| above this is foreground [gray levels, 0..255]. A gray shaft over
    # gray and red tissue differs from the running mean by only ~5-15 levels (module doc).
    mean_threshold: float = field(3.5, gt=0.0)
    # |frame_t - frame_{t-L}| above this is motion [gray levels, 0..255].
    diff_threshold: float = field(2.5, gt=0.0)
    # Motion is the difference to the frame this many frames earlier (the oldest one early on).
    motion_lag_frames: int = field(10, min=1)
    # Foreground blobs smaller than this share of the frame are ignored.
    min_area_fraction: float = field(0.002, min=0.0, max=1.0)
    # A foreground larger than this share of the frame (lighting change) is ignored.
    max_area_fraction: float = field(0.5, gt=0.0, max=1.0)
    # The window starts moving when the target is this far off [window sizes].
    enter_deadband: float = field(0.15, min=0.0)
    # ... and stops when it is this close [window sizes]; <= enter_deadband.
    exit_deadband: float = field(0.05, min=0.0)
    # Share of the remaining distance covered per frame while moving (causal).
    smoothing: float = field(0.3, gt=0.0, max=1.0)
    # Largest move per frame [share of the frame size] (causal).
    max_step_fraction: float = field(0.05, gt=0.0)
    # Span of the centred moving average of the offline variant [frames].
    offline_span_frames: int = field(25, min=1)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError on values no tracker can use."""
        check_fields(self)  # types and the bounds declared on the fields
        if self.exit_deadband > self.enter_deadband:
            raise ValueError(
                f"exit_deadband ({self.exit_deadband}) must not exceed enter_deadband "
                f"({self.enter_deadband})"
            )
        if self.min_area_fraction >= self.max_area_fraction:
            raise ValueError("min_area_fraction must be below max_area_fraction")


class Roi(NamedTuple):
    """An axis-aligned window of a frame [px]: rows y0..y0+height, columns x0..x0+width."""

    y0: int
    x0: int
    height: int
    width: int

    @property
    def center_yx(self) -> tuple[float, float]:
        """Centre of the window (row, column) [px]."""
        return (self.y0 + self.height / 2.0, self.x0 + self.width / 2.0)

    def crop(self, image: npt.NDArray[np.generic]) -> npt.NDArray[np.generic]:
        """The window's view of `image` (H, W[, C]); no copy."""
        return image[self.y0 : self.y0 + self.height, self.x0 : self.x0 + self.width]


def roi_size(frame_hw: tuple[int, int], fraction_hw: tuple[float, float]) -> tuple[int, int]:
    """Window (height, width) [px] for a frame of `frame_hw`, at least 1 px, at most the frame."""
    h, w = frame_hw
    return (
        min(h, max(1, round(h * fraction_hw[0]))),
        min(w, max(1, round(w * fraction_hw[1]))),
    )


class RoiTracker:
    """Tracks the window around the tool tip, frame by frame (causal) or over a sequence.

    Args:
        config: Tracker settings.
        pixel_scale: Scale of the mean-normalized frames it is given (see mean_removal).
    """

    def __init__(
        self, config: RoiConfig | None = None, pixel_scale: float = DEFAULT_PIXEL_SCALE
    ) -> None:
        self.config = config or RoiConfig()
        self.pixel_scale = float(pixel_scale)
        c = self.config
        self._open_kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
        self._close_kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
        self._motion_kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))
        # kernel to +/- 2 sigma: enough after the box average of the downscaling
        self._ksize = 2 * max(1, math.ceil(2.0 * c.blur_sigma_px)) + 1 if c.blur_sigma_px > 0 else 0
        self.reset()

    def reset(self) -> None:
        """Forget the previous frame and the window (start of an episode)."""
        # downscaled frames of the last motion_lag_frames steps, oldest first
        self._past_small: collections.deque[npt.NDArray[Any]] = collections.deque(
            maxlen=self.config.motion_lag_frames
        )
        self._frame_hw: tuple[int, int] | None = None
        self._center: tuple[float, float] | None = None  # (row, col) [px]
        self._tracking = False  # True once a target was seen
        self._moving = False

    # -- measurement ------------------------------------------------------------------------

    def _halvings(self, width: int) -> int:
        """How often to halve a frame of `width` to get closest to `analysis_width_px`."""
        target = self.config.analysis_width_px
        m = 0
        while width >> (m + 1) >= 16 and abs((width >> (m + 1)) - target) < abs(
            (width >> m) - target
        ):
            m += 1
        return m

    def _downscale(self, img: npt.NDArray[Any]) -> npt.NDArray[Any]:
        # Repeated 2x INTER_AREA is an exact box average and, unlike one INTER_AREA step by
        # an arbitrary factor, takes OpenCV's fast path (~20 us instead of ~100 us at 224 px).
        m = self._halvings(img.shape[1])
        h, w = (img.shape[0] >> m) << m, (img.shape[1] >> m) << m
        out = img[:h, :w]  # drop the < 2^m px that do not divide evenly
        for _ in range(m):
            out = cv2.resize(
                out, (out.shape[1] // 2, out.shape[0] // 2), interpolation=cv2.INTER_AREA
            )
        return out

    def _blur(self, img: npt.NDArray[Any]) -> npt.NDArray[Any]:
        if self._ksize == 0:
            return img
        k = self._ksize
        return cv2.GaussianBlur(img, (k, k), self.config.blur_sigma_px)

    def foreground_mask(
        self, gray: npt.NDArray[np.uint8], mean_normalized: npt.NDArray[np.float32]
    ) -> npt.NDArray[np.uint8]:
        """Foreground mask (0/255) of the downscaled frame; advances the previous-frame state.

        Args:
            gray: Raw grayscale frame, uint8 (H, W).
            mean_normalized: The same frame after mean removal, float32 (H, W), in units of
                `pixel_scale`.
        """
        if gray.ndim != 2 or gray.dtype != np.uint8:
            raise ValueError(f"gray must be uint8 (H, W), got {gray.dtype} {gray.shape}")
        if mean_normalized.shape != gray.shape:
            raise ValueError(
                f"mean_normalized has shape {mean_normalized.shape}, gray {gray.shape}"
            )
        frame_hw = (gray.shape[0], gray.shape[1])
        if self._frame_hw is None:
            self._frame_hw = frame_hw
        elif frame_hw != self._frame_hw:
            raise ValueError(f"frame size changed from {self._frame_hw} to {frame_hw}")
        c = self.config
        small = self._blur(self._downscale(gray))
        mn = self._blur(self._downscale(mean_normalized))
        past = self._past_small
        prev = past[0] if past else small  # lag frames ago, or the oldest seen so far
        past.append(small)
        moved = (cv2.absdiff(small, prev) > c.diff_threshold).view(np.uint8)
        near_motion = cv2.dilate(moved, self._motion_kernel).view(bool)
        differs = np.abs(mn) > c.mean_threshold * self.pixel_scale
        mask: npt.NDArray[Any] = (differs & near_motion).view(np.uint8) * np.uint8(255)
        # close first: a slow tool shows in the mean-normalized frame only along its edges,
        # and closing joins the two edges into one blob before opening drops the speckle
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, self._close_kernel)
        return np.asarray(cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._open_kernel), np.uint8)

    def measure(
        self, gray: npt.NDArray[np.uint8], mean_normalized: npt.NDArray[np.float32]
    ) -> tuple[float, float] | None:
        """Target point (row, col) [px of the full frame] of this frame, or None.

        Advances the previous-frame state (frame differencing), not the window.
        """
        mask = self.foreground_mask(gray, mean_normalized)
        ah, aw = mask.shape
        if not mask.any():
            return None
        # 16-bit labels (the same labels, 2-3x faster here) whenever they cannot overflow: an
        # 8-connected mask has at most ceil(h/2) * ceil(w/2) components
        ltype = cv2.CV_16U if ((ah + 1) // 2) * ((aw + 1) // 2) < 65535 else cv2.CV_32S
        n, labels, stats, centroids = cv2.connectedComponentsWithStats(
            mask, connectivity=8, ltype=ltype
        )
        if n <= 1:
            return None
        best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        area = stats[best, cv2.CC_STAT_AREA] / float(ah * aw)
        total = float(np.count_nonzero(mask)) / float(ah * aw)
        c = self.config
        if area < c.min_area_fraction or total > c.max_area_fraction:
            return None
        ty, tx = _tip_of(labels, best, stats, centroids[best])
        f = float(1 << self._halvings(gray.shape[1]))  # [full-res px per downscaled px]
        return ((ty + 0.5) * f, (tx + 0.5) * f)

    # -- causal tracking --------------------------------------------------------------------

    def update(self, gray: npt.NDArray[np.uint8], mean_normalized: npt.NDArray[np.float32]) -> Roi:
        """Causal step: measure this frame, move the window with hysteresis, return it."""
        target = self.measure(gray, mean_normalized)
        assert self._frame_hw is not None
        size = roi_size(self._frame_hw, self.config.fraction_hw)
        if self._center is None:
            self._center = (self._frame_hw[0] / 2.0, self._frame_hw[1] / 2.0)
        if target is not None:
            if not self._tracking:
                self._tracking = True
                self._center = target  # first sighting: jump, there is nothing to keep stable
            else:
                self._follow(target, size)
        self._center = _clamp_center(self._center, self._frame_hw, size)
        return _window(self._center, self._frame_hw, size)

    def _follow(self, target: tuple[float, float], size: tuple[int, int]) -> None:
        # plain floats: numpy on 2-vectors costs more than the whole computation
        assert self._center is not None and self._frame_hw is not None
        c = self.config
        (cy, cx), (ty, tx) = self._center, target
        if not self._moving and max(abs(ty - cy) / size[0], abs(tx - cx) / size[1]) > (
            c.enter_deadband
        ):
            self._moving = True
        if not self._moving:
            return
        ly = c.max_step_fraction * self._frame_hw[0]
        lx = c.max_step_fraction * self._frame_hw[1]
        cy += min(ly, max(-ly, c.smoothing * (ty - cy)))
        cx += min(lx, max(-lx, c.smoothing * (tx - cx)))
        self._center = (cy, cx)
        if max(abs(ty - cy) / size[0], abs(tx - cx) / size[1]) < c.exit_deadband:
            self._moving = False

    @property
    def roi(self) -> Roi | None:
        """The current window, None before the first frame."""
        if self._center is None or self._frame_hw is None:
            return None
        size = roi_size(self._frame_hw, self.config.fraction_hw)
        return _window(self._center, self._frame_hw, size)

    # -- offline tracking -------------------------------------------------------------------

    def smooth_offline(
        self, targets: Sequence[tuple[float, float] | None], frame_hw: tuple[int, int]
    ) -> list[Roi]:
        """Windows of a whole sequence from its per-frame targets (non-causal, zero lag)."""
        size = roi_size(frame_hw, self.config.fraction_hw)
        n = len(targets)
        seen = np.array([t is not None for t in targets], bool)
        if not seen.any():
            centers = np.tile(np.array(frame_hw, np.float64) / 2.0, (n, 1))
        else:
            idx = np.flatnonzero(seen)
            pts = np.array([targets[int(i)] for i in idx], np.float64)  # (m, 2)
            frames = np.arange(n)
            # np.interp holds the first/last value outside the detections
            centers = np.stack([np.interp(frames, idx, pts[:, j]) for j in range(2)], axis=1)
            span = min(self.config.offline_span_frames, n)
            if span > 1:
                pad_l = span // 2
                padded = np.pad(centers, ((pad_l, span - 1 - pad_l), (0, 0)), mode="edge")
                kernel = np.full(span, 1.0 / span)
                centers = np.stack(
                    [np.convolve(padded[:, j], kernel, mode="valid") for j in range(2)], axis=1
                )
        return [
            _window(_clamp_center((float(cy), float(cx)), frame_hw, size), frame_hw, size)
            for cy, cx in centers
        ]

    def track_offline(
        self,
        grays: Sequence[npt.NDArray[np.uint8]],
        mean_normalized: Sequence[npt.NDArray[np.float32]],
    ) -> list[Roi]:
        """Windows of a whole sequence (offline variant); resets the tracker first."""
        if len(grays) != len(mean_normalized):
            raise ValueError(f"{len(grays)} gray frames but {len(mean_normalized)} normalized")
        if len(grays) == 0:
            return []
        self.reset()
        targets = [self.measure(g, m) for g, m in zip(grays, mean_normalized, strict=True)]
        hw = (grays[0].shape[0], grays[0].shape[1])
        self.reset()
        return self.smooth_offline(targets, hw)


def _tip_of(
    labels: npt.NDArray[Any], label: int, stats: npt.NDArray[Any], centroid: npt.NDArray[Any]
) -> tuple[float, float]:
    """Tip (row, col) of blob `label`: its extreme point away from the border it enters by."""
    h, w = labels.shape
    x, y, bw, bh = (int(v) for v in stats[label, :4])
    blob = labels[y : y + bh, x : x + bw] == label  # the blob's bounding box
    touch = (
        np.count_nonzero(blob[0]) if y == 0 else 0,  # enters from the top: tip at its bottom
        np.count_nonzero(blob[-1]) if y + bh == h else 0,
        np.count_nonzero(blob[:, 0]) if x == 0 else 0,
        np.count_nonzero(blob[:, -1]) if x + bw == w else 0,
    )
    side = max(range(4), key=lambda i: touch[i])
    if touch[side] == 0:
        return float(centroid[1]), float(centroid[0])  # OpenCV centroids are (x, y)
    band = 3  # depth of the tip region [px of the downscaled copy]
    if side == 0:
        ys, xs = np.nonzero(blob[max(0, bh - band) :])
        ys = ys + max(0, bh - band)
    elif side == 1:
        ys, xs = np.nonzero(blob[:band])
    elif side == 2:
        ys, xs = np.nonzero(blob[:, max(0, bw - band) :])
        xs = xs + max(0, bw - band)
    else:
        ys, xs = np.nonzero(blob[:, :band])
    return float(y + ys.mean()), float(x + xs.mean())


def _clamp_center(
    center: tuple[float, float], frame_hw: tuple[int, int], size: tuple[int, int]
) -> tuple[float, float]:
    hy, hx = size[0] / 2.0, size[1] / 2.0
    return (
        min(max(center[0], hy), frame_hw[0] - hy),
        min(max(center[1], hx), frame_hw[1] - hx),
    )


def _window(center: tuple[float, float], frame_hw: tuple[int, int], size: tuple[int, int]) -> Roi:
    h, w = size
    y0 = min(max(round(center[0] - h / 2.0), 0), frame_hw[0] - h)
    x0 = min(max(round(center[1] - w / 2.0), 0), frame_hw[1] - w)
    return Roi(int(y0), int(x0), h, w)

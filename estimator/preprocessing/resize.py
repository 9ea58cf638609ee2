"""Resizing to the CNN input: centred crop to the target aspect ratio, then area resampling.

The paper's 200x300 regions become 224x224 CNN inputs (VGG16); compact backbones take smaller
squares (e.g. 112). Stretching would change the apparent shape of tool and tissue, so we crop
the centre to the target's aspect ratio first (for 200x300 -> square: the central 200x200)
and resample: `cv2.INTER_AREA` when shrinking (averages, no aliasing), `cv2.INTER_LINEAR` when
enlarging (INTER_AREA then degenerates to near-neighbour blocks; linear is smoother and faster).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy.typing as npt


def aspect_crop(height: int, width: int, out_hw: tuple[int, int]) -> tuple[int, int, int, int]:
    """Largest centred box of a (height, width) image with the aspect ratio of `out_hw`.

    Returns:
        (y0, x0, h, w) of the box [px].
    """
    out_h, out_w = out_hw
    if height < 1 or width < 1 or out_h < 1 or out_w < 1:
        raise ValueError(f"sizes must be positive, got {height}x{width} -> {out_h}x{out_w}")
    if height * out_w > width * out_h:  # too tall: keep the width
        h, w = max(1, round(width * out_h / out_w)), width
    else:  # too wide: keep the height
        h, w = height, max(1, round(height * out_w / out_h))
    return ((height - h) // 2, (width - w) // 2, h, w)


def fit_resize(
    image: npt.NDArray[Any],
    out_hw: tuple[int, int] | int,
    out: npt.NDArray[Any] | None = None,
) -> npt.NDArray[Any]:
    """Centre-crop `image` to the aspect ratio of `out_hw` and resample to it.

    Args:
        image: (H, W) or (H, W, C) image; a strided view (a crop) is fine.
        out_hw: Output (height, width), or one int for a square.
        out: Optional destination of the output's shape and dtype (avoids an allocation).

    Returns:
        The resized image, (out_h, out_w[, C]), same dtype.
    """
    oh, ow = (out_hw, out_hw) if isinstance(out_hw, int) else out_hw
    y0, x0, h, w = aspect_crop(image.shape[0], image.shape[1], (oh, ow))
    box = image[y0 : y0 + h, x0 : x0 + w]
    interp = cv2.INTER_AREA if oh <= h else cv2.INTER_LINEAR
    if out is None:
        return cv2.resize(box, (ow, oh), interpolation=interp)
    if out.shape[:2] != (oh, ow) or out.dtype != image.dtype:
        raise ValueError(f"out is {out.dtype} {out.shape}, expected {image.dtype} {(oh, ow)}")
    return cv2.resize(box, (ow, oh), dst=out, interpolation=interp)

"""An mp4 of the estimator camera with the true, estimated and displayed force drawn over it."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from teleop.runner import RunLog

OUTPUT_WIDTH_PX = 640  # frames are scaled up (nearest) to about this width so text is legible
PANEL_ROW_PX = 26  # height of one force bar row [px]
FONT = cv2.FONT_HERSHEY_SIMPLEX
WHITE = (255, 255, 255)


def _nice_ceil(x: float) -> float:
    """Smallest of 1, 2, 5 x 10^k that is >= x (bar full scale)."""
    if x <= 0.0 or not math.isfinite(x):
        return 1.0
    base = 10.0 ** math.floor(math.log10(x))
    for m in (1.0, 2.0, 5.0, 10.0):
        if m * base >= x * (1 - 1e-9):
            return m * base
    return 10.0 * base


def _text(img: np.ndarray, text: str, org: tuple[int, int], size: float, thick: int = 1) -> None:
    """White text with a dark outline, legible on the rendered scene too."""
    cv2.putText(img, text, org, FONT, size, (0, 0, 0), thick + 2, cv2.LINE_AA)
    cv2.putText(img, text, org, FONT, size, WHITE, thick, cv2.LINE_AA)


def _bar(
    img: np.ndarray, y: int, label: str, value: float, full_N: float, color: tuple[int, int, int]
) -> None:
    """One row: label, a bar centred on zero (right: up), the value as text beside it."""
    w = img.shape[1]
    x0, x1 = 110, w - 120
    mid = (x0 + x1) // 2
    h = PANEL_ROW_PX - 8
    cv2.putText(img, label, (8, y + h - 3), FONT, 0.55, WHITE, 1, cv2.LINE_AA)
    cv2.rectangle(img, (x0, y), (x1, y + h), (45, 45, 45), -1)
    if math.isfinite(value):
        end = int(mid + np.clip(value / full_N, -1.0, 1.0) * (x1 - mid))
        cv2.rectangle(img, (min(mid, end), y + 2), (max(mid, end), y + h - 2), color, -1)
        text = f"{value:+.2f} N"
    else:
        text = "none yet"
    cv2.putText(img, text, (x1 + 10, y + h - 3), FONT, 0.55, WHITE, 1, cv2.LINE_AA)
    cv2.line(img, (mid, y - 2), (mid, y + h + 2), (210, 210, 210), 1)


def write_video(
    path: Path,
    log: RunLog,
    fps: float,
    force_scale: float,
    rotation_slave_master: np.ndarray | None = None,
) -> Path:
    """Write `path` (mp4, H.264 via imageio-ffmpeg): the camera frames with force bars.

    Bars show the vertical (world z, up positive) force on the instrument: the true tissue
    force, the applied estimate (sensor frame rotated to world) and the force displayed on the
    master over k_f (master frame rotated to the slave's), on one scale for the whole video.

    Args:
        path: Output file.
        log: A run recorded with `record_video=True`.
        fps: Frame rate [Hz] (the camera's).
        force_scale: k_f [N/N].
        rotation_slave_master: R_slave_master, (3, 3) (identity if None).
    """
    import imageio.v2 as imageio

    if not log.video_frames:
        raise ValueError("the run kept no frames (run with record_video=True)")
    R_sm = np.eye(3) if rotation_slave_master is None else np.asarray(rotation_slave_master)
    n = len(log.t_s)
    if log.R_world_sensor.shape == (n, 3, 3):
        est_z = np.einsum("nj,nj->n", log.R_world_sensor[:, 2, :], log.wrench_held[:, :3])
    else:  # the nominal downward tool: sensor z is world -z
        est_z = -log.wrench_held[:, 2]
    disp_z = (log.f_display_N @ R_sm.T)[:, 2] / force_scale
    signals = (log.f_env_N[:, 2], est_z, disp_z)
    full_N = _nice_ceil(max(float(np.nanmax(np.abs(s), initial=0.0)) for s in signals))
    writer = imageio.get_writer(
        str(path),
        fps=fps,
        codec="libx264",
        quality=7,
        macro_block_size=1,
        ffmpeg_log_level="error",
    )
    try:
        for frame, t in zip(log.video_frames, log.video_t_s, strict=True):
            k = min(int(round(t / log.dt_s)), n - 1)
            scale = max(1, OUTPUT_WIDTH_PX // frame.shape[1])
            img = cv2.resize(frame, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
            pad = np.zeros((3 * PANEL_ROW_PX + 24, img.shape[1], 3), np.uint8)
            img = np.ascontiguousarray(np.vstack([img, pad]))
            y = frame.shape[0] * scale + 6
            cv2.putText(
                img,
                f"vertical force on the instrument, bars +-{full_N:g} N (up: +)",
                (8, y + 12),
                FONT,
                0.45,
                (200, 200, 200),
                1,
                cv2.LINE_AA,
            )
            y += 20
            for row, (label, value, color) in enumerate(
                (
                    ("true", float(signals[0][k]), (90, 200, 90)),
                    ("estimate", float(signals[1][k]), (240, 160, 60)),
                    ("display/k_f", float(signals[2][k]), (70, 150, 250)),
                )
            ):
                _bar(img, y + row * PANEL_ROW_PX, label, value, full_N, color)
            _text(img, f"t = {t:5.2f} s   {log.phase[k]}", (8, 26), 0.7, 2)
            writer.append_data(img)
    finally:
        writer.close()
    return path

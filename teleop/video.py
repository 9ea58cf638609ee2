"""An mp4 of the estimator camera with the true, estimated and displayed force drawn over it."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from teleop.runner import RunLog

BAR_MAX_N = 6.0  # full bar length [N]


def _bar(img: np.ndarray, y: int, label: str, value: float, color: tuple[int, int, int]) -> None:
    h, w = img.shape[:2]
    x0, x1 = 70, w - 10
    mid = (x0 + x1) // 2
    cv2.putText(
        img, label, (4, y + 9), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA
    )
    cv2.rectangle(img, (x0, y), (x1, y + 10), (40, 40, 40), -1)
    if np.isfinite(value):
        end = int(mid + np.clip(value / BAR_MAX_N, -1, 1) * (x1 - mid))
        cv2.rectangle(img, (min(mid, end), y + 1), (max(mid, end), y + 9), color, -1)
        cv2.putText(
            img,
            f"{value:+.2f} N",
            (x1 - 60, y + 9),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.33,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
    cv2.line(img, (mid, y - 1), (mid, y + 11), (200, 200, 200), 1)


def write_video(path: Path, log: RunLog, fps: float, force_scale: float) -> Path:
    """Write `path` (mp4, H.264 via imageio-ffmpeg): frames with Fz-along-world force bars.

    Bars show the vertical (world z) force: true tissue force, estimate (sensor Fz, sign
    flipped so up is positive like world z for a downward tool) and displayed / k_f.
    """
    import imageio.v2 as imageio

    if not log.video_frames:
        raise ValueError("the run kept no frames (run with record_video=True)")
    writer = imageio.get_writer(
        str(path), fps=fps, codec="libx264", quality=7, macro_block_size=1, ffmpeg_log_level="error"
    )
    try:
        for frame, t in zip(log.video_frames, log.video_t_s, strict=True):
            k = min(int(round(t / log.dt_s)), len(log.t_s) - 1)
            scale = max(1, 320 // frame.shape[1])
            img = cv2.resize(frame, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
            pad = np.zeros((54, img.shape[1], 3), np.uint8)
            img = np.ascontiguousarray(np.vstack([img, pad]))
            y = frame.shape[0] * scale + 4
            _bar(img, y, "true Fz", float(log.f_env_N[k, 2]), (90, 200, 90))
            _bar(img, y + 16, "estimate", float(-log.wrench_held[k, 2]), (240, 160, 60))
            _bar(img, y + 32, "display", float(log.f_display_N[k, 2] / force_scale), (60, 140, 250))
            cv2.putText(
                img,
                f"t = {t:5.2f} s  {log.phase[k]}",
                (4, 12),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.4,
                (255, 255, 255),
                1,
                cv2.LINE_AA,
            )
            writer.append_data(img)
    finally:
        writer.close()
    return path

"""Per-frame latency of the compact RCNN against the paper's VGG16 RCNN, on one CPU core.

Both models run case III (video + tool) on the same frames, batch 1, float32, under
`torch.inference_mode`: per frame, the CNN feature of one space-time frame plus one recurrent
step (`RCNN.step`). When `estimator.preprocessing.RealtimePreprocessor` is importable its causal
OpenCV chain (running mean removal, ROI, space-time frame, resize) is timed too, on synthetic
raw camera frames; otherwise the models are timed alone and the table says so. The compact
model has the shipped model's architecture (the `cpu` preset's case III plan), VGG16 the
paper's. Weights are random: only the time matters here.

Usage: python bench/estimator.py [--compact-frames 500] [--vgg16-frames 5]

The last line printed is one JSON object: compact_fps, compact_ms_p99, vgg16_fps, speedup.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

# Run as a script, this file's folder leads sys.path and its name would shadow the `estimator`
# package it measures.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

from estimator.cli import positive_int  # noqa: E402
from estimator.models import RCNN, RCNNConfig  # noqa: E402
from estimator.training.presets import resolve_plan  # noqa: E402

ImageArray = npt.NDArray[np.uint8]
#: Raw frame -> space-time frame tensor (3, S, S); holds its own causal state.
Preprocess = Callable[[ImageArray], torch.Tensor]


def synthetic_frames(n: int, height_px: int, width_px: int, seed: int = 0) -> list[ImageArray]:
    """`n` RGB frames of a textured background with a bright square moving across it."""
    rng = np.random.default_rng(seed)
    background = rng.integers(40, 90, size=(height_px, width_px, 3), dtype=np.uint8)
    side = max(4, height_px // 8)
    frames = []
    for i in range(n):
        frame = background.copy()
        y = (height_px // 3 + i) % (height_px - side)
        x = (width_px // 4 + 2 * i) % (width_px - side)
        frame[y : y + side, x : x + side] = 220
        frames.append(frame)
    return frames


# --- Preprocessing hook --------------------------------------------------------------------
# The OpenCV chain belongs to estimator/preprocessing (another module's job). When present, its
# real-time pipeline is what an estimator runs per frame, so it is timed with the model.
def make_preprocessor(size_px: int) -> Preprocess | None:
    """The real-time preprocessing for a `size_px` CNN input, or None if not available."""
    try:
        import cv2

        from estimator.preprocessing import PreprocessConfig, RealtimePreprocessor
    except ImportError:
        return None
    cv2.setNumThreads(1)  # one core, like torch
    pipeline = RealtimePreprocessor(PreprocessConfig(out_size=size_px))

    def preprocess(rgb: ImageArray) -> torch.Tensor:
        return torch.from_numpy(pipeline.process(rgb))  # (3, S, S) float32

    return preprocess


# --------------------------------------------------------------------------------------------


def _percentile_ms(samples_s: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(samples_s), q) * 1e3)


def time_rcnn(
    model: RCNN,
    n_frames: int,
    raw_frames: list[ImageArray] | None = None,
    preprocess: Preprocess | None = None,
    warmup: int = 3,
) -> dict[str, Any]:
    """Time `model.step` (and `preprocess`, if given) frame by frame.

    Args:
        model: The RCNN to time, in eval mode; its streaming state is reset first.
        n_frames: Frames timed after the warm-up.
        raw_frames: Raw RGB frames cycled through when `preprocess` is given.
        preprocess: Raw frame -> (3, S, S) tensor; None feeds ready-made random tensors.
        warmup: Untimed frames first (allocator, caches, the preprocessor's history).

    Returns:
        Per-frame latency [ms] (p50, p99, mean, max) of the whole frame and of the model
        alone, and the frame rate [1/s] from the mean.
    """
    size = model.config.input_size_px
    tool = torch.zeros(model.config.tool_dim)
    ready = torch.randn(4, 3, size, size)
    model.reset_state()
    total_s, model_s = [], []
    with torch.inference_mode():
        for i in range(warmup + n_frames):
            t0 = time.perf_counter()
            if preprocess is not None and raw_frames:
                frame = preprocess(raw_frames[i % len(raw_frames)])
            else:
                frame = ready[i % len(ready)]
            t1 = time.perf_counter()
            model.step(frame, tool)
            t2 = time.perf_counter()
            if i >= warmup:
                total_s.append(t2 - t0)
                model_s.append(t2 - t1)
    mean_ms = float(np.mean(total_s) * 1e3)
    return {
        "frames": n_frames,
        "ms_p50": _percentile_ms(total_s, 50),
        "ms_p99": _percentile_ms(total_s, 99),
        "ms_mean": mean_ms,
        "ms_max": max(total_s) * 1e3,
        "model_ms_p50": _percentile_ms(model_s, 50),
        "preprocess_ms_p50": _percentile_ms(total_s, 50) - _percentile_ms(model_s, 50),
        "fps": 1e3 / mean_ms,
    }


def _row(name: str, size_px: int, r: dict[str, Any]) -> str:
    return (
        f"{name:<8} {size_px:>4}  {r['frames']:>6}  {r['preprocess_ms_p50']:>9.3f}  "
        f"{r['model_ms_p50']:>9.3f}  {r['ms_p50']:>9.3f}  {r['ms_p99']:>9.3f}  {r['fps']:>8.1f}"
    )


def main() -> None:
    """Run both models, print the table and the JSON summary line."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--compact-frames", type=positive_int, default=500)
    parser.add_argument("--vgg16-frames", type=positive_int, default=5)
    parser.add_argument(
        "--raw-hw", type=positive_int, nargs=2, default=(240, 320), metavar=("H", "W")
    )
    parser.add_argument("--no-preprocessing", action="store_true", help="time the models alone")
    args = parser.parse_args()

    torch.set_num_threads(1)
    torch.manual_seed(0)
    # the shipped model's architecture (cpu preset, case III: velocity inputs, tool scale)
    compact = RCNN(resolve_plan("cpu", "III", "A", "compact").model).eval()
    vgg16 = RCNN(RCNNConfig.paper("III", backbone="vgg16")).eval()
    raw = synthetic_frames(64, *args.raw_hw)

    results = {}
    preprocessing = "off (--no-preprocessing)"
    for name, model, n in (
        ("compact", compact, args.compact_frames),
        ("vgg16", vgg16, args.vgg16_frames),
    ):
        size = model.config.input_size_px
        pre = None if args.no_preprocessing else make_preprocessor(size)
        if not args.no_preprocessing:
            preprocessing = (
                f"RealtimePreprocessor on {args.raw_hw[0]}x{args.raw_hw[1]} RGB"
                if pre is not None
                else "not available (estimator.preprocessing missing): models alone"
            )
        results[name] = time_rcnn(model, n, raw, pre, warmup=3 if name == "compact" else 1)

    print(f"RCNN case III, batch 1, float32, 1 thread; preprocessing: {preprocessing}")
    print("model    size  frames  prep p50ms  model p50  total p50  total p99       fps")
    print(_row("compact", compact.config.input_size_px, results["compact"]))
    print(_row("vgg16", vgg16.config.input_size_px, results["vgg16"]))
    speedup = results["vgg16"]["ms_mean"] / results["compact"]["ms_mean"]
    print(f"speedup (mean per frame, vgg16 / compact): {speedup:.0f}x")
    summary = {
        "compact_fps": round(results["compact"]["fps"], 1),
        "compact_ms_p99": round(results["compact"]["ms_p99"], 3),
        "vgg16_fps": round(results["vgg16"]["fps"], 3),
        "speedup": round(speedup, 1),
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()

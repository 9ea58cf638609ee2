"""Tiny synthetic episodes for `estimator experiments --quick`, CI and the tests.

A bright tool disc presses into a textured scene; the press depth d(t) in [0, 1] moves the disc
down the image and sets the wrench (Fz = -2 d for push, +2 d for pull, ...), so both the frames
and the tool data carry the force. Tasks alternate push, pull. Seconds to write; the numbers
models reach on them mean nothing about the paper.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from estimator.data.episode_file import EpisodeMeta, EpisodeWriter


def write_synthetic_episodes(
    directory: Path,
    n_episodes: int = 4,
    n_samples: int = 120,
    size_px: int = 64,
    fps: float = 50.0,
    seed: int = 0,
    id_prefix: str = "ep",
) -> list[Path]:
    """Write `n_episodes` episode files ``<id_prefix>NN.h5`` into `directory`; return them.

    Args:
        directory: Created if missing.
        n_episodes: Episodes, alternating push (even) and pull (odd).
        n_samples: Samples (frames) per episode.
        size_px: Side of the square camera image [px].
        fps: Camera rate [Hz].
        seed: Seeds the textures, press rhythm and sensor noise.
        id_prefix: Start of the episode ids and file names.
    """
    rng = np.random.default_rng(seed)
    directory.mkdir(parents=True, exist_ok=True)
    yy, xx = np.mgrid[0:size_px, 0:size_px]
    paths = []
    for i in range(n_episodes):
        task = "push" if i % 2 == 0 else "pull"
        sign = -1.0 if task == "push" else 1.0
        background = rng.integers(40, 90, size=(size_px, size_px, 3), dtype=np.uint8)
        freq_hz, phase = rng.uniform(0.6, 1.2), rng.uniform(0.0, 2.0 * np.pi)
        meta = EpisodeMeta(task, f"{id_prefix}{i:02d}", i, fps, ("cam0",))
        path = directory / f"{id_prefix}{i:02d}.h5"
        with EpisodeWriter(path, meta) as w:
            for k in range(n_samples):
                t = k / fps
                d = max(0.0, float(np.sin(2.0 * np.pi * freq_hz * t + phase)))
                frame = background.copy()
                cy, cx = int(size_px * (0.2 + 0.4 * d)), size_px // 2 + int(4 * np.sin(t))
                frame[(yy - cy) ** 2 + (xx - cx) ** 2 <= (size_px // 10) ** 2] = 220
                grasp = 1.0 if task == "push" else 0.0
                x_tool = [0.5 + 0.01 * np.sin(t), 0.0, 0.1 - 0.01 * d, 0.0, 0.0, -1.0, 0.0, grasp]
                wrench = np.array(
                    [
                        0.3 * d * sign,
                        0.1 * np.sin(t),
                        2.0 * d * sign,
                        0.05 * d,
                        -0.02 * d,
                        0.001 * np.cos(t),
                    ]
                )
                wrench += rng.normal(0.0, 0.01, 6)
                zeros = np.zeros(7)
                w.append([frame], x_tool, zeros, zeros, zeros, wrench, t, t)
        paths.append(path)
    return paths

"""Per-episode caches computed once: preprocessed space-time frames and CNN features.

- `cached_frames`: one camera's space-time frames, (N, 3, S, S) float16, preprocessed offline
  (the paper's training data: mean of the whole sequence, frames t - k, t, t + k) or causally
  (`RealtimePreprocessor`, what the running estimator sees).
- `cached_features`: phi_video = the CNN's tanh "FC7" features of those frames, (N, D)
  float32, extracted in eval mode.

Each cache file is ``<cache>/<kind>/<episode stem>-<digest>.npy``, where the digest covers the
episode file (path, size, mtime), the preprocessing config, the camera, the mode and, for
features, the CNN weights: a changed input gets a new file, never a stale one. Files are written
to a temporary name and renamed, so a crash leaves no half file; they are read memory-mapped
(``allow_pickle=False``). Disk: 3 S^2 * 2 bytes per frame (75 KB at 112 px, 300 KB at 224 px).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from estimator.data.episode_file import read_episode
from estimator.models.rcnn import Backbone
from estimator.preprocessing import PreprocessConfig, RealtimePreprocessor, preprocess_offline

Mode = Literal["offline", "realtime"]
MODES: tuple[Mode, ...] = ("offline", "realtime")
_IN_MEMORY_LIMIT_BYTES = 1 << 29  # preprocess in RAM below 512 MB, through a memmap above
_FEATURE_BATCH = 64  # frames per forward pass when extracting features


def file_fingerprint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """What identifies an episode file's content cheaply: resolved path, size, mtime."""
    p = Path(path).resolve()
    st = p.stat()
    return {"path": str(p), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def digest(obj: Any) -> str:
    """Short stable hash of a JSON-able object."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def state_digest(module: nn.Module) -> str:
    """Short hash of a module's parameters and buffers (names, shapes, values)."""
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def _save_atomic(path: Path, fill: Callable[[Path], None]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npy")
    try:
        fill(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _load(path: Path) -> npt.NDArray[Any]:
    return np.load(path, mmap_mode="r", allow_pickle=False)


def _preprocess_episode(
    episode: str | os.PathLike[str], config: PreprocessConfig, camera: int, mode: Mode, dst: Path
) -> None:
    ep = read_episode(episode)
    n = ep.n_samples
    out = np.lib.format.open_memmap(
        dst, mode="w+", dtype=np.float16, shape=(n, *config.output_shape)
    )
    with ep.open_frames(camera) as ds:
        if mode == "realtime":
            pre = RealtimePreprocessor(config)
            for t in range(n):
                out[t] = pre.process(ds[t])
        elif n * 4 * int(np.prod(config.output_shape)) <= _IN_MEMORY_LIMIT_BYTES:
            out[:] = preprocess_offline(ds, config)
        else:
            # preprocess_offline writes float32: go through a float32 memmap, then convert.
            tmp32 = dst.with_name(dst.name + ".f32.npy")
            try:
                big = np.lib.format.open_memmap(
                    tmp32, mode="w+", dtype=np.float32, shape=(n, *config.output_shape)
                )
                preprocess_offline(ds, config, out=big)
                for s in range(0, n, 1024):
                    out[s : s + 1024] = big[s : s + 1024]
                del big
            finally:
                tmp32.unlink(missing_ok=True)
    out.flush()
    del out


def frames_path(
    cache_dir: str | os.PathLike[str],
    episode: str | os.PathLike[str],
    config: PreprocessConfig,
    camera: int,
    mode: Mode,
) -> Path:
    """Where `cached_frames` keeps this episode's frames."""
    key = {
        "episode": file_fingerprint(episode),
        "pre": config.to_dict(),
        "cam": camera,
        "mode": mode,
    }
    return Path(cache_dir) / "frames" / f"{Path(episode).stem}-{digest(key)}.npy"


def cached_frames(
    cache_dir: str | os.PathLike[str],
    episode: str | os.PathLike[str],
    config: PreprocessConfig,
    camera: int = 0,
    mode: Mode = "offline",
) -> npt.NDArray[np.float16]:
    """Space-time frames of one episode's camera, (N, 3, S, S) float16, computed once.

    Args:
        cache_dir: Cache root.
        episode: Episode file.
        config: Preprocessing settings.
        camera: Camera index.
        mode: "offline" (the paper's training data) or "realtime" (causal).

    Returns:
        A read-only memory map of the cache file.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    path = frames_path(cache_dir, episode, config, camera, mode)
    if not path.is_file():
        _save_atomic(path, lambda tmp: _preprocess_episode(episode, config, camera, mode, tmp))
    return _load(path)


@torch.inference_mode()
def extract_features(
    backbone: nn.Module,
    frames: npt.NDArray[np.floating],
    device: torch.device | str = "cpu",
    batch: int = _FEATURE_BATCH,
    out: npt.NDArray[np.float32] | None = None,
) -> npt.NDArray[np.float32]:
    """phi_video = backbone.features(frames) in eval mode, (N, D) float32, batch by batch."""
    was_training = backbone.training
    backbone.eval()
    cnn = cast(Backbone, backbone)
    n = int(frames.shape[0])
    if out is None:
        out = np.empty((n, cnn.feature_dim), np.float32)
    for s in range(0, n, batch):
        x = torch.from_numpy(np.asarray(frames[s : s + batch], np.float32)).to(device)
        out[s : s + batch] = cnn.features(x).float().cpu().numpy()
    backbone.train(was_training)
    return out


def cached_features(
    cache_dir: str | os.PathLike[str],
    episode: str | os.PathLike[str],
    backbone: nn.Module,
    config: PreprocessConfig,
    camera: int = 0,
    mode: Mode = "offline",
    device: torch.device | str = "cpu",
    weights_digest: str | None = None,
) -> npt.NDArray[np.float32]:
    """phi_video of every frame of one episode, (N, D) float32, extracted once.

    Args:
        cache_dir: Cache root.
        episode: Episode file.
        backbone: The trained CNN (`Backbone`).
        config: Preprocessing settings.
        camera: Camera index.
        mode: Preprocessing of the frames the features are computed from.
        device: Where the CNN runs.
        weights_digest: `state_digest(backbone)`, when the caller has it already.

    Returns:
        A read-only memory map of the cache file.
    """
    key = {
        "episode": file_fingerprint(episode),
        "pre": config.to_dict(),
        "cam": camera,
        "mode": mode,
        "weights": weights_digest or state_digest(backbone),
    }
    path = Path(cache_dir) / "features" / f"{Path(episode).stem}-{digest(key)}.npy"
    if not path.is_file():
        frames = cached_frames(cache_dir, episode, config, camera, mode)
        fdim = cast(Backbone, backbone).feature_dim

        def fill(tmp: Path) -> None:
            out = np.lib.format.open_memmap(tmp, "w+", np.float32, (frames.shape[0], fdim))
            extract_features(backbone, frames, device, out=out)
            out.flush()

        _save_atomic(path, fill)
    return _load(path)

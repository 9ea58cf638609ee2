"""Stage 1: fine-tune the CNN to regress the normalized wrench from single space-time frames.

The paper fine-tunes VGG16 on offline-preprocessed space-time frames with RMSProp and the loss
alpha L_RMSE + (1 - alpha) L_GDL, rho(x) = ln(x^gamma + eps) (`losses.cnn_stage_loss`). The
GDL compares differences between consecutive samples, so a batch is made of clips of
`clip_frames` consecutive frames of one episode (the paper's batch of 50 is one clip of 50);
clips are drawn in random order, and the GDL never crosses clips.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor, nn

from estimator.data.sequence_dataset import SequenceDataset
from estimator.signal_metrics import summary
from estimator.training.losses import LossConfig, cnn_stage_loss
from estimator.training.presets import CNNStageConfig


class FrameEpisode(NamedTuple):
    """One episode's stage-1 data.

    Attributes:
        frames: Space-time frames, (N, 3, S, S) (float16 memory map from the cache).
        wrench: Normalized wrench, (N, 6) float32.
    """

    frames: npt.NDArray[Any]
    wrench: npt.NDArray[np.float32]


class CNNBatch(NamedTuple):
    """Clips of consecutive frames: frames (C, L, 3, S, S), wrench (C, L, 6)."""

    frames: Tensor
    wrench: Tensor


def augment_clips(frames: Tensor, max_shift_px: int, gain: float) -> Tensor:
    """Randomly shifted and scaled copies of clips (C, L, 3, S, S), one draw per clip.

    The shift moves every frame of a clip by the same (dy, dx), each uniform in
    [-max_shift_px, max_shift_px], filling with 0 (no change from the mean frame); the gain
    multiplies the clip by a value uniform in [1 - gain, 1 + gain]. Draws come from torch's
    global generator, which the trainer seeds.
    """
    out = torch.zeros_like(frames)
    size_y, size_x = frames.shape[-2:]
    for i in range(frames.shape[0]):
        dy, dx = (
            torch.randint(-max_shift_px, max_shift_px + 1, (2,)).tolist()
            if max_shift_px
            else (0, 0)
        )
        g = 1.0 + gain * (2.0 * float(torch.rand(())) - 1.0) if gain else 1.0
        ys, yd = _shift_slices(dy, size_y)
        xs, xd = _shift_slices(dx, size_x)
        out[i, ..., yd, xd] = frames[i, ..., ys, xs] * g
    return out


def _shift_slices(d: int, size: int) -> tuple[slice, slice]:
    """(source, destination) slices that move an axis of `size` by `d` (cut, not wrapped)."""
    if d >= 0:
        return slice(0, size - d), slice(d, size)
    return slice(-d, size), slice(0, size + d)


def _dataset(episodes: Sequence[FrameEpisode], clip: int) -> SequenceDataset:
    return SequenceDataset.from_arrays(
        [{"frames": e.frames, "wrench": e.wrench} for e in episodes], window=clip, stride=1
    )


class CNNStage:
    """Data, loss and held-out metrics of stage 1 (run by `stage_loop.run_stage`).

    Args:
        train: Training episodes.
        heldout: Held-out episodes (metrics after each epoch).
        config: Stage hyper-parameters.
        device: Where batches go.
    """

    name = "cnn"
    unit = "frames"

    def __init__(
        self,
        train: Sequence[FrameEpisode],
        heldout: Sequence[FrameEpisode],
        config: CNNStageConfig,
        device: torch.device,
    ) -> None:
        self.config = config
        self.device = device
        self.windows = _dataset(train, config.clip_frames)  # every clip start (stride 1)
        self.window_stride = config.clip_frames  # an epoch visits non-overlapping clips
        self.windows_per_batch = config.clips_per_batch
        self.items_per_window = config.clip_frames
        self.loss_config = LossConfig(
            alpha=config.loss_alpha, log_rho=config.loss_log_rho, eps=config.loss_eps
        )
        held = _dataset(heldout, config.clip_frames)
        # Held-out clips spread evenly over the held-out windows (non-overlapping if possible).
        n_clips = min(len(held), max(1, config.eval_max_frames // config.clip_frames))
        picks = np.unique(np.linspace(0, len(held) - 1, n_clips).round().astype(int))
        self._heldout = [held[int(i)] for i in picks] if len(held) else []

    def begin_epoch(self, epoch: int, seed: int) -> None:
        """Nothing to draw per epoch (the `stage_loop.Stage` protocol)."""

    def refresh(self, model: nn.Module) -> None:
        """Nothing to refresh: frames carry no state (the `stage_loop.Stage` protocol)."""

    def collate(self, indices: Iterable[int]) -> CNNBatch:
        """The batch of training clips `indices` (window indices of `windows`)."""
        items = [self.windows[int(i)] for i in indices]
        frames = torch.from_numpy(np.stack([it["frames"] for it in items]).astype(np.float32))
        wrench = np.stack([it["wrench"] for it in items]).astype(np.float32)
        c = self.config
        if c.augment_shift_px or c.augment_gain:
            frames = augment_clips(frames, c.augment_shift_px, c.augment_gain)
        return CNNBatch(frames.to(self.device), torch.from_numpy(wrench).to(self.device))

    def loss(self, model: nn.Module, batch: CNNBatch) -> Tensor:
        """cnn_stage_loss of the model's per-frame wrenches, clip by clip."""
        c, length = batch.wrench.shape[:2]
        pred = model(batch.frames.flatten(0, 1))  # (C*L, 6)
        return cnn_stage_loss(pred.view(c, length, -1), batch.wrench, self.loss_config)

    @torch.no_grad()
    def evaluate(self, model: nn.Module) -> dict[str, Any]:
        """Loss and normalized-scale metrics (PCC, RMSE, MRE) on the held-out clips."""
        if not self._heldout:
            return {}
        was_training = model.training
        model.eval()
        preds, targets, losses = [], [], []
        for item in self._heldout:
            x = torch.from_numpy(np.asarray(item["frames"], np.float32)).to(self.device)
            y = torch.from_numpy(np.asarray(item["wrench"], np.float32)).to(self.device)
            p = model(x)  # (L, 6)
            losses.append(float(cnn_stage_loss(p, y, self.loss_config)))
            preds.append(p.cpu().numpy())
            targets.append(y.cpu().numpy())
        model.train(was_training)
        out = {"loss": float(np.mean(losses))}
        out.update(summary(np.concatenate(targets), np.concatenate(preds)))
        return out

"""Stage 2: train the recurrent net on sequences of T feature vectors Phi_t.

Phi_t per case (section 5.1): I phi_tool, II phi_video, III [phi_video, phi_tool], where
phi_video are the stage-1 CNN's tanh features (extracted once, `features.cached_features`) and
phi_tool the normalized X_tool. Training windows are T consecutive steps of one episode, started
from a zero state, scored at every step with `losses.lstm_stage_loss` (loss A: alpha 0.75,
B: alpha 1). Held-out metrics run the net over each whole held-out episode, its state carried
from the first step to the last, as the streaming estimator does.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any, NamedTuple, cast

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor, nn

from estimator.data.sequence_dataset import SequenceDataset
from estimator.models.rcnn import RCNNConfig
from estimator.models.recurrent import RecurrentRegressor, RecurrentState
from estimator.normalization import Normalizer
from estimator.signal_metrics import summary
from estimator.training.losses import lstm_stage_loss
from estimator.training.presets import LSTMStageConfig

#: The stream of `numpy.random.default_rng` the position jitter draws from, beside the
#: seed and epoch (any constant; distinct from other uses of the same seed).
_JITTER_STREAM = 0x6A17


class FeatureEpisode(NamedTuple):
    """One episode's stage-2 data.

    Attributes:
        video: phi_video, (N, D) float32, or None when the case uses no video.
        tool: phi_tool = normalized X_tool, (N, 8) float32, or None when the case uses no tool.
        wrench: Normalized wrench, (N, 6) float32.
    """

    video: npt.NDArray[Any] | None
    tool: npt.NDArray[np.float32] | None
    wrench: npt.NDArray[np.float32]


class LSTMBatch(NamedTuple):
    """Windows: phi (B, T, D), wrench (B, T, 6), and the state they start from (None: zeros)."""

    phi: Tensor
    wrench: Tensor
    state: RecurrentState | None = None


def _arrays(e: FeatureEpisode) -> dict[str, npt.NDArray[Any]]:
    out: dict[str, npt.NDArray[Any]] = {"wrench": e.wrench}
    if e.video is not None:
        out["video"] = e.video
    if e.tool is not None:
        out["tool"] = e.tool
    return out


def _phi(arrays: Mapping[str, npt.NDArray[Any]]) -> npt.NDArray[np.float32]:
    """[phi_video, phi_tool] along the last axis, in `RCNN.encode`'s order."""
    parts = [np.asarray(arrays[k], np.float32) for k in ("video", "tool") if k in arrays]
    # A copy either way: a single part may be a read-only memory map of the feature cache.
    return np.concatenate(parts, axis=-1) if len(parts) > 1 else np.array(parts[0])


class LSTMStage:
    """Data, loss and held-out metrics of stage 2 (run by `stage_loop.run_stage`).

    Args:
        train: Training episodes.
        heldout: Held-out episodes.
        config: Stage hyper-parameters.
        time_steps: Window length T.
        device: Where batches go.
        position_scale: phi units per metre of the three tool position columns (the
            normalizer's scale times the model's tool input scale); needed by
            `config.tool_position_jitter_m`.
    """

    name = "lstm"
    unit = "windows"

    def __init__(
        self,
        train: Sequence[FeatureEpisode],
        heldout: Sequence[FeatureEpisode],
        config: LSTMStageConfig,
        time_steps: int,
        device: torch.device,
        position_scale: Sequence[float] | None = None,
    ) -> None:
        if config.tool_position_jitter_m > 0:
            if position_scale is None or len(position_scale) != 3:
                raise ValueError("lstm: tool_position_jitter_m needs phi_tool's 3 position scales")
            if train and train[0].tool is None:
                raise ValueError("lstm: tool_position_jitter_m needs tool data (case I or III)")
        self.config = config
        self.device = device
        self.windows = SequenceDataset.from_arrays(
            [_arrays(e) for e in train], window=time_steps, stride=1
        )
        self.window_stride = config.window_stride
        self.windows_per_batch = config.batch_windows
        self.items_per_window = 1
        self._heldout = [_arrays(e) for e in heldout]
        #: Width of phi_video, the leading columns of phi (0 in case I).
        self.video_dim = int(train[0].video.shape[1]) if train and train[0].video is not None else 0
        #: Per axis, the position jitter's half-width in phi units (None: no jitter).
        self._jitter: npt.NDArray[np.float32] | None = None
        if config.tool_position_jitter_m > 0 and position_scale is not None:
            self._jitter = config.tool_position_jitter_m * np.asarray(position_scale, np.float32)
        #: With the jitter: this epoch's offset of each training episode, (E, 3) phi units.
        self._moved: npt.NDArray[np.float32] | None = None
        #: With `config.stored_state`: per training episode, the state before every step,
        #: (N, 2, layers, hidden) float32 (h then c), from the last `refresh`.
        self._stored: list[npt.NDArray[np.float32]] | None = None
        #: The training episodes' phi side by side, zero-padded at the end (B, N_max, D), and
        #: their lengths: `refresh`'s input, built at its first call.
        self._padded: tuple[Tensor, list[int]] | None = None

    def begin_epoch(self, epoch: int, seed: int) -> None:
        """Draw epoch `epoch`'s translation of every training episode (`config.
        tool_position_jitter_m`; else nothing): one offset per episode and axis, uniform in
        +/- the jitter, a pure function of (seed, epoch), so every rank and a resumed run draw
        the same. Its windows and its stored states (`refresh`) see the moved positions."""
        if self._jitter is None:
            return
        rng = np.random.default_rng([seed, epoch, _JITTER_STREAM])
        n = len(self.windows.sources)
        self._moved = (rng.uniform(-1.0, 1.0, (n, 3)) * self._jitter).astype(np.float32)

    def _position_offsets(self, episodes: Sequence[int]) -> npt.NDArray[np.float32]:
        """This epoch's offsets of `episodes`, (len, 3) phi units."""
        if self._moved is None:
            raise RuntimeError("lstm: tool_position_jitter_m needs begin_epoch() before use")
        return self._moved[np.asarray(episodes, np.int64)]

    @torch.no_grad()
    def refresh(self, model: nn.Module) -> None:
        """Run `model` (eval mode) over every whole training episode and keep the state before
        each step, the start states of the windows (`config.stored_state`; else nothing).

        The episodes run side by side as one batch, the shorter ones padded at their end: the
        net is causal, so a padded step never changes the state at an earlier one.
        """
        if not self.config.stored_state:
            return
        net = cast(RecurrentRegressor, getattr(model, "module", model))  # a DDP wrapper's net
        was_training = net.training
        net.eval()
        if self._padded is None:  # the inputs never change: pad them once
            phis = [_phi(src.load()) for src in self.windows.sources]
            lengths = [len(p) for p in phis]
            phi = np.zeros((len(phis), max(lengths), phis[0].shape[1]), np.float32)
            for i, p in enumerate(phis):
                phi[i, : len(p)] = p
            self._padded = (torch.from_numpy(phi).to(self.device), lengths)
        x, lengths = self._padded
        if self._jitter is not None:  # the episodes as moved this epoch
            c = self.video_dim
            x = x.clone()
            moved = torch.from_numpy(self._position_offsets(range(len(lengths)))).to(x.device)
            x[:, :, c : c + 3] += moved[:, None, :]
        h = np.zeros((x.shape[1], 2, net.layers, len(lengths), net.hidden), np.float32)
        state: RecurrentState | None = None
        for t in range(x.shape[1]):
            if state is not None:
                h[t, 0], h[t, 1] = state.h.cpu().numpy(), state.c.cpu().numpy()
            _, state = net.step(x[:, t], state)
        net.train(was_training)
        # per episode (N, 2, layers, hidden)
        self._stored = [np.ascontiguousarray(h[:n, :, :, i]) for i, n in enumerate(lengths)]

    def collate(self, indices: Iterable[int]) -> LSTMBatch:
        """The batch of training windows `indices`."""
        idx = [int(i) for i in indices]
        items = [self.windows[i] for i in idx]
        phi = np.stack([_phi(it) for it in items])  # (B, T, D)
        wrench = np.stack([it["wrench"] for it in items]).astype(np.float32)  # (B, T, 6)
        starts = [self.windows.window_index(i) for i in idx]
        if self._jitter is not None:  # each window as its episode was moved this epoch
            c = self.video_dim
            phi[:, :, c : c + 3] += self._position_offsets([e for e, _ in starts])[:, None, :]
        state = None
        if self.config.stored_state:
            if self._stored is None:
                raise RuntimeError("lstm: stored_state needs refresh(model) before collate")
            rows = np.stack([self._stored[e][t] for e, t in starts])  # (B, 2, layers, H)
            rows[~stored_share_mask(idx, self.config.stored_state_share)] = 0.0
            hc = torch.from_numpy(np.ascontiguousarray(rows.transpose(1, 2, 0, 3)))
            hc = hc.to(self.device)  # (2, layers, B, H)
            state = RecurrentState(h=hc[0], c=hc[1])
        return LSTMBatch(
            torch.from_numpy(phi).to(self.device), torch.from_numpy(wrench).to(self.device), state
        )

    def loss(self, model: nn.Module, batch: LSTMBatch) -> Tensor:
        """lstm_stage_loss over every step of every window, phi_video dropped out by the
        config's `video_dropout` (drawn from torch's RNG, which the trainer seeds per step)."""
        phi, p = batch.phi, self.config.video_dropout
        if p > 0 and self.video_dim > 0:
            d = self.video_dim
            phi = torch.cat([nn.functional.dropout(phi[..., :d], p, True), phi[..., d:]], -1)
        out = model(phi) if batch.state is None else model(phi, batch.state)
        return lstm_stage_loss(out, batch.wrench, self.config.loss_alpha)

    @torch.no_grad()
    def evaluate(self, model: nn.Module) -> dict[str, Any]:
        """Normalized-scale metrics over whole held-out episodes, state carried throughout."""
        if not self._heldout:
            return {}
        was_training = model.training
        model.eval()
        preds, targets = [], []
        for arrays in self._heldout:
            phi = torch.from_numpy(_phi(arrays)).to(self.device)[None]  # (1, N, D)
            preds.append(model(phi)[0].cpu().numpy())  # (N, 6)
            targets.append(np.asarray(arrays["wrench"], np.float32))
        model.train(was_training)
        return summary(np.concatenate(targets), np.concatenate(preds))


def phi_position_per_m(normalizer: Normalizer, model: RCNNConfig) -> list[float]:
    """How far the three tool position columns of phi_tool move per metre the tool moves
    (`LSTMStage`'s `position_scale`): the normalizer's scale times the model's tool input
    scale."""
    return [v * model.tool_input_scale for v in normalizer.tool_position_per_m]


def stored_share_mask(indices: Sequence[int], share: float) -> npt.NDArray[np.bool_]:
    """Which of the windows `indices` start from their stored state: a fixed pseudo-random
    `share` of all window indices (Knuth's multiplicative hash), the same in every run."""
    if share >= 1.0:
        return np.ones(len(indices), bool)
    h = (np.asarray(indices, np.uint64) * np.uint64(2654435761)) % np.uint64(2**32)
    return h < np.uint64(int(share * 2**32))

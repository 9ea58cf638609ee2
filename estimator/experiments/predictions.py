"""Whole-episode predictions of trained models, batch-wise from the training caches.

`ModelRunner.predict` runs a model over one episode the way the streaming estimator does
(causal realtime frames, recurrent state carried from the first step to the last) but in one
batch: the space-time frames and CNN features come from the same per-episode caches training
used (`training.cached_features`), so every CNN sees each episode once however many LSTMs
read its features. The frame cache is float16, so the result differs from streaming
`estimator.update` by float16 rounding (`streaming_difference` measures it).

``mode="offline"`` gives the paper's offline preprocessing instead (whole-sequence mean,
frames t - k, t, t + k). Tool noise, for the robustness experiment, is added to the
normalized tool vector the LSTM (or ARMAX) reads, on the paper's tool data [P, s]; the
velocity inputs are then derived from the noisy positions (or, `velocity_smoothing`, from
smoothed ones).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from estimator.data.episode_file import Episode
from estimator.estimators.armax import ArmaxModel
from estimator.estimators.rcnn import LoadedRCNN, SignalScaling, load_rcnn
from estimator.evaluation.evaluate import EpisodePrediction, predict_streaming
from estimator.model_info import describe_model
from estimator.models.rcnn import tool_inputs
from estimator.observation import FloatArray
from estimator.registry import create
from estimator.training.features import Mode, cached_features, state_digest


class ModelRunner:
    """One trained model (an `estimator train` RCNN or ARMAX file) run over whole episodes.

    Args:
        path: The model (either file or their stem).
        cache_dir: Frame and feature cache (the one it was trained with, to reuse features).
        device: Torch device.
    """

    def __init__(
        self, path: str | os.PathLike[str], cache_dir: str | os.PathLike[str], device: str = "cpu"
    ) -> None:
        self.path = Path(path)
        self.cache_dir = Path(cache_dir)
        self.device = device
        self.info = describe_model(path)
        self.rcnn: LoadedRCNN | None = None
        self.armax: ArmaxModel | None = None
        self._digest = ""
        if self.info.kind == "armax":
            self.armax = ArmaxModel.load(path)
            self.scaling: SignalScaling = self.armax.scaling
        else:
            self.rcnn = load_rcnn(path)
            self.scaling = self.rcnn.scaling
            if self.rcnn.model.backbone is not None:
                self._digest = state_digest(self.rcnn.model.backbone)

    @property
    def uses_video(self) -> bool:
        """Whether the model reads camera frames."""
        return self.info.uses_video

    def features(self, episode: Episode, mode: Mode = "realtime") -> npt.NDArray[Any]:
        """phi_video of every frame of `episode`, (N, D), cached."""
        assert self.rcnn is not None and self.rcnn.model.backbone is not None
        return cached_features(
            self.cache_dir,
            episode.path,
            self.rcnn.model.backbone,
            self.rcnn.preprocess,
            self.rcnn.camera,
            mode,
            self.device,
            self._digest,
        )

    @torch.inference_mode()
    def predict(
        self,
        episode: Episode,
        mode: Mode = "realtime",
        tool_noise: npt.NDArray[np.float64] | None = None,
        velocity_smoothing: float | None = None,
    ) -> FloatArray:
        """Estimated wrench [N, N m], (N, 6), over the whole episode from a zero state.

        Args:
            episode: The episode.
            mode: Frame preprocessing ("realtime": causal; "offline": the paper's).
            tool_noise: Added to the normalized tool vector, (N, 8); None: none. The velocity
                inputs (`RCNNConfig.tool_velocity_gain`) are derived from the noisy
                positions, as the running estimator would derive them.
            velocity_smoothing: None: the velocity inputs are the model's own (differences
                of the positions). alpha in (0, 1]: differences of the positions smoothed by
                a causal exponential average with that weight (`smoothed_velocity`), a
                derivative that noise disturbs less.
        """
        tool = self.scaling.normalize_tool(episode.x_tool)
        if tool_noise is not None:
            tool = tool + tool_noise
        if self.armax is not None:
            return self.scaling.denormalize_wrench(self.armax.simulate(tool))
        assert self.rcnn is not None
        model = self.rcnn.model.to(self.device).eval()
        parts = []
        if model.config.uses_video:
            parts.append(np.asarray(self.features(episode, mode), np.float32))
        if model.config.uses_tool:
            phi_t = tool_inputs(tool, model.config)
            cfg = model.config
            if velocity_smoothing is not None and cfg.tool_velocity_gain > 0:
                v = smoothed_velocity(tool[:, :3], cfg.tool_velocity_gain, velocity_smoothing)
                phi_t[:, cfg.tool_dim : cfg.tool_dim + 3] = v * cfg.tool_input_scale
            parts.append(phi_t)
        phi = torch.from_numpy(np.concatenate(parts, axis=1)).to(self.device)[None]  # (1, N, D)
        y = model.recurrent(phi)[0].cpu().numpy().astype(np.float64)  # (N, 6) normalized
        return self.scaling.denormalize_wrench(y)


def episode_prediction(
    episode: Episode, estimate: FloatArray, scaling: SignalScaling
) -> EpisodePrediction:
    """Target and estimate of `episode`, normalized with `scaling` (one for every model)."""
    return EpisodePrediction(
        episode.meta.episode_id,
        episode.meta.task,
        episode.sim_time_s - episode.sim_time_s[0],
        episode.wrench,
        estimate,
        scaling.normalize_wrench(episode.wrench),
        scaling.normalize_wrench(estimate),
    )


#: The components of the normalized tool vector that carry the paper's tool data, [P, s]
#: (its experiments held the orientation fixed: X_tool = [x, y, z, s]); the noise experiment
#: disturbs these and leaves the shaft axis and roll alone.
PAPER_TOOL_COLUMNS = (0, 1, 2, 7)


def tool_noise(
    n_samples: int,
    sigma: float,
    seed: int,
    episode_index: int,
    dim: int = 8,
    columns: tuple[int, ...] = PAPER_TOOL_COLUMNS,
) -> npt.NDArray[np.float64]:
    """Gaussian noise N(0, sigma^2) on `columns` of the normalized tool data of one episode,
    (N, dim), zero elsewhere; the same for a (seed, sigma, episode) whichever model reads it."""
    rng = np.random.default_rng([seed, episode_index, round(sigma * 1e6)])
    out = np.zeros((n_samples, dim))
    out[:, list(columns)] = rng.normal(0.0, sigma, size=(n_samples, len(columns)))
    return out


def smoothed_velocity(
    positions: npt.ArrayLike, gain: float, alpha: float
) -> npt.NDArray[np.float32]:
    """gain x the causal first difference of `positions` (N, 3) after a causal exponential
    average p~_t = p~_{t-1} + alpha (p_t - p~_{t-1}) (p~_0 = p_0; the first difference 0).

    On white noise of std sigma the difference's std is alpha sigma sqrt(2 / (2 - alpha))
    against sqrt(2) sigma for the raw difference (0.27 sigma at alpha = 0.25, 5x less), at the
    price of a lag of about (1 - alpha) / alpha samples (3 at 0.25).
    """
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"alpha must lie in (0, 1], got {alpha}")
    p = np.asarray(positions, np.float64)
    smooth = np.empty_like(p)
    acc = p[0].copy() if len(p) else np.zeros(p.shape[1:])
    for t in range(len(p)):
        acc += alpha * (p[t] - acc)
        smooth[t] = acc
    v = np.zeros_like(p)
    v[1:] = gain * np.diff(smooth, axis=0)
    return v.astype(np.float32)


def streaming_difference(runner: ModelRunner, episode: Episode) -> float:
    """Max |batch - streaming| of `runner`'s model over `episode`, on the +/-5 scale.

    Streaming is the registered estimator's `update`, observation by observation.
    """
    estimator = create(runner.info.estimator, model=str(runner.path), device=runner.device)
    streamed = predict_streaming(estimator, episode, runner.uses_video)
    batch = runner.predict(episode)
    diff = runner.scaling.normalize_wrench(batch) - runner.scaling.normalize_wrench(streamed)
    return float(np.abs(diff).max())


def feature_variation(runner: ModelRunner, episodes: Sequence[Episode]) -> dict[str, Any]:
    """How much phi_video moves within an episode: per episode, the mean over the feature
    dimensions of their standard deviation over time; returned as the median and maximum over
    `episodes`, with the median of mean |phi|. A CNN that learnt nothing from the frames gives
    (nearly) constant features, so the LSTM can use only the tool data."""
    stds, sizes = [], []
    for e in episodes:
        f = np.asarray(runner.features(e), np.float64)  # (N, D)
        stds.append(float(f.std(axis=0).mean()))
        sizes.append(float(np.abs(f).mean()))
    return {
        "episodes": len(stds),
        "std_over_time_median": float(np.median(stds)) if stds else None,
        "std_over_time_max": float(np.max(stds)) if stds else None,
        "mean_abs_median": float(np.median(sizes)) if sizes else None,
    }

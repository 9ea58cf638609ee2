"""Training presets: the paper's hyper-parameters (tables 2 and 3) and reduced CPU budgets.

A preset turns (case, loss, backbone) into a `TrainingPlan`: the model architecture and the
hyper-parameters of both stages. Presets are a name registry (`PRESETS`):

- ``paper``: tables 2 and 3 exactly (RMSProp; CNN lr 1e-5, batch 50, dropout 0.5, alpha 0.8,
  eps 0.01, 100k iterations at 224 px; LSTM lr 0.0025, batch 512, T = 64, the iterations of
  table 3 for the case and loss), with peephole connections in the LSTM-CIFG (and a vanilla
  LSTM chosen instead; a GRU has none). Meant for a GPU host.
- ``cpu``: a budget for 2 CPU cores and ~40 episodes of ~10 s at 50 fps. The compact CNN at
  112 px trains in well under 40 min. VGG16 gets a *reduced* budget (96 px input instead of
  224, 300 x 16 frames instead of 100k x 50, at most 8 training and 4 held-out episodes): its
  plan, the saved model and every metrics file say "reduced". Peepholes off (`CPU_PEEPHOLE`).
- ``quick``: seconds, for tests and CI; the numbers mean nothing.

`TrainingPlan.fidelity` says how far a plan is from the paper: "paper" (the paper's networks
and budget), "reduced" (the paper's networks, smaller budget or input), "compact" (the compact
CNN, not the paper's VGG16).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from estimator.models.rcnn import BACKBONES, CASES, RCNNConfig
from estimator.models.recurrent import PAPER_TABLE3
from estimator.training.losses import CNN_STAGE, LOSS_A, LOSS_B
from robots.config import check_fields, field

#: LSTM-stage loss weights alpha by name (the paper's losses A and B).
LOSSES: dict[str, float] = {"A": LOSS_A.alpha, "B": LOSS_B.alpha}

#: Table 3, last row: LSTM iterations per case and loss [thousands].
PAPER_LSTM_ITERATIONS_K: dict[str, float] = {
    "I-A": 99.0, "II-A": 39.7, "III-A": 57.9, "I-B": 99.0, "II-B": 49.1, "III-B": 26.7,
}  # fmt: skip
#: Table 2: VGG16 fine-tuning iterations.
PAPER_CNN_ITERATIONS = 100_000
#: Readable names of the recurrent cells (`models.recurrent.CELLS`).
CELL_NAMES: dict[str, str] = {"cifg": "LSTM-CIFG", "lstm": "vanilla LSTM", "gru": "GRU"}


@dataclass(frozen=True)
class CNNStageConfig:
    """Stage 1: the CNN regresses the normalized wrench from single space-time frames."""

    learning_rate: float = field(gt=0.0)  # RMSProp step size lambda (paper: 1e-5)
    batch_frames: int = field(min=1)  # frames per optimizer step and process, M (paper: 50)
    # consecutive frames per clip; the GDL term differences within clips (so >= 2)
    clip_frames: int = field(min=2)
    # optimizer steps; exactly one of iterations and epochs
    iterations: int | None = field(None, min=1)
    epochs: float | None = field(None, gt=0.0)  # passes over the training frames
    loss_alpha: float = field(CNN_STAGE.alpha, min=0.0, max=1.0)  # weight of L_RMSE (paper: 0.8)
    # epsilon of rho(x) = ln(x^gamma + eps) (paper: 0.01)
    loss_eps: float = field(CNN_STAGE.eps, gt=0.0)
    # rho(x) = ln(x^gamma + eps) as the paper (True), or rho(x) = x as in its LSTM stage (False)
    loss_log_rho: bool = True
    # Training-time augmentation, one draw per clip (0 turns it off; the paper has none):
    # shift the frames by up to this many px in x and y (zero fill)
    augment_shift_px: int = field(0, min=0)
    augment_gain: float = field(0.0, min=0.0, lt=1.0)  # multiply the frames by [1 - g, 1 + g]
    rmsprop_decay: float = field(0.9, min=0.0, lt=1.0)  # RMSProp moving-average decay (TF's)
    rmsprop_eps: float = field(1e-8, gt=0.0)  # RMSProp denominator epsilon
    # clip the gradient's global norm; None: no clipping
    grad_clip_norm: float | None = field(None, gt=0.0)
    # held-out frames scored after each epoch (evenly spread clips)
    eval_max_frames: int = field(5000, min=1)
    # optimizer steps between checkpoints (also every epoch end)
    checkpoint_every: int = field(1000, min=1)

    def learning_rate_at(self, step: int, total: int) -> float:
        """Step size of optimizer step `step` of `total`: constant in stage 1."""
        return self.learning_rate

    def __post_init__(self) -> None:
        check_fields(self, "cnn")  # types and the bounds declared on the fields
        _check_budget(self, "cnn")
        if self.batch_frames % self.clip_frames:
            raise ValueError(
                f"cnn: batch_frames ({self.batch_frames}) must be a multiple of clip_frames "
                f"({self.clip_frames})"
            )

    @property
    def clips_per_batch(self) -> int:
        """Clips of `clip_frames` consecutive frames in one batch."""
        return self.batch_frames // self.clip_frames


@dataclass(frozen=True)
class LSTMStageConfig:
    """Stage 2: the recurrent net regresses the wrench from sequences of T feature vectors."""

    learning_rate: float = field(gt=0.0)  # RMSProp step size lambda (paper: 0.0025)
    # windows of T steps per optimizer step and process (paper: 512)
    batch_windows: int = field(min=1)
    loss_alpha: float = field(min=0.0, max=1.0)  # 0.75: loss A, 1.0: loss B
    window_stride: int = field(1, min=1)  # steps between the starts of training windows
    # optimizer steps; exactly one of iterations and epochs
    iterations: int | None = field(None, min=1)
    epochs: float | None = field(None, gt=0.0)  # passes over the training windows
    rmsprop_decay: float = field(0.9, min=0.0, lt=1.0)
    rmsprop_eps: float = field(1e-8, gt=0.0)
    grad_clip_norm: float | None = field(None, gt=0.0)
    checkpoint_every: int = field(1000, min=1)
    # Cosine annealing of the step size from learning_rate down to learning_rate * this over
    # the stage's steps; None keeps it constant (the paper gives no schedule).
    lr_final_fraction: float | None = field(None, min=0.0, max=1.0)
    # Dropout on phi_video at the recurrent net's input, in training only (inverted: kept
    # features are scaled by 1 / (1 - p)); 0 (the paper) feeds the features unchanged.
    video_dropout: float = field(
        0.0,
        min=0.0,
        lt=1.0,
        help="stage 2: dropout on the video features at the LSTM input, training only",
    )
    # Stored state: each training window starts from the state the net (as of the start of the
    # epoch, in eval mode) reaches at that step when run over the whole episode, instead of
    # from zeros, so the net learns to use a state carried over many windows, as it runs.
    stored_state: bool = field(
        False,
        help="stage 2: start each training window from the state the net reaches there over "
        "the whole episode (refreshed every epoch) instead of from zeros",
    )
    # With stored_state: the share of windows that start from their stored state (the others
    # from zeros, as without it), chosen by window index, the same in every run.
    stored_state_share: float = field(
        1.0,
        min=0.0,
        max=1.0,
        help="with --stored-state: the share of windows that start from their stored state, "
        "the others from zeros",
    )
    # Translation augmentation: in every epoch each training episode's tool position (the
    # three position columns of phi_tool; the velocity columns are differences and do not
    # move) gets one constant offset, uniform in +/- this per axis [m], as if tool and tissue
    # had moved together (the wrench does not change): where the tool is then does not say
    # where the tissue is. Its windows and stored states see the same moved episode. 0 (the
    # paper) leaves the positions as recorded.
    tool_position_jitter_m: float = field(
        0.0,
        min=0.0,
        lt=1.0,
        help="stage 2: in every epoch move each training episode's tool position by one "
        "offset, uniform in +/- M metres per axis, as if tool and tissue had moved together "
        "(`make model` uses 0.004 for the RCNN)",
    )

    def __post_init__(self) -> None:
        check_fields(self, "lstm")  # types and the bounds declared on the fields
        _check_budget(self, "lstm")

    def learning_rate_at(self, step: int, total: int) -> float:
        """Step size of optimizer step `step` (0-based) of `total`."""
        if self.lr_final_fraction is None or total <= 1:
            return self.learning_rate
        f = self.lr_final_fraction
        cosine = 0.5 * (1.0 + math.cos(math.pi * min(step, total - 1) / (total - 1)))
        return self.learning_rate * (f + (1.0 - f) * cosine)


def _check_budget(cfg: CNNStageConfig | LSTMStageConfig, stage: str) -> None:
    if (cfg.iterations is None) == (cfg.epochs is None):
        raise ValueError(f"{stage}: set exactly one of iterations and epochs")


def total_iterations(cfg: CNNStageConfig | LSTMStageConfig, iterations_per_epoch: int) -> int:
    """Optimizer steps of a stage whose epoch has `iterations_per_epoch` steps."""
    if cfg.iterations is not None:
        return cfg.iterations
    assert cfg.epochs is not None
    return max(1, math.ceil(cfg.epochs * iterations_per_epoch))


@dataclass(frozen=True)
class TrainingPlan:
    """Everything a preset decides: the architecture and both stages' hyper-parameters.

    Attributes:
        preset: Name in `PRESETS`.
        case: "I", "II" or "III".
        loss: "A" or "B" (LSTM stage).
        backbone: "vgg16" or "compact" (unused in case I).
        model: The RCNN architecture (normalization is filled in after fitting).
        cnn: Stage 1, None in case I (no video).
        lstm: Stage 2.
        fidelity: "paper", "reduced" or "compact" (see the module docstring).
        max_train_episodes: Use at most this many training episodes (None: all).
        max_heldout_episodes: Use at most this many held-out episodes (None: all).
    """

    preset: str
    case: str
    loss: str
    backbone: str
    model: RCNNConfig
    cnn: CNNStageConfig | None
    lstm: LSTMStageConfig
    fidelity: str
    max_train_episodes: int | None = None
    max_heldout_episodes: int | None = None

    @property
    def label(self) -> str:
        """One line saying what was trained and how it differs from the paper."""
        m, c, lstm = self.model, self.cnn, self.lstm
        run = f"case {self.case}-{self.loss}, preset {self.preset}"
        if m.cell != "cifg":
            run += f", {CELL_NAMES[m.cell]} cell instead of the paper's LSTM-CIFG"
        if m.tool_readout:
            run += ", with a head term linear in the tool data, not the paper's"
        budget = "" if lstm.iterations is None else f", LSTM {lstm.iterations} it"
        if c is None:
            return f"{CELL_NAMES[m.cell]} on tool data ({run}{budget})"
        cnn_budget = (
            f"{c.iterations} x {c.batch_frames} frames"
            if c.iterations is not None
            else f"{c.epochs:g} epochs x {c.batch_frames} frames"
        )
        if self.fidelity == "paper":
            return f"VGG16 {m.input_size_px} px as the paper ({run}; CNN {cnn_budget}{budget})"
        if self.fidelity == "reduced":
            limits = (
                ""
                if self.max_train_episodes is None
                else (f", <= {self.max_train_episodes} training episodes")
            )
            return (
                f"REDUCED VGG16 ({run}): {m.input_size_px} px input (paper 224), CNN "
                f"{cnn_budget} (paper {PAPER_CNN_ITERATIONS} x 50){limits}"
            )
        return f"compact CNN {m.input_size_px} px, not the paper's VGG16 ({run}; CNN {cnn_budget})"

    def with_budget(
        self,
        cnn_epochs: float | None = None,
        cnn_iterations: int | None = None,
        lstm_epochs: float | None = None,
        lstm_iterations: int | None = None,
    ) -> TrainingPlan:
        """This plan with stage budgets replaced where given (epochs or iterations)."""
        cnn, lstm = self.cnn, self.lstm
        if cnn is not None and (cnn_epochs is not None or cnn_iterations is not None):
            cnn = dataclasses.replace(cnn, epochs=cnn_epochs, iterations=cnn_iterations)
        if lstm_epochs is not None or lstm_iterations is not None:
            lstm = dataclasses.replace(lstm, epochs=lstm_epochs, iterations=lstm_iterations)
        return dataclasses.replace(self, cnn=cnn, lstm=lstm)

    def with_stored_state(self, on: bool, share: float | None = None) -> TrainingPlan:
        """This plan with stage 2's stored state on or off (`LSTMStageConfig.stored_state`),
        and the share of windows using it (None: unchanged)."""
        lstm = dataclasses.replace(self.lstm, stored_state=on)
        if share is not None:
            lstm = dataclasses.replace(lstm, stored_state_share=share)
        return dataclasses.replace(self, lstm=lstm)

    def with_tool_position_jitter(self, metres: float) -> TrainingPlan:
        """This plan with stage 2's translation augmentation (`LSTMStageConfig.
        tool_position_jitter_m`)."""
        lstm = dataclasses.replace(self.lstm, tool_position_jitter_m=metres)
        return dataclasses.replace(self, lstm=lstm)

    def with_video_dropout(self, p: float) -> TrainingPlan:
        """This plan with stage 2's dropout on phi_video (`LSTMStageConfig.video_dropout`)."""
        return dataclasses.replace(self, lstm=dataclasses.replace(self.lstm, video_dropout=p))

    def with_time_steps(self, steps: int) -> TrainingPlan:
        """This plan with stage 2's window length T (`RCNNConfig.time_steps`; the paper's 64).
        Only training sees it: the model runs any length and the estimator a whole episode."""
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 2:
            raise ValueError(f"time steps: must be an integer of at least 2, got {steps!r}")
        return dataclasses.replace(self, model=dataclasses.replace(self.model, time_steps=steps))

    def with_tool_readout(self, on: bool) -> TrainingPlan:
        """This plan with (or without) the input-linear head term on phi_tool
        (`RCNNConfig.tool_readout`); refused for case II, which has no tool data."""
        return dataclasses.replace(self, model=dataclasses.replace(self.model, tool_readout=on))

    def with_cell(self, cell: str) -> TrainingPlan:
        """This plan with another recurrent cell ("cifg", "lstm", "gru"; `models.CELLS`). The
        LSTM-CIFG and the vanilla LSTM keep the plan's peepholes, so a comparison of the two
        differs in the cell only; the GRU has none (`RCNNConfig.peephole` off)."""
        peephole = self.model.peephole and cell != "gru"
        model = dataclasses.replace(self.model, cell=cell, peephole=peephole)
        return dataclasses.replace(self, model=model)

    def with_peephole(self, on: bool) -> TrainingPlan:
        """This plan with (or without) peephole connections (`RCNNConfig.peephole`); refused
        for the GRU cell, which has none."""
        return dataclasses.replace(self, model=dataclasses.replace(self.model, peephole=on))

    def with_episode_limits(
        self, max_train: int | None = None, max_heldout: int | None = None
    ) -> TrainingPlan:
        """This plan using at most these many training / held-out episodes, where given."""
        return dataclasses.replace(
            self,
            max_train_episodes=self.max_train_episodes if max_train is None else max_train,
            max_heldout_episodes=self.max_heldout_episodes if max_heldout is None else max_heldout,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (stored with the run and the model), with the label."""
        out = dataclasses.asdict(self)
        out["model"] = self.model.to_dict()
        out["label"] = self.label
        return out


def _paper_lstm(case: str, loss: str) -> LSTMStageConfig:
    return LSTMStageConfig(
        learning_rate=0.0025,
        batch_windows=512,
        loss_alpha=LOSSES[loss],
        window_stride=1,
        iterations=round(PAPER_LSTM_ITERATIONS_K[f"{case}-{loss}"] * 1000),
    )


def _paper(case: str, loss: str, backbone: str) -> TrainingPlan:
    model = RCNNConfig.paper(case, backbone)
    cnn = None
    if model.uses_video:
        cnn = CNNStageConfig(
            learning_rate=1e-5,
            batch_frames=50,
            clip_frames=50,
            iterations=PAPER_CNN_ITERATIONS,
            eval_max_frames=10_000,
        )
    fidelity = "compact" if model.uses_video and backbone == "compact" else "paper"
    return TrainingPlan(
        "paper", case, loss, backbone, model, cnn, _paper_lstm(case, loss), fidelity
    )


def _recurrent_table3(case: str) -> dict[str, Any]:
    rec = PAPER_TABLE3[case]
    return {"hidden": rec.hidden, "layers": rec.layers, "dropout": rec.dropout}


#: Stage 2's step size falls by a cosine to this share of its start in the video cases (II,
#: III) of `cpu` and `quick`: with a constant one the RCNN's held-out mean PCC swung by up to
#: 0.28 from one epoch to the next over the last 20 of 40. The tool-only LSTM (case I) and
#: the paper preset keep a constant step: with the cosine, case I's held-out mean PCC after
#: 40 epochs was 0.62 instead of 0.83 (docs/results/training_log.md).
CPU_LR_FINAL_FRACTION = 0.05
#: `RCNNConfig.peephole` of the cpu plans (the paper's LSTM: True). Off, as in every model the
#: cpu preset has trained so far, the shipped ones included; whether they help here is still to
#: be measured (`estimator train --peephole` against without, same data and seed:
#: docs/training.md).
CPU_PEEPHOLE = False


def _cpu_vgg16(case: str, loss: str) -> TrainingPlan:
    """A reduced VGG16: the paper's network at 96 px, a few hundred steps on few episodes."""
    model = dataclasses.replace(
        RCNNConfig.paper(case, "vgg16"), input_size_px=96, peephole=CPU_PEEPHOLE
    )
    cnn = CNNStageConfig(
        learning_rate=1e-5,
        batch_frames=16,
        clip_frames=8,
        iterations=300,
        eval_max_frames=200,
        checkpoint_every=50,
    )
    lstm = LSTMStageConfig(
        learning_rate=1e-3,
        batch_windows=32,
        loss_alpha=LOSSES[loss],
        window_stride=8,
        epochs=30,
        grad_clip_norm=5.0,
        checkpoint_every=100,
        lr_final_fraction=CPU_LR_FINAL_FRACTION,
    )
    return TrainingPlan("cpu", case, loss, "vgg16", model, cnn, lstm, "reduced", 8, 4)


#: `RCNNConfig.tool_velocity_gain` of the cpu compact plans: a tip moving 7.5 mm/s (a drag)
#: gives velocity inputs of ~0.15 at 50 fps with positions normalized to +/-1 over ~4 cm.
TOOL_VELOCITY_GAIN = 20.0
#: Recurrent dropout of the cpu compact case I plan (the paper's table 3: 0.75). The video
#: cases (II, III) keep table 3's 0.25: on 80 out-of-range test episodes it followed the
#: lateral forces better than 0.1 did (docs/results/training_log.md, "Recurrent dropout").
CPU_TOOL_ONLY_DROPOUT = 0.1
#: `RCNNConfig.tool_input_scale` of the cpu compact case III plan. With 1, the LSTM on 256
#: video features and 11 tool inputs reached held-out pull Fx / Fy PCC of only 0.65 / 0.66
#: (tool-lstm: 0.91 / 0.90 on the same episodes); with 4, 0.88 / 0.88
#: (docs/results/training_log.md).
CPU_TOOL_INPUT_SCALE = 4.0


def _cpu(case: str, loss: str, backbone: str) -> TrainingPlan:
    uses_video = CASES[case][0]
    if uses_video and backbone == "vgg16":
        return _cpu_vgg16(case, loss)
    rec = _recurrent_table3(case)
    # Velocity inputs (departure from the paper's phi_tool, docs/results/training_log.md): the
    # LSTM did not learn the drag forces from positions that move ~0.01 normalized units per step.
    # Case I: recurrent dropout 0.1 instead of table 3's 0.75, with which the tool-only
    # LSTM's held-out mean PCC stayed at 0.20 (0.54 with 0.1), docs/results/training_log.md.
    if not uses_video:
        rec["dropout"] = CPU_TOOL_ONLY_DROPOUT
    model = RCNNConfig(
        backbone="compact",
        case=case,
        input_size_px=112,
        feature_dim=256,
        tool_velocity_gain=TOOL_VELOCITY_GAIN,
        # only where tool data sits beside video; case I has nothing to balance it against
        tool_input_scale=CPU_TOOL_INPUT_SCALE if case == "III" else 1.0,
        peephole=CPU_PEEPHOLE,
        **rec,
    )
    cnn: CNNStageConfig | None = None
    if uses_video:
        # Departures from the paper's stage 1, measured in docs/results/training_log.md:
        # rho(x) = x (with
        # ln(x^2 + eps) the CNN fits the contact-free majority of frames and learns nothing
        # of contact), clips of 2 frames (16 per batch: batch norm sees 16 moments, not 4)
        # and shift/gain augmentation (a few hundred episodes from four viewpoints).
        cnn = CNNStageConfig(
            learning_rate=3e-4,  # 1e-3 killed every ReLU of the feature layer in epoch 0
            batch_frames=32,
            clip_frames=2,
            # held-out Fz PCC 0.71 after 4, 0.77 after 8 in one run (docs/results/training_log.md)
            epochs=8,
            eval_max_frames=2000,
            checkpoint_every=500,
            loss_log_rho=False,
            augment_shift_px=8,
            augment_gain=0.2,
            grad_clip_norm=5.0,
        )
    lstm = LSTMStageConfig(
        learning_rate=1e-3,
        batch_windows=64,
        loss_alpha=LOSSES[loss],
        window_stride=8,
        epochs=40,
        grad_clip_norm=5.0,
        checkpoint_every=200,
        lr_final_fraction=CPU_LR_FINAL_FRACTION if uses_video else None,
    )
    fidelity = "compact" if uses_video else "reduced"
    return TrainingPlan("cpu", case, loss, backbone, model, cnn, lstm, fidelity)


def _quick(case: str, loss: str, backbone: str) -> TrainingPlan:
    uses_video = CASES[case][0]
    vgg = uses_video and backbone == "vgg16"
    rec = _recurrent_table3(case)
    rec["hidden"] = 16
    if vgg:
        model = dataclasses.replace(
            RCNNConfig.paper(case, "vgg16"),
            input_size_px=32,
            time_steps=32,
            peephole=False,
            **rec,
        )
    else:
        model = RCNNConfig(
            backbone="compact", case=case, input_size_px=32, feature_dim=32, time_steps=32, **rec
        )
    cnn = None
    if uses_video:
        cnn = CNNStageConfig(
            learning_rate=1e-3,
            batch_frames=4 if vgg else 32,
            clip_frames=4 if vgg else 8,
            iterations=2 if vgg else None,
            epochs=None if vgg else 2,
            eval_max_frames=64,
            checkpoint_every=10,
        )
    lstm = LSTMStageConfig(
        learning_rate=3e-3,
        batch_windows=8,
        loss_alpha=LOSSES[loss],
        window_stride=8,
        epochs=2,
        grad_clip_norm=5.0,
        checkpoint_every=10,
        lr_final_fraction=CPU_LR_FINAL_FRACTION if uses_video else None,
    )
    fidelity = "reduced" if vgg or not uses_video else "compact"
    limits = (2, 1) if vgg else (None, None)
    return TrainingPlan("quick", case, loss, backbone, model, cnn, lstm, fidelity, *limits)


#: Preset name -> (case, loss, backbone) -> plan.
PRESETS: dict[str, Callable[[str, str, str], TrainingPlan]] = {
    "paper": _paper,
    "cpu": _cpu,
    "quick": _quick,
}


def resolve_plan(
    preset: str, case: str, loss: str = "A", backbone: str = "compact"
) -> TrainingPlan:
    """The plan of `preset` for a case, loss and backbone.

    Raises:
        ValueError: An unknown preset, case, loss or backbone (the message lists the choices).
    """
    if preset not in PRESETS:
        raise ValueError(f"preset: unknown {preset!r}; choose from {sorted(PRESETS)}")
    if case not in CASES:
        raise ValueError(f"case: unknown {case!r}; choose from {sorted(CASES)}")
    if loss not in LOSSES:
        raise ValueError(f"loss: unknown {loss!r}; choose from {sorted(LOSSES)}")
    if backbone not in BACKBONES:
        raise ValueError(f"backbone: unknown {backbone!r}; choose from {sorted(BACKBONES)}")
    return PRESETS[preset](case, loss, backbone)

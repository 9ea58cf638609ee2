"""How a trained model's plan departs from the paper's method, each departure with its reason.

`departures(plan)` compares a stored training plan (`TrainingPlan.to_dict()`, as a model's JSON
and results.json keep it) with the paper's plan for the same case and loss (the `paper`
preset: tables 2 and 3, VGG16 for the video cases), field by field, and adds the departures
that even the `paper` preset makes (`PAPER_PRESET_DEPARTURES`). Bookkeeping (checkpoint and
evaluation intervals) is not a departure. The reasons are one line each; the measurements
behind them are in docs/training.md and docs/results/training_log.md.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

from estimator.training.presets import resolve_plan


class Departure(NamedTuple):
    """One field of a plan that is not the paper's."""

    field: str  # dotted: model.dropout, cnn.learning_rate, ...
    ours: Any
    paper: Any
    reason: str


#: Why each field may differ from the paper (the `cpu` preset's choices and the options).
REASONS: dict[str, str] = {
    "model.backbone": "a compact CNN: VGG16 neither trains nor runs at 50 fps on 2 CPU cores",
    "model.input_size_px": "a smaller input for the CPU budget",
    "model.feature_dim": "the compact CNN's feature width (VGG16's FC7 has 4096)",
    "model.hidden": "a smaller recurrent net for the budget",
    "model.dropout": "case I: with table 3's 0.75 the tool-only LSTM's held-out mean PCC stayed "
    "at 0.20 (0.54 with 0.1)",
    "model.cell": "the cell comparison of section 5.3",
    "model.peephole": "peepholes off (the cpu and quick presets' choice, or --no-peephole): "
    "with them, tool-lstm I-A gained nothing on Fx and Fz (PCC -0.007, -0.003; docs/training.md)",
    "model.time_steps": "a shorter or longer training window (--time-steps)",
    "model.tool_velocity_gain": "velocity inputs, gain x dP of the normalized tip position: the "
    "LSTM did not learn the drag forces from positions that move ~0.01 units per step",
    "model.tool_input_scale": "phi_tool scaled up in case III: 11 tool inputs beside 256 video "
    "features got too small a share of the first layer and the lateral pull forces were lost",
    "model.tool_readout": "a head term linear in the tool data (--tool-readout), not the paper's",
    "cnn.learning_rate": "a larger step for the short CPU budget (1e-3 killed every ReLU of the "
    "compact CNN's feature layer in epoch 0)",
    "cnn.batch_frames": "smaller batches on CPU",
    "cnn.clip_frames": "shorter clips of consecutive frames (the GDL term differences within "
    "them), so batch norm sees more moments per batch",
    "cnn.iterations": "the CPU budget (the paper: 100k steps on a GPU)",
    "cnn.epochs": "the CPU budget, in epochs (the paper: 100k steps on a GPU)",
    "cnn.loss_log_rho": "rho(x) = x: with ln(x^2 + eps) the CNN fit the contact-free majority "
    "of frames and learnt nothing of contact",
    "cnn.augment_shift_px": "shift augmentation: a few hundred episodes from a few viewpoints",
    "cnn.augment_gain": "gain augmentation: the same",
    "cnn.grad_clip_norm": "gradient clipping for the larger step size",
    "lstm.learning_rate": "a step for the smaller batches",
    "lstm.batch_windows": "smaller batches on CPU",
    "lstm.window_stride": "every n-th window start only: neighbouring windows are near-duplicates",
    "lstm.iterations": "the CPU budget",
    "lstm.epochs": "the CPU budget, in epochs",
    "lstm.grad_clip_norm": "gradient clipping",
    "lstm.lr_final_fraction": "cosine decay of the step (video cases): with a constant one the "
    "held-out mean PCC swung by 0.28 from one epoch to the next",
    "lstm.video_dropout": "dropout on the video features at the LSTM input (--video-dropout)",
    "lstm.stored_state": "windows start from the state carried over the episode (--stored-state)",
    "lstm.stored_state_share": "the share of windows that do",
    "lstm.tool_position_jitter_m": "translation augmentation of the tool positions",
    "max_train_episodes": "a reduced budget: at most this many training episodes",
    "max_heldout_episodes": "a reduced budget: at most this many held-out episodes",
}

#: What the paper did that even the `paper` preset does not: field -> (the paper's, reason).
PAPER_PRESET_DEPARTURES: dict[str, tuple[Any, str]] = {
    "model.tool_dim": (
        4,
        "the full 8-D X_tool [P, Lambda, theta, s], the paper's general case (its experiments, "
        "with the orientation fixed, used [P, s] in R^4)",
    ),
}

#: Plan fields that are bookkeeping, not method.
BOOKKEEPING = {
    "cnn.eval_max_frames",
    "cnn.checkpoint_every",
    "lstm.checkpoint_every",
    "model.normalization",
}


#: Fields of the CNN, which a tool-only model (case I) does not have.
VIDEO_ONLY = {
    "model.backbone",
    "model.input_size_px",
    "model.in_channels",
    "model.feature_dim",
    "model.cnn_dropout",
    "model.cnn_pool_size",
}


def _flat(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flat(v, f"{key}."))
        else:
            out[key] = v
    return out


def paper_plan(case: str, loss: str) -> dict[str, Any]:
    """The paper's plan for `case` and `loss` (VGG16 for the video cases), as a dict."""
    backbone = "compact" if case == "I" else "vgg16"
    return resolve_plan("paper", case, loss, backbone).to_dict()


def departures(plan: Mapping[str, Any]) -> list[Departure]:
    """Every way `plan` (a stored `TrainingPlan.to_dict()`) departs from the paper's plan for
    its case and loss, in a fixed order (model, stage 1, stage 2, episodes)."""
    ours = _flat({k: plan.get(k) for k in ("model", "cnn", "lstm") if plan.get(k)})
    ours.update({k: plan.get(k) for k in ("max_train_episodes", "max_heldout_episodes")})
    paper = paper_plan(str(plan["case"]), str(plan["loss"]))
    ref = _flat({k: paper.get(k) for k in ("model", "cnn", "lstm") if paper.get(k)})
    ref.update({k: paper.get(k) for k in ("max_train_episodes", "max_heldout_episodes")})
    # the budget is one departure per stage: epochs stand in for the paper's iterations
    for stage in ("cnn", "lstm"):
        if ours.get(f"{stage}.epochs") is not None and ref.get(f"{stage}.iterations"):
            ours.pop(f"{stage}.iterations", None)
            ref[f"{stage}.epochs"] = f"{ref.pop(f'{stage}.iterations')} it"
    video_only = set() if plan["case"] != "I" else VIDEO_ONLY  # case I has no CNN
    out: list[Departure] = []
    for key in sorted(set(ours) | set(ref), key=_order):
        if key in BOOKKEEPING or key in video_only or key.endswith(".case"):
            continue
        if key not in ours and not key.startswith("max_"):
            continue  # a stored plan leaves out the options that were off (the paper's)
        if key == "model.peephole" and ours.get("model.cell") == "gru":
            continue  # the GRU has no peepholes; its cell is the departure
        a, b = ours.get(key), ref.get(key)
        if a == b:
            continue
        out.append(Departure(key, a, b, REASONS.get(key, "")))
    for key, (paper_value, reason) in PAPER_PRESET_DEPARTURES.items():
        if key in ours and ours[key] != paper_value:
            out.append(Departure(key, ours[key], paper_value, reason))
    return sorted(out, key=lambda d: _order(d.field))


def _order(key: str) -> tuple[int, str]:
    head = key.split(".")[0]
    return ({"model": 0, "cnn": 1, "lstm": 2}.get(head, 3), key)


def departure_text(d: Departure) -> str:
    """`field ours (paper: x): reason`, one line."""
    reason = f": {d.reason}" if d.reason else ""
    return f"`{d.field}` {_v(d.ours)} (paper {_v(d.paper)}){reason}"


def _v(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    return "none" if v is None else str(v)

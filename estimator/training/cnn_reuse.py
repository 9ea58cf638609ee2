"""Reusing a trained stage-1 CNN: cases II and III (and their losses) share one stage 1.

The paper fine-tunes VGG16 once and trains only the LSTM per case and loss (§5.1).
`read_cnn_source` reads what a CNN was trained on from either file that holds one:

- a model written by `estimator train` (case II or III): its JSON meta;
- the stage-1 checkpoint of a run, ``<out>.run/cnn.*``: the run's ``plan.json`` and
  ``cnn_state.json`` (refused until stage 1 has finished).

`check_reusable` refuses a CNN that would not fit the run or would leak its held-out data:
other architecture or preprocessing, or, on the same data directory, held-out episodes that
were training episodes of the CNN.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, NamedTuple

from estimator.checkpoint import read_model_header
from estimator.exceptions import ModelFileError
from estimator.json_file import read_json_object
from estimator.model_info import checkpoint_files, parse_frame_size
from estimator.models.rcnn import RCNNConfig
from estimator.preprocessing import PreprocessConfig

#: RCNNConfig fields that make up the CNN (they must match to reuse it).
CNN_FIELDS = (
    "backbone",
    "input_size_px",
    "in_channels",
    "feature_dim",
    "cnn_dropout",
    "cnn_pool_size",
)
_LISTED = 4  # episodes named in an error message before "..."


class CNNSource(NamedTuple):
    """A trained CNN and what it was trained on.

    Attributes:
        path: The file given.
        cnn: Its architecture, the `CNN_FIELDS` of an `RCNNConfig`.
        preprocessing: `PreprocessConfig.to_dict()` of its frames.
        training_preprocessing: "offline" or "realtime" frames.
        data: The run's data record ({"dir", "train", "heldout", ...}).
        plan: The run's resolved plan (`TrainingPlan.to_dict()`).
        history: Stage-1 records, one per epoch.
        frame_size: (width, height) [px] of the frames its CNN learnt from (None: not
            recorded, as in models trained before it was and in run checkpoints).
    """

    path: Path
    cnn: dict[str, Any]
    preprocessing: dict[str, Any]
    training_preprocessing: str
    data: dict[str, Any]
    plan: dict[str, Any]
    history: list[dict[str, Any]]
    frame_size: tuple[int, int] | None = None


def _json(path: Path) -> dict[str, Any]:
    return read_json_object(path, ModelFileError)


def read_cnn_source(path: str | os.PathLike[str]) -> CNNSource:
    """What the CNN in `path` (a case II/III model or a run's ``cnn`` checkpoint) learnt from.

    Raises:
        ModelFileError: Missing or unreadable files, a model without a CNN, a bare CNN
            checkpoint outside its run directory, or a stage 1 that has not finished.
    """
    p = Path(path)
    files = checkpoint_files(p)
    header = read_model_header(files.config)
    meta = header.get("meta") or {}
    if header.get("model_type") == "rcnn":
        config = header.get("config") or {}
        if config.get("case") not in ("II", "III"):
            raise ModelFileError(f"{files.config}: a case {config.get('case')} model has no CNN")
        training = meta.get("training") or {}
        return CNNSource(
            path=p,
            cnn={k: config.get(k, getattr(RCNNConfig, k, None)) for k in CNN_FIELDS},
            preprocessing=dict(meta.get("preprocessing") or {}),
            training_preprocessing=str(training.get("preprocessing") or "offline"),
            data=dict(meta.get("data") or {}),
            plan=dict(training.get("plan") or {}),
            history=list((training.get("history") or {}).get("cnn", [])),
            frame_size=parse_frame_size(meta.get("frame_size")),
        )
    run_dir = files.config.parent
    plan_file = run_dir / "plan.json"
    state_file = run_dir / f"{files.config.stem}_state.json"
    if not plan_file.is_file() or not state_file.is_file():
        raise ModelFileError(
            f"{files.config}: a bare {header.get('model_type')} checkpoint outside a training "
            f"run ({plan_file.name} or {state_file.name} missing); pass the trained model instead"
        )
    record = _json(plan_file)
    state = _json(state_file)
    counters = state.get("counters") or {}
    if not counters.get("finished"):
        raise ModelFileError(
            f"{files.config}: stage 1 of {run_dir} has not finished (step "
            f"{counters.get('iteration')} of {counters.get('total_iterations')})"
        )
    plan = dict(record.get("plan") or {})
    model = plan.get("model") or {}
    return CNNSource(
        path=p,
        cnn={k: model.get(k) for k in CNN_FIELDS},
        preprocessing=dict(record.get("preprocessing") or {}),
        training_preprocessing=str(record.get("training_preprocessing") or "offline"),
        data=dict(record.get("data") or {}),
        plan=plan,
        history=list((state.get("meta") or {}).get("history", [])),
    )


def _differences(ours: Any, theirs: Any, prefix: str = "") -> list[str]:
    """ "key: ours vs theirs" for every leaf that differs; "absent" where a side lacks it (a
    model saved by code that did not know the setting yet)."""
    if isinstance(ours, dict) and isinstance(theirs, dict):
        out: list[str] = []
        for k in sorted(set(ours) | set(theirs)):
            missing = "absent"
            a, b = ours.get(k, missing), theirs.get(k, missing)
            out += _differences(a, b, f"{prefix}{k}.") if a != b else []
        return out
    return [f"{prefix.rstrip('.')}: {ours!r} here, {theirs!r} there"]


def _listed(names: list[str]) -> str:
    more = ", ..." if len(names) > _LISTED else ""
    return ", ".join(names[:_LISTED]) + more


def check_reusable(
    source: CNNSource,
    model: RCNNConfig,
    preprocess: PreprocessConfig,
    mode: str,
    data: dict[str, Any],
    frame_size: tuple[int, int] | None = None,
) -> None:
    """Refuse a CNN that does not fit this run, or whose training episodes it holds out.

    Args:
        source: The CNN to reuse.
        model: This run's architecture.
        preprocess: This run's preprocessing.
        mode: This run's training preprocessing ("offline", "realtime").
        data: This run's data record (`PreparedData.describe`).
        frame_size: (width, height) [px] of this run's frames (None: not checked).

    Raises:
        ValueError: Naming every mismatch (and the held-out episodes to use instead).
    """
    problems = []
    ours = {k: getattr(model, k) for k in CNN_FIELDS}
    differ = [k for k in CNN_FIELDS if source.cnn.get(k) != ours[k]]
    if differ:
        problems.append(
            "other CNN ("
            + ", ".join(f"{k} {source.cnn.get(k)!r} vs {ours[k]!r}" for k in differ)
            + ")"
        )
    differences = _differences(preprocess.to_dict(), source.preprocessing)
    if differences:
        problems.append(f"other preprocessing ({'; '.join(differences)})")
    if source.training_preprocessing != mode:
        problems.append(
            f"its CNN learnt from {source.training_preprocessing} frames, this run from {mode}"
        )
    if source.frame_size and frame_size and tuple(source.frame_size) != tuple(frame_size):
        (w0, h0), (w1, h1) = source.frame_size, frame_size
        problems.append(f"its CNN learnt from {w0}x{h0} frames, this data has {w1}x{h1}")
    same_dir = source.data.get("dir") and source.data.get("dir") == data.get("dir")
    leaked = sorted(set(data.get("heldout", [])) & set(source.data.get("train", [])))
    if same_dir and leaked:
        theirs_held = ",".join(source.data.get("heldout", []))
        problems.append(
            f"held-out episodes {_listed(leaked)} were training episodes of its CNN; hold out "
            f"its held-out episodes instead (--test-episodes {theirs_held})"
        )
    if problems:
        raise ValueError(f"{source.path}: cannot reuse its CNN: " + "; ".join(problems))

"""Model and training-state files: safetensors tensors next to a JSON that rebuilds the rest.

A model is saved as ``<name>.safetensors`` (its state dict) and ``<name>.json``::

    {"format": "haptic-rcnn-teleop/model", "format_version": 1, "model_type": "rcnn",
     "config": {...}, "tensors": {"recurrent.head.weight": {"shape": [6, 256],
     "dtype": "float32"}, ...}, "meta": {...}, "software": {"torch": "2.13.0"}}

The config is what the model class's ``from_config`` takes, so `load_model` needs no code from
the run that trained it. Pickle-based files (``.pt``, ``.pth``, ...) are refused: loading them
can execute arbitrary code. A training state (optimizer tensors + JSON step counters) uses the
same two-file layout with its own format name, so resumed training reads no pickles either.
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, NamedTuple, Protocol, cast

import safetensors
import safetensors.torch
import torch
from torch import Tensor, nn

from estimator.atomic import atomic_write
from estimator.exceptions import ModelFileError
from estimator.json_file import read_json_object
from estimator.model_info import MODEL_FORMAT, CheckpointFiles, checkpoint_files
from estimator.models.compact import CompactCNN
from estimator.models.rcnn import RCNN
from estimator.models.recurrent import RecurrentRegressor
from estimator.models.vgg16 import VGG16Regressor
from estimator.stop_signals import signals_deferred

TRAINING_FORMAT = "haptic-rcnn-teleop/training-state"
FORMAT_VERSION = 1
_MAX_LISTED = 4  # names quoted in an error before "..."


class ModelType(NamedTuple):
    """A model class that checkpoints can hold.

    Attributes:
        cls: The nn.Module subclass (matched exactly when saving).
        build: Rebuilds it from the JSON config (the class's ``from_config``).
    """

    cls: type[nn.Module]
    build: Callable[[Mapping[str, Any]], nn.Module]


#: Model types by the name stored in the JSON's "model_type".
MODEL_TYPES: dict[str, ModelType] = {
    "rcnn": ModelType(RCNN, RCNN.from_config),
    "vgg16": ModelType(VGG16Regressor, VGG16Regressor.from_config),
    "compact_cnn": ModelType(CompactCNN, CompactCNN.from_config),
    "recurrent": ModelType(RecurrentRegressor, RecurrentRegressor.from_config),
}


class _Configurable(Protocol):
    def config_dict(self) -> dict[str, Any]: ...


class LoadedModel(NamedTuple):
    """A model rebuilt from its files, in eval mode.

    Attributes:
        model: The model, on the CPU.
        config: The config it was built from (for `RCNN`, `RCNNConfig.to_dict()` output).
    """

    model: nn.Module
    config: dict[str, Any]


class TrainingState(NamedTuple):
    """What `load_training_state` returns besides filling the optimizer.

    Attributes:
        counters: Step counters saved with it (e.g. {"step": 1200, "epoch": 3}).
        meta: The extra JSON metadata saved with it.
    """

    counters: dict[str, int | float]
    meta: dict[str, Any]


def missing_file(given: str | os.PathLike[str], expected: Path) -> ModelFileError:
    """The error for a model file `expected` (derived from the path `given`) that is not
    there; it says so when `given` is itself a file, which is then not a model file."""
    g = Path(given)
    if g.is_file() and g != expected:
        return ModelFileError(
            f"{g}: not a model file (a model is <name>.json, with <name>.safetensors for a "
            f"network; looked for {expected}, which does not exist)"
        )
    return ModelFileError(f"{expected}: file not found")


def _mismatch(missing: list[str], extra: list[str], extra_word: str) -> str:
    """ "missing a, b; unexpected c" with the empty halves left out."""
    parts = [f"missing {_listed(missing)}"] if missing else []
    parts += [f"{extra_word} {_listed(extra)}"] if extra else []
    return "; ".join(parts)


def _listed(names: list[str]) -> str:
    more = "..." if len(names) > _MAX_LISTED else ""
    return ", ".join(names[:_MAX_LISTED]) + more


def _write_pair(
    files: CheckpointFiles, tensors: dict[str, Tensor], header: dict[str, Any], fmt: str
) -> None:
    files.tensors.parent.mkdir(parents=True, exist_ok=True)
    seen: set[int] = set()
    flat: dict[str, Tensor] = {}
    for name, t in tensors.items():
        t = t.detach().cpu().contiguous()
        ptr = t.untyped_storage().data_ptr()
        flat[name] = t.clone() if ptr in seen and t.numel() else t  # safetensors refuses aliases
        seen.add(ptr)
    header = {"format": fmt, "format_version": FORMAT_VERSION, **header}
    header["tensors"] = {
        k: {"shape": list(v.shape), "dtype": str(v.dtype).removeprefix("torch.")}
        for k, v in flat.items()
    }
    header["software"] = {"torch": torch.__version__, "safetensors": safetensors.__version__}
    # One token in both files: a pair torn by a crash between the two writes (SIGKILL, power)
    # is recognized when read instead of loading tensors of one save with the JSON of another.
    token = uuid.uuid4().hex
    header["pair"] = token
    text = json.dumps(header, indent=2, sort_keys=False)  # raises TypeError if not JSON-able
    file_meta = {"format": fmt, "format_version": str(FORMAT_VERSION), "pair": token}
    with signals_deferred():
        atomic_write(files.tensors, lambda p: safetensors.torch.save_file(flat, p, file_meta))
        atomic_write(files.config, lambda p: p.write_text(text + "\n"))


def _read_pair(
    path: str | Path, fmt: str
) -> tuple[CheckpointFiles, dict[str, Any], dict[str, Tensor]]:
    files = checkpoint_files(path)
    for f in files:
        if not f.is_file():
            raise missing_file(path, f)
    header = read_json_object(files.config, ModelFileError)
    if header.get("format") != fmt:
        raise ModelFileError(
            f"{files.config}: format is {header.get('format')!r}, expected {fmt!r}"
        )
    if header.get("format_version") != FORMAT_VERSION:
        raise ModelFileError(
            f"{files.config}: format_version {header.get('format_version')!r}; "
            f"this software reads version {FORMAT_VERSION}"
        )
    try:
        tensors = safetensors.torch.load_file(files.tensors, device="cpu")
        with safetensors.safe_open(files.tensors, framework="pt") as f:
            file_meta = f.metadata() or {}
    except Exception as exc:  # safetensors raises its own error types for corrupt files
        raise ModelFileError(f"{files.tensors}: not a readable safetensors file ({exc})") from exc
    listed = header.get("tensors")
    if not isinstance(listed, dict):
        raise ModelFileError(f"{files.config}: 'tensors' must be an object of name -> shape")
    missing, extra = sorted(set(listed) - set(tensors)), sorted(set(tensors) - set(listed))
    if missing or extra:
        raise ModelFileError(
            f"{files.tensors}: does not match {files.config.name} "
            f"({_mismatch(missing, extra, 'unlisted')})"
        )
    for name, t in tensors.items():
        shape = listed[name].get("shape") if isinstance(listed[name], dict) else None
        if shape != list(t.shape):
            raise ModelFileError(
                f"{files.tensors}: {name} has shape {list(t.shape)}, "
                f"{files.config.name} says {shape}"
            )
    if header.get("pair") != file_meta.get("pair"):  # files written before tokens have neither
        raise ModelFileError(
            f"{files.tensors} and {files.config.name} come from different saves (a save was "
            "cut off between its two files, e.g. by a SIGKILL); they cannot be used together"
        )
    return files, header, tensors


def _model_type_name(model: nn.Module) -> str:
    for name, entry in MODEL_TYPES.items():
        if type(model) is entry.cls:
            return name
    raise TypeError(
        f"cannot checkpoint a {type(model).__name__}; known types: {sorted(MODEL_TYPES)}"
    )


def save_model(
    path: str | Path,
    model: nn.Module,
    config_dict: Mapping[str, Any] | None = None,
    extra_meta: Mapping[str, Any] | None = None,
) -> CheckpointFiles:
    """Write `model` as ``<name>.safetensors`` + ``<name>.json``.

    Args:
        path: A stem (``models/default``), either file name, or a directory (``<dir>/model.*``).
        model: An instance of one of `MODEL_TYPES`.
        config_dict: The config that rebuilds it; default: ``model.config_dict()``.
        extra_meta: JSON-able metadata stored as "meta" (training run, data, metrics, ...).

    Returns:
        The paths written.

    Raises:
        TypeError: If the model type is unknown or the config or meta is not JSON-able.
        ValueError: If the config does not rebuild a model with the same tensors.
    """
    type_name = _model_type_name(model)
    config = (
        dict(config_dict) if config_dict is not None else cast(_Configurable, model).config_dict()
    )
    with torch.device("meta"):  # builds the architecture without allocating or initializing
        try:
            rebuilt = MODEL_TYPES[type_name].build(config)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"config does not rebuild this {type_name}: {exc}") from exc
    state = model.state_dict()
    want = {k: tuple(v.shape) for k, v in rebuilt.state_dict().items()}
    have = {k: tuple(v.shape) for k, v in state.items()}
    if want != have:
        diff = sorted(k for k in set(want) | set(have) if want.get(k) != have.get(k))
        raise ValueError(
            f"config does not rebuild this {type_name}: tensors differ ({_listed(diff)})"
        )
    files = checkpoint_files(path)
    header = {"model_type": type_name, "config": config, "meta": dict(extra_meta or {})}
    _write_pair(files, dict(state), header, MODEL_FORMAT)
    return files


def read_model_header(path: str | Path) -> dict[str, Any]:
    """The JSON of a model checkpoint (config, meta, tensor list) without loading tensors.

    Raises:
        ModelFileError: If the JSON is missing, unreadable or of another format or version.
    """
    files = checkpoint_files(path)
    if not files.config.is_file():
        raise missing_file(path, files.config)
    header = read_json_object(files.config, ModelFileError)
    if header.get("format") != MODEL_FORMAT:
        raise ModelFileError(f"{files.config}: not a {MODEL_FORMAT} file")
    if header.get("format_version") != FORMAT_VERSION:
        raise ModelFileError(
            f"{files.config}: format_version {header.get('format_version')!r}; "
            f"this software reads version {FORMAT_VERSION}"
        )
    return header


def load_model(path: str | Path) -> LoadedModel:
    """Rebuild a model from its safetensors + JSON files, in eval mode on the CPU.

    Args:
        path: Either file of the pair, their stem, or a directory holding ``model.*``.

    Returns:
        The model and the config it was built from.

    Raises:
        ModelFileError: If a file is missing, corrupt, pickle-based, of another format or
            version, or its tensors do not fit the architecture its config describes; the
            message names the file and the problem.
    """
    files, header, tensors = _read_pair(path, MODEL_FORMAT)
    type_name = header.get("model_type")
    if type_name not in MODEL_TYPES:
        raise ModelFileError(
            f"{files.config}: unknown model_type {type_name!r}; known: {sorted(MODEL_TYPES)}"
        )
    config = header.get("config")
    if not isinstance(config, dict):
        raise ModelFileError(f"{files.config}: 'config' must be a JSON object")
    try:
        model = MODEL_TYPES[type_name].build(config)
    except (TypeError, ValueError) as exc:
        raise ModelFileError(f"{files.config}: config does not build a {type_name}: {exc}") from exc
    own = model.state_dict()
    missing, extra = sorted(set(own) - set(tensors)), sorted(set(tensors) - set(own))
    if missing or extra:
        raise ModelFileError(
            f"{files.tensors}: tensors do not fit the {type_name} of {files.config.name} "
            f"({_mismatch(missing, extra, 'unexpected')})"
        )
    for name, t in tensors.items():
        if t.shape != own[name].shape:
            raise ModelFileError(
                f"{files.tensors}: {name} has shape {list(t.shape)}, the {type_name} of "
                f"{files.config.name} needs {list(own[name].shape)}"
            )
    # A NaN or infinite weight makes every estimate non-finite, which the loop refuses one by
    # one: the run would go on without feedback and no word of why.
    bad = sorted(n for n, t in tensors.items() if t.is_floating_point() and not t.isfinite().all())
    if bad:
        raise ModelFileError(
            f"{files.tensors}: weights that are not finite (NaN or Inf) in "
            f"{_listed(bad)}: the model cannot give an estimate (a diverged training "
            "run?)"
        )
    model.load_state_dict(tensors, strict=True)
    model.eval()
    return LoadedModel(model=model, config=config)


def save_training_state(
    path: str | Path,
    optimizer: torch.optim.Optimizer,
    counters: Mapping[str, int | float],
    extra_meta: Mapping[str, Any] | None = None,
) -> CheckpointFiles:
    """Write an optimizer's state and step counters for resuming training.

    Tensors go to ``<name>.safetensors`` as ``state.<param index>.<key>``; param groups
    (learning rate, ...), non-tensor state and `counters` go to ``<name>.json``.

    Args:
        path: A stem, either file name, or a directory (``<dir>/model.*``; pick a stem
            distinct from the model's).
        optimizer: The optimizer to save.
        counters: Step counters, e.g. {"step": 1200, "epoch": 3}.
        extra_meta: JSON-able metadata stored as "meta".

    Returns:
        The paths written.
    """
    sd = optimizer.state_dict()
    tensors: dict[str, Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, per_param in sd["state"].items():
        for key, value in per_param.items():
            if isinstance(value, Tensor):
                tensors[f"state.{pid}.{key}"] = value
            else:
                scalars.setdefault(str(pid), {})[key] = value
    header = {
        "optimizer": type(optimizer).__name__,
        "param_groups": sd["param_groups"],
        "scalar_state": scalars,
        "counters": dict(counters),
        "meta": dict(extra_meta or {}),
    }
    files = checkpoint_files(path)
    _write_pair(files, tensors, header, TRAINING_FORMAT)
    return files


def load_training_state(path: str | Path, optimizer: torch.optim.Optimizer) -> TrainingState:
    """Fill `optimizer` from a training state written by `save_training_state`.

    Raises:
        ModelFileError: If a file is missing, corrupt or of another format, or the state does
            not fit this optimizer (other type, parameter groups or shapes).
    """
    files, header, tensors = _read_pair(path, TRAINING_FORMAT)
    if header.get("optimizer") != type(optimizer).__name__:
        raise ModelFileError(
            f"{files.config}: state of a {header.get('optimizer')} optimizer, "
            f"not of a {type(optimizer).__name__}"
        )
    groups = header.get("param_groups")
    if not isinstance(groups, list) or len(groups) != len(optimizer.param_groups):
        raise ModelFileError(f"{files.config}: param_groups do not match the optimizer's")
    params: dict[int, Tensor] = {}
    for saved, current in zip(groups, optimizer.param_groups, strict=True):
        ids = saved.get("params") if isinstance(saved, dict) else None
        if not isinstance(ids, list) or len(ids) != len(current["params"]):
            raise ModelFileError(
                f"{files.config}: parameter groups differ in size from the optimizer's"
            )
        params.update(zip(ids, current["params"], strict=True))
    state: dict[int, dict[str, Any]] = {}
    for name, t in tensors.items():
        _, pid_text, key = name.split(".", 2)
        pid = int(pid_text)
        if pid not in params:
            raise ModelFileError(f"{files.tensors}: {name} names no parameter of the optimizer")
        if t.dim() > 0 and t.shape != params[pid].shape:
            raise ModelFileError(
                f"{files.tensors}: {name} has shape {list(t.shape)}, "
                f"its parameter has {list(params[pid].shape)}"
            )
        state.setdefault(pid, {})[key] = t
    for pid_text, values in dict(header.get("scalar_state") or {}).items():
        state.setdefault(int(pid_text), {}).update(values)
    try:
        optimizer.load_state_dict({"state": state, "param_groups": groups})
    except (ValueError, KeyError, TypeError) as exc:
        raise ModelFileError(f"{files.config}: does not fit the optimizer ({exc})") from exc
    return TrainingState(
        counters=dict(header.get("counters") or {}), meta=dict(header.get("meta") or {})
    )

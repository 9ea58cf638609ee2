"""What a model file says without loading it: its files, its format, how to run it and what
it learned from. Reads JSON only (no torch), so the teleop loop can check a model before it
starts the service."""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from estimator.exceptions import ModelFileError

MODEL_FORMAT = "haptic-rcnn-teleop/model"
#: Suffixes of pickle-based files, which are never loaded.
PICKLE_SUFFIXES = frozenset({".pt", ".pth", ".pkl", ".pickle", ".ckpt", ".bin", ".tar"})
_DEFAULT_NAME = "model"
ARMAX_FORMAT = "haptic-rcnn-teleop/armax"
#: Estimator name that runs each RCNN case.
CASE_ESTIMATORS: dict[str, str] = {"I": "tool-lstm", "II": "video-lstm", "III": "rcnn"}


class CheckpointFiles(NamedTuple):
    """The two files of a checkpoint.

    Attributes:
        tensors: ``<name>.safetensors``.
        config: ``<name>.json``.
    """

    tensors: Path
    config: Path


def checkpoint_files(path: str | Path) -> CheckpointFiles:
    """The two files named by `path`: either file, their common stem, or a directory.

    A directory means ``<dir>/model.*``. Pickle suffixes are refused.

    Raises:
        ModelFileError: If `path` names a pickle-based file.
    """
    p = Path(path)
    if p.suffix.lower() in PICKLE_SUFFIXES:
        raise ModelFileError(
            f"{p}: pickle-based files are never loaded or written (they can run arbitrary code); "
            "use <name>.safetensors + <name>.json"
        )
    if p.suffix in (".safetensors", ".json"):
        p = p.with_suffix("")
    elif p.is_dir() or str(path).endswith(("/", os.sep)):
        p = p / _DEFAULT_NAME
    return CheckpointFiles(p.with_name(p.name + ".safetensors"), p.with_name(p.name + ".json"))


def armax_file(path: str | os.PathLike[str]) -> Path:
    """The JSON file named by `path`: itself if it ends in .json, else ``<path>.json``."""
    p = Path(path)
    return p if p.suffix == ".json" else p.with_name(p.name + ".json")


def parse_frame_size(value: Any) -> tuple[int, int] | None:
    """A model file's ``meta.frame_size`` [width, height] [px] (None when absent or malformed:
    models from before it was recorded)."""
    if isinstance(value, list | tuple) and len(value) == 2:
        if all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value):
            return (value[0], value[1])
    return None


def frame_size_mismatch(
    trained: Sequence[int] | None, shown: Iterable[tuple[int, int]]
) -> str | None:
    """Why a video model that learned from (width, height) [px] frames `trained` is not judged
    on its own terms when shown frames of the sizes `shown`, or None (also when `trained` is
    unknown: models trained before it was recorded).

    Not an error: the preprocessing resizes any frame to the model's input, so the estimates
    come, but the tissue and tool appear at another scale than the CNN learned.
    """
    if trained is None:
        return None
    t = (int(trained[0]), int(trained[1]))
    other = sorted({(int(w), int(h)) for w, h in shown} - {t})
    if not other:
        return None
    sizes = ", ".join(f"{w}x{h}" for w, h in other)
    return (
        f"the model learned from {t[0]}x{t[1]} frames and is shown {sizes} (width x height): "
        "its estimates include that mismatch (record with --camera-size "
        f"{t[0]}x{t[1]}, or train on this size)"
    )


def texture_mismatch(trained: Sequence[str], shown: Iterable[str | None]) -> str | None:
    """Why a video model that learned from frames of the tissue looks `trained` is not judged
    on its own terms when shown `shown`, or None (also when `trained` is unknown, empty)."""
    seen = sorted({t for t in shown if t is not None} - set(trained))
    if not trained or not seen:
        return None
    return (
        f"the model learned from frames with tissue.texture {', '.join(map(repr, trained))} "
        f"and is shown {', '.join(map(repr, seen))}: its estimates include that mismatch (record "
        "and train on that look, or set tissue.texture to the model's)"
    )


@dataclass(frozen=True)
class ModelInfo:
    """What evaluation needs to know about a model file, read from its JSON.

    Attributes:
        path: The path given.
        kind: "rcnn" (a checkpoint of `estimator train`) or "armax".
        estimator: Registered estimator name that runs it.
        uses_video: Whether it reads camera frames.
        label: One line describing it (incl. "REDUCED" for reduced VGG16 runs).
        fidelity: "paper", "reduced", "compact" or "" (ARMAX).
        case: "I", "II", "III" or "armax".
        loss: "A", "B" or "".
        heldout: Episode ids held out in training ([] if unknown).
        trained_on: The space-time frames its CNN learned from, "offline" or "realtime"
            ("" when unknown or the model reads no video).
        tissue_textures: The `tissue.texture` of its training episodes (() when unknown or
            the model reads no video).
        camera: Index of the camera whose frames it reads.
        frame_size: (width, height) [px] of the frames it learned from (None when unknown or
            the model reads no video).
    """

    path: str
    kind: str
    estimator: str
    uses_video: bool
    label: str
    fidelity: str
    case: str
    loss: str
    heldout: tuple[str, ...]
    trained_on: str = ""
    tissue_textures: tuple[str, ...] = ()
    camera: int = 0
    frame_size: tuple[int, int] | None = None


def describe_model(path: str | os.PathLike[str]) -> ModelInfo:
    """Read a model file's JSON and say how to run it.

    Raises:
        ModelFileError: Missing, unreadable, or neither an RCNN checkpoint nor an ARMAX model.
    """
    candidates = [checkpoint_files(Path(path)).config, armax_file(path)]
    json_path = next((p for p in candidates if p.is_file()), None)
    if json_path is None:
        tried = " or ".join(dict.fromkeys(str(c) for c in candidates))
        if Path(path).is_file():
            raise ModelFileError(
                f"{path}: not a model file; give MODEL.json (with MODEL.safetensors beside it "
                f"for an RCNN) or its stem (looked for {tried})"
            )
        raise ModelFileError(f"{path}: no model file (looked for {tried})")
    try:
        data = json.loads(json_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"{json_path}: not a readable JSON file ({exc})") from exc
    fmt = data.get("format") if isinstance(data, dict) else None
    meta = data.get("meta") or {} if isinstance(data, dict) else {}
    heldout = tuple((meta.get("data") or {}).get("heldout", []))
    if fmt == ARMAX_FORMAT:
        label = str(meta.get("label", "ARMAX on tool data"))
        return ModelInfo(str(path), "armax", "armax", False, label, "", "armax", "", heldout)
    if fmt != MODEL_FORMAT or data.get("model_type") != "rcnn":
        raise ModelFileError(
            f"{json_path}: not an RCNN checkpoint nor an ARMAX model (format {fmt!r})"
        )
    config = data.get("config") or {}
    case = str(config.get("case", "III"))
    training = meta.get("training") or {}
    return ModelInfo(
        path=str(path),
        kind="rcnn",
        estimator=CASE_ESTIMATORS.get(case, "rcnn"),
        uses_video=case in ("II", "III"),
        label=str(training.get("label", "")),
        fidelity=str(training.get("fidelity", "")),
        case=case,
        loss=str(training.get("loss", "")),
        heldout=heldout,
        trained_on=str(training.get("preprocessing") or "") if case in ("II", "III") else "",
        tissue_textures=tuple(str(t) for t in (meta.get("data") or {}).get("tissue_textures", []))
        if case in ("II", "III")
        else (),
        camera=int(meta.get("camera") or 0),
        frame_size=parse_frame_size(meta.get("frame_size")) if case in ("II", "III") else None,
    )


def scene_mismatch(info: ModelInfo, textures: Iterable[str | None]) -> str | None:
    """Why a video model's scores on episodes drawn with `textures` are not its own, or
    None: a CNN that learned from one tissue look is shown another (docs/dataset.md, "The
    tissue's look")."""
    return texture_mismatch(info.tissue_textures, textures) if info.uses_video else None


def size_mismatch(info: ModelInfo, sizes: Iterable[tuple[int, int]]) -> str | None:
    """Why a video model's scores on frames of (width, height) `sizes` are not its own, or
    None."""
    return frame_size_mismatch(info.frame_size, sizes) if info.uses_video else None


def run_dir_of(out: str | os.PathLike[str]) -> Path:
    """``<out>.run`` next to the model files."""
    stem = checkpoint_files(Path(out)).config.with_suffix("")
    return stem.with_name(stem.name + ".run")

"""Files that ship with the package, found through `importlib.resources`: the shipped models
and the paper's tables. In a checkout they are the repository's models/ and
docs/paper_tables.json (the package holds links to them); an installed wheel carries copies,
so a run from any folder finds them."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

#: Shipped model file of each learned estimator (`teleop run` without --model picks it).
SHIPPED_MODEL_FILES = {
    "rcnn": "rcnn_compact_IIIA.json",
    "tool-lstm": "tool_lstm_IA.json",
    "video-lstm": "video_lstm_IIA.json",
    "armax": "armax.json",
}


def _packaged(name: str) -> Path:
    # resolved: in a checkout the link's target (models/, docs/), which is what users see
    return Path(str(files("estimator") / name)).resolve()


def shipped_models_dir() -> Path:
    """The folder of the shipped models (the checkout's models/, or the installed copy)."""
    return _packaged("shipped_models")


def shipped_model(name: str, models_dir: str | Path | None = None) -> Path | None:
    """The shipped model file of estimator `name`, if there is one: in `models_dir` when given,
    else in models/ of the current folder (where `make model` writes), else the shipped copy.

    None for an estimator without a shipped model, or when no folder holds its file.
    """
    if name not in SHIPPED_MODEL_FILES:
        return None
    folders = [Path(models_dir)] if models_dir is not None else [Path("models")]
    if models_dir is None:
        folders.append(shipped_models_dir())
    for folder in folders:
        path = folder / SHIPPED_MODEL_FILES[name]
        if path.is_file():
            return path
    return None


def paper_tables() -> Path | None:
    """The paper's tables (dataset, hyperparameters, results) as shipped, if present."""
    path = _packaged("paper_tables.json")
    return path if path.is_file() else None

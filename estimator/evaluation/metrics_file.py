"""Reading the metrics.json that `estimator evaluate` writes (docs/training.md#evaluation).

`estimator compare` and `estimator ceiling --metrics` read it back; this module checks that a
file is one before they use it, without importing the evaluation's torch stack.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def read_metrics(path: str | Path) -> dict[str, Any]:
    """The metrics.json at `path` (or in the directory `path`), with "_file" set to its path.

    Raises:
        ValueError: No such file, not JSON, or no `per_episode` list (not written by
            `estimator evaluate`); the message names the file.
    """
    p = Path(path)
    f = p / "metrics.json" if p.is_dir() else p
    try:
        doc = json.loads(f.read_text())
    except FileNotFoundError:
        raise ValueError(f"{f}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{f}: not a readable metrics.json ({e})") from None
    eps = doc.get("per_episode") if isinstance(doc, dict) else None
    if not isinstance(eps, list) or not eps or not all(isinstance(e, dict) for e in eps):
        raise ValueError(f"{f}: no per_episode list (not written by estimator evaluate?)")
    doc["_file"] = str(f)
    return doc

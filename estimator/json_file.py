"""Reading a JSON file that must hold one object, with errors that name the file.

Model files, their runs' records, the paper's tables and metrics.json are all read this way.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


def read_json_object(
    path: str | os.PathLike[str], error: type[Exception] = ValueError
) -> dict[str, Any]:
    """The JSON object in the file `path`.

    Raises:
        error: Naming the file: it cannot be read, is not JSON, or holds another value than
            an object (`error` is raised from the cause, so a traceback keeps it).
    """
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise error(f"{p}: not a readable JSON file ({exc})") from exc
    if not isinstance(data, dict):
        raise error(f"{p}: expected a JSON object at the top level")
    return data

"""What a recorded episode's stored scenario says: its randomized draw and its tissue look."""

from __future__ import annotations

import json
import tomllib
from typing import Any

#: The comment line of a recorded episode's `scenario_toml` that holds its randomized draw as
#: JSON (`teleop record` writes it; docs/dataset.md).
DRAW_PREFIX = "# draw: "


def stored_draw(scenario_toml: str) -> dict[str, Any] | None:
    """The draw recorded in a scenario's `DRAW_PREFIX` line, None without one.

    Raises:
        ValueError: The line's JSON is damaged or not an object.
    """
    for line in scenario_toml.splitlines():
        if line.startswith(DRAW_PREFIX):
            draw = json.loads(line[len(DRAW_PREFIX) :])
            if not isinstance(draw, dict):
                raise ValueError("the draw line is not a JSON object")
            return draw
    return None


#: The tissue look of episodes recorded before `tissue.texture` existed (recipes v1-v3).
PRE_V4_TEXTURE = "blotch"


def tissue_texture(scenario_toml: str) -> str | None:
    """The `tissue.texture` an episode's frames were drawn with, from its stored scenario:
    `PRE_V4_TEXTURE` for a scenario written before the key existed (every recorded scenario
    has every default written out), None for one without a tissue table (or no scenario)."""
    try:
        tissue = tomllib.loads(scenario_toml).get("tissue")
    except tomllib.TOMLDecodeError:
        return None
    if not isinstance(tissue, dict):
        return None
    return str(tissue.get("texture", PRE_V4_TEXTURE))

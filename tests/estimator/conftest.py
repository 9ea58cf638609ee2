"""Fixtures of the estimator tests: the test plugin package, without installing it."""

from __future__ import annotations

import os
import tomllib
from pathlib import Path

import pytest

PLUGIN_DIR = Path(__file__).parent / "plugin_fixture"


@pytest.fixture(scope="session")
def plugin_env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """Environment for a child process in which the plugin fixture's estimators are registered.

    importlib.metadata finds a distribution through any `<name>.dist-info` folder on sys.path,
    so a generated METADATA + entry_points.txt (from the fixture's pyproject.toml) next to the
    module on PYTHONPATH is all an entry point needs: nothing is installed, nothing is left.
    """
    project = tomllib.loads((PLUGIN_DIR / "pyproject.toml").read_text())["project"]
    site = tmp_path_factory.mktemp("plugin_site")
    dist_info = site / f"{project['name'].replace('-', '_')}-{project['version']}.dist-info"
    dist_info.mkdir()
    (dist_info / "METADATA").write_text(
        f"Metadata-Version: 2.1\nName: {project['name']}\nVersion: {project['version']}\n"
    )
    lines = []
    for group, eps in project["entry-points"].items():
        lines.append(f"[{group}]")
        lines += [f"{name} = {target}" for name, target in eps.items()]
    (dist_info / "entry_points.txt").write_text("\n".join(lines) + "\n")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        p for p in (str(PLUGIN_DIR), str(site), env.get("PYTHONPATH", "")) if p
    )
    return env

"""Helpers shared by the tests that run estimator processes (tests/estimator, tests/teleop).

`plugin_environ` registers the test plugin package (tests/estimator/plugin_fixture) without
installing it: an environment in which a child process (`estimator serve`) finds the fixture's
misbehaving estimators (nan-estimator, hang-estimator, counter-estimator) through their entry
points. `listening_sockets` reads what a process listens on from /proc (Linux).
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path

PLUGIN_DIR = Path(__file__).parent / "estimator" / "plugin_fixture"


def write_dist_info(site: Path) -> Path:
    """Write `<name>-<version>.dist-info` (METADATA, entry_points.txt) for the fixture into `site`.

    importlib.metadata finds a distribution through any `<name>.dist-info` folder on sys.path,
    so a generated METADATA + entry_points.txt (from the fixture's pyproject.toml) next to the
    module on PYTHONPATH is all an entry point needs: nothing is installed, nothing is left.
    """
    project = tomllib.loads((PLUGIN_DIR / "pyproject.toml").read_text())["project"]
    dist_info = site / f"{project['name'].replace('-', '_')}-{project['version']}.dist-info"
    dist_info.mkdir(parents=True, exist_ok=True)
    (dist_info / "METADATA").write_text(
        f"Metadata-Version: 2.1\nName: {project['name']}\nVersion: {project['version']}\n"
    )
    lines = []
    for group, eps in project["entry-points"].items():
        lines.append(f"[{group}]")
        lines += [f"{name} = {target}" for name, target in eps.items()]
    (dist_info / "entry_points.txt").write_text("\n".join(lines) + "\n")
    return dist_info


def plugin_environ(site: Path, base: dict[str, str] | None = None) -> dict[str, str]:
    """`base` (default: os.environ) with the fixture and its dist-info in `site` on PYTHONPATH."""
    write_dist_info(site)
    env = dict(os.environ if base is None else base)
    env["PYTHONPATH"] = os.pathsep.join(
        p for p in (str(PLUGIN_DIR), str(site), env.get("PYTHONPATH", "")) if p
    )
    return env


def listening_sockets(pid: int) -> list[tuple[str, str]]:
    """(protocol, local address) of every listening TCP / bound UDP socket of `pid`."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        lines = Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]
        for line in lines:
            fields = line.split()
            local, state, inode = fields[1], fields[3], fields[9]
            if inode in inodes and (proto.startswith("udp") or state == "0A"):  # 0A = LISTEN
                found.append((proto, local))
    return found

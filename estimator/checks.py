"""Up-front checks of what a command will use, so that a bad value fails at once, before
minutes of work: an output path that is empty, an output folder that cannot be made (torch
devices: `estimator.torch_device`).

Each returns why the value is unusable, or None; the caller names the option or field.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from estimator.stop_signals import signals_deferred


def path_arg(text: str) -> Path:
    """argparse type of an output path: an empty one is refused (Path("") is the current
    folder, where outputs would land unasked)."""
    import argparse

    if not text.strip():
        raise argparse.ArgumentTypeError("must name a path, got an empty string")
    return Path(text)


def out_dir_problem(out: str | os.PathLike[str]) -> str | None:
    """Why folder `out` cannot be made or written, or None: it exists and is not a folder,
    or the nearest part of it that exists is a file or not writable."""
    p = Path(out)
    for q in (p, *p.parents):  # up to the nearest part that exists
        if q.exists():
            break
        if q.is_symlink():  # dangling, or a loop: mkdir would fail after the work
            where = "is" if q == p else f"cannot be created: {q} is"
            return f"{where} a symbolic link to {os.readlink(q)}, which does not resolve"
    if p.exists() and not p.is_dir():
        return "exists and is not a folder"
    nearest = next((q for q in (p, *p.parents) if q.exists()), None)
    if nearest is None:
        return None
    if not nearest.is_dir():
        return f"cannot be created: {nearest} is a file"
    if not os.access(nearest, os.W_OK | os.X_OK):
        return f"cannot be written: {nearest} is not writable"
    # os.access answers for the permission bits, which root passes everywhere: a folder of a
    # pseudo file system (/proc, /sys) still refuses new entries. A probe folder, removed at
    # once, asks the file system itself.
    with signals_deferred():  # Ctrl-C or SIGTERM after the probe is removed, not while made
        try:
            os.rmdir(tempfile.mkdtemp(prefix=".write-probe-", dir=nearest))
        except OSError as e:
            return f"cannot be written: {nearest} refuses new entries ({e.strerror or e})"
    return None


def check_out_dir(out: str | os.PathLike[str], name: str = "out") -> None:
    """Refuse an output folder `out_dir_problem` finds unusable.

    Raises:
        ValueError: Naming `name`, the path and why.
    """
    why = out_dir_problem(out)
    if why is not None:
        raise ValueError(f"{name} {out}: {why}")

"""Up-front checks of what a command will use, so that a bad value fails at once, before
minutes of work: a torch device that this torch build cannot run, an output folder that
cannot be made.

Each returns why the value is unusable, or None; the caller names the option or field.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from estimator.atomic import signals_deferred


def path_arg(text: str) -> Path:
    """argparse type of an output path: an empty one is refused (Path("") is the current
    folder, where outputs would land unasked)."""
    import argparse

    if not text.strip():
        raise argparse.ArgumentTypeError("must name a path, got an empty string")
    return Path(text)


#: Device types a model can be trained or run on here.
DEVICE_TYPES = ("cpu", "cuda", "mps")


def device_problem(device: str) -> str | None:
    """Why torch cannot run on `device` here ("cpu", "cuda", "cuda:N", "mps"), or None."""
    import torch  # only callers that run torch pay for the import

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        return f"not a torch device (one of {', '.join(DEVICE_TYPES)}, or cuda:N)"
    if dev.type not in DEVICE_TYPES:
        return f"device type {dev.type!r} is not supported (one of {', '.join(DEVICE_TYPES)})"
    if dev.type == "cuda":
        if not torch.backends.cuda.is_built():
            return f"CUDA is not available in this torch build (torch {torch.__version__}); use cpu"
        if not torch.cuda.is_available():
            return "CUDA is not available: this torch build has CUDA but finds no GPU; use cpu"
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            return f"no CUDA device {dev.index} (there are {torch.cuda.device_count()})"
    if dev.type == "mps" and not torch.backends.mps.is_available():
        return "MPS is not available in this torch build or on this machine; use cpu"
    return None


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


def check_device(device: str, name: str = "device") -> None:
    """Refuse a device `device_problem` finds unusable.

    Raises:
        ValueError: Naming `name`, the value and why.
    """
    why = device_problem(device)
    if why is not None:
        raise ValueError(f"{name} {device!r}: {why}")


def check_out_dir(out: str | os.PathLike[str], name: str = "out") -> None:
    """Refuse an output folder `out_dir_problem` finds unusable.

    Raises:
        ValueError: Naming `name`, the path and why.
    """
    why = out_dir_problem(out)
    if why is not None:
        raise ValueError(f"{name} {out}: {why}")

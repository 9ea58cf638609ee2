"""Up-front checks of what a command will use, so that a bad value fails at once, before
minutes of work: a torch device that this torch build cannot run, an output folder that
cannot be made.

Each returns why the value is unusable, or None; the caller names the option or field.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path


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
    if p.is_symlink() and not p.exists():
        return f"is a symbolic link to {os.readlink(p)}, which does not exist"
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
    probe: str | None = None
    try:
        probe = tempfile.mkdtemp(prefix=".write-probe-", dir=nearest)
    except OSError as e:
        return f"cannot be written: {nearest} refuses new entries ({e.strerror or e})"
    finally:  # removed even when a signal lands while it is made
        if probe is not None:
            with contextlib.suppress(OSError):
                os.rmdir(probe)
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

"""Whole-or-nothing writes: `atomic_write` writes a file through a temporary one renamed into
place, so a reader (or a process killed midway, SIGKILL included) never sees it half-written.
Light on purpose (no torch): the checkpoint writer and the run reports and plots use it; a pair
of files is written inside `stop_signals.signals_deferred`.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path


def atomic_write(path: Path, write: Callable[[Path], object]) -> None:
    """Call `write(tmp)` on a temporary path beside `path`, then rename it to `path`; on any
    exception (Ctrl-C included) the temporary file is removed and `path` is untouched."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # as open() would make it (the writer may not)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask

"""Whole-or-nothing writes and signals held back while they run.

`atomic_write` writes a file through a temporary one renamed into place, so a reader (or a
process killed midway, SIGKILL included) never sees it half-written; `signals_deferred` holds
SIGINT and SIGTERM until a block ends. Light on purpose (no torch): the checkpoint writer,
the run reports and plots, and the estimator client use them.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Callable, Iterator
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


#: Signals held back while a pair is written, so Ctrl-C or a polite kill lands after it.
_DEFERRED_SIGNALS = {signal.SIGINT, signal.SIGTERM}


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM until the block ends (main thread; a no-op elsewhere): a
    KeyboardInterrupt then comes after both files of a pair are written, not between them.

    The signals are not masked but caught by a handler that remembers them, and raised again
    once the block is over: a process-directed signal may be delivered to any thread that
    does not block it (torch's worker threads), and Python runs its handler in the main
    thread whichever thread received it, so a mask on the main thread alone does not hold it.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []

    def remember(signum: int, _frame: object) -> None:
        caught.append(signum)

    before = {s: signal.signal(s, remember) for s in _DEFERRED_SIGNALS}
    try:
        yield
    finally:
        for s, handler in before.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)
        for signum in dict.fromkeys(caught):  # each once, in the order they came
            signal.raise_signal(signum)

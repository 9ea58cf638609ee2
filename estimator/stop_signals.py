"""Stop signals (Ctrl-C's SIGINT, `kill`'s SIGTERM): every command's handling in one place.

A command installs a handler for the length of a block with `handled` (the main thread only:
Python runs handlers there, and `signal.signal` refuses other threads), and the previous
handlers are back when it ends. What the handlers do:

- `teleop run` and `teleop study`: SIGTERM unwinds like Ctrl-C (`sigterm_raises_stopped`), so
  outputs are removed and the estimator child is closed; exit 128 + signal (130, 143).
- `teleop record` and its workers: `teleop.worker_pool` (SIGTERM as SystemExit(143), and
  remembered so an exception Python drops in a weakref callback is raised again).
- `estimator serve`: both stop the service (`transport.serve`), which then exits 0.
- writes that must be whole (checkpoints, the estimator child's start): `signals_deferred`
  holds both until the block ends. `estimator train` stops on Ctrl-C between them (130).

Light on purpose (no torch, no zenoh): teleop imports it next to the transport client.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterable, Iterator
from types import FrameType

#: The signals a user stops a command with.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)

Handler = Callable[[int, FrameType | None], object]


def exit_code(signum: int) -> int:
    """The exit code of a command stopped by `signum`, as a shell reports it (128 + signum)."""
    return 128 + signum


@contextlib.contextmanager
def handled(handler: Handler, signums: Iterable[int] = STOP_SIGNALS) -> Iterator[None]:
    """`handler` for `signums` while the block runs, the previous handlers after it (one that
    Python did not install, None, comes back as the default); a no-op off the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = {s: signal.signal(s, handler) for s in signums}
    try:
        yield
    finally:
        for s, previous in before.items():
            signal.signal(s, signal.SIG_DFL if previous is None else previous)


class Stopped(BaseException):
    """SIGTERM (`kill`), raised in the main thread to unwind a command as Ctrl-C's
    KeyboardInterrupt does: a BaseException, so no `except Exception` swallows it."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_stopped(signum: int, frame: FrameType | None) -> None:
    # Once only: a second `kill` must not cut short the unwinding (closing the estimator
    # child, removing partial outputs) that the first one started; SIGKILL is for that.
    signal.signal(signum, signal.SIG_IGN)
    raise Stopped(signum)


def sigterm_raises_stopped() -> contextlib.AbstractContextManager[None]:
    """SIGTERM raises `Stopped` in the main thread while the block runs (once: a second one
    is ignored until the block ends). Its default action kills at once: no `finally`, no
    exit hook, so an estimator child and half-written outputs stayed behind."""
    return handled(_raise_stopped, (signal.SIGTERM,))


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM until the block ends (main thread; a no-op elsewhere): a
    KeyboardInterrupt then comes after both files of a pair are written, not between them.

    The signals are not masked but caught by a handler that remembers them, and raised again
    once the block is over: a process-directed signal may be delivered to any thread that
    does not block it (torch's worker threads), and Python runs its handler in the main
    thread whichever thread received it, so a mask on the main thread alone does not hold it.
    """
    caught: list[int] = []

    def remember(signum: int, _frame: object) -> None:
        caught.append(signum)

    try:
        with handled(remember):
            yield
    finally:
        for signum in dict.fromkeys(caught):  # each once, in the order they came
            signal.raise_signal(signum)

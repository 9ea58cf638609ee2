"""The recorder's worker pool: spawned workers that record episode plans, the output
directory's lock, and the stop signals (Ctrl-C, SIGTERM, a recorder that died) that end
them all."""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import multiprocessing
import os
import pickle
import signal
import sys
import time
import traceback
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from pathlib import Path
from types import FrameType
from typing import Any, NoReturn, TypeVar

from estimator.stop_signals import STOP_SIGNALS, exit_code, handled
from teleop.record_errors import RecordError, RecordWorkerError

T = TypeVar("T")
R = TypeVar("R")

LOCK_NAME = ".teleop-record.lock"
#: [s] How long a recorder waits for the processes of an earlier one in the same --out to go
#: before refusing: workers whose recorder was just killed need a moment to unwind.
LOCK_WAIT_S = 5.0
#: [s] How long workers get to unwind their episodes after SIGTERM before they are killed.
STOP_WAIT_S = 5.0
#: [s] The recorder looks at its workers and at signals at least this often.
_POLL_S = 0.5

_stop_signum: int | None = None  # the stop signal received (see check_stop)
_parent_pid: int | None = None  # in a worker: the recorder's pid; another parent means it died


class _WorkerTraceback(Exception):
    """Where, in a worker, the error re-raised by the recorder came from (its __cause__)."""


def _raise_stop(signum: int) -> NoReturn:
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise SystemExit(exit_code(signum))


def _on_stop_signal(signum: int, frame: FrameType | None) -> None:
    global _stop_signum
    _stop_signum = signum
    _raise_stop(signum)


def _remember_stop_signal(signum: int, frame: FrameType | None) -> None:
    global _stop_signum
    _stop_signum = signum


def check_stop() -> None:
    """Raise again for a stop signal received earlier, or, in a worker, if the recorder died.

    Python drops an exception raised by a signal handler while a weakref callback or
    ``__del__`` runs (it prints "Exception ignored"); the recorder calls this at every
    observation and before an episode is renamed into place, so a stop is never lost.
    """
    if _stop_signum is not None:
        _raise_stop(_stop_signum)
    if _parent_pid is not None and os.getppid() != _parent_pid:
        raise SystemExit(
            f"teleop record worker {os.getpid()}: the recorder (pid {_parent_pid}) is gone"
        )


def exit_on_sigterm() -> None:
    """Turn SIGTERM into SystemExit, so an episode being written is unwound and its .tmp
    deleted (the default action kills the process on the spot)."""
    signal.signal(signal.SIGTERM, _on_stop_signal)


def stop_signals() -> contextlib.AbstractContextManager[None]:
    """Ctrl-C raises KeyboardInterrupt as usual and is remembered for `check_stop` (unless
    the caller handles SIGINT its own way)."""
    global _stop_signum
    _stop_signum = None  # a stop seen by an earlier recording in this process is not ours
    if signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        return contextlib.nullcontext()
    return handled(_on_stop_signal, (signal.SIGINT,))


def _signals_only_remembered() -> contextlib.AbstractContextManager[None]:
    """SIGINT and SIGTERM only remembered, not raised: a second Ctrl-C must not cut short the
    stopping of the workers (which is bounded by STOP_WAIT_S)."""
    return handled(_remember_stop_signal, STOP_SIGNALS)


def _lock_holders(fd: int) -> str:
    """The live processes a lock file names (``pid 12 teleop record, pid 13 worker``)."""
    os.lseek(fd, 0, os.SEEK_SET)
    alive = []
    for line in os.read(fd, 65536).decode(errors="replace").splitlines():
        pid_text, _, role = line.partition(" ")
        if not pid_text.isdigit():
            continue
        try:
            os.kill(int(pid_text), 0)
        except ProcessLookupError:
            continue
        except PermissionError:
            pass  # alive, someone else's
        alive.append(f"pid {pid_text} {role}".strip())
    return ", ".join(alive) or "pid unknown"


def _is_the_file(fd: int, path: Path) -> bool:
    try:
        return os.stat(path).st_ino == os.fstat(fd).st_ino
    except FileNotFoundError:
        return False


@contextlib.contextmanager
def lock_out_dir(out: Path, wait_s: float) -> Iterator[Path]:
    """Hold `out`'s lock file (LOCK_NAME) while recording there; yields its path.

    The recorder takes it exclusively, then shared, and each of its workers shared as well,
    so another recorder's exclusive try fails while any process of this one lives (workers
    whose recorder was killed included). The file names their pids; the kernel drops the
    locks of dead processes, so a file left by ``kill -9`` stops no one.

    Raises:
        RecordError: Another recorder's processes still hold it after `wait_s` [s].
    """
    path = out / LOCK_NAME
    deadline = time.monotonic() + wait_s
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holders = _lock_holders(fd)
            os.close(fd)
            if time.monotonic() >= deadline:
                raise RecordError(
                    f"another teleop record appears to be writing into {out} ({holders}); "
                    "wait for it to end or stop it, or record into another --out"
                ) from None
            time.sleep(0.1)
            continue
        if _is_the_file(fd, path):
            break
        os.close(fd)  # a recorder that just finished deleted it: lock the new one
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()} teleop record\n".encode())
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)  # now the workers can join
        except BlockingIOError:  # another recorder slipped in while the lock was converted
            raise RecordError(f"another teleop record started writing into {out}") from None
        yield path
    finally:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()  # before closing: a recorder waiting on this file sees it go
        os.close(fd)


def _join_lock(path: Path) -> int:
    """A worker's shared hold on its recorder's lock file (kept open until it exits)."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_APPEND)
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except (FileNotFoundError, BlockingIOError):  # the recorder is gone, another one holds it
        raise SystemExit(
            f"teleop record worker {os.getpid()}: {path} is not its recorder's"
        ) from None
    os.write(fd, f"{os.getpid()} worker\n".encode())
    return fd


def _die_with_parent() -> None:
    """Have Linux send this process SIGTERM when the recorder dies, even by ``kill -9``
    (elsewhere `check_stop` notices the new parent pid at the next observation)."""
    if sys.platform.startswith("linux"):
        pr_set_pdeathsig = 1  # <sys/prctl.h>
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)
    check_stop()  # it may have died before the request


def _worker_main(
    conn: Connection, parent_pid: int, lock_path: Path, work: Callable[[Any], Any]
) -> None:
    """A worker process: run `work` on the plans `conn` brings until it brings None or closes."""
    global _parent_pid
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the recorder's to handle
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # blocked since the spawn
    exit_on_sigterm()  # the recorder stops workers with SIGTERM
    _parent_pid = parent_pid
    _die_with_parent()
    lock_fd = _join_lock(lock_path)  # noqa: F841  (held until the process exits)
    # One llvmpipe raster thread per worker: the workers already fill the cores.
    os.environ.setdefault("LP_NUM_THREADS", "1")
    while True:
        try:
            plan = conn.recv()
        except EOFError:
            return  # the recorder is gone
        if plan is None:
            return
        try:
            reply: tuple[Any, ...] = ("done", work(plan))
        except Exception as e:
            reply = ("error", _picklable(e), traceback.format_exc())
        conn.send(reply)


def _picklable(e: Exception) -> Exception:
    try:
        pickle.dumps(e)
    except Exception:
        return RuntimeError(f"{type(e).__name__}: {e}")
    return e


@dataclass
class _Worker:
    """A worker process, the recorder's end of its pipe and the episode it records."""

    process: BaseProcess
    conn: Connection
    plan: Any = None  # the plan it works on (an object with an `episode_id`), or None

    def give(self, plan: Any) -> None:
        self.plan = plan
        try:
            self.conn.send(plan)
        except OSError:  # its end is closed: it died
            raise self.died() from None

    def died(self) -> RecordWorkerError:
        self.process.join(1.0)  # it is exiting: let its exit code come in
        code = self.process.exitcode
        how = (
            "still running, its pipe closed"
            if code is None
            else f"killed by {signal.Signals(-code).name}"
            if code < 0
            else f"exit code {code}"
        )
        eid = getattr(self.plan, "episode_id", "?")
        return RecordWorkerError(
            f"worker pid {self.process.pid} died while recording {eid} ({how}); its output, "
            "if any, is above. Finished episodes are kept: run the same command to record "
            "the rest"
        )


def _start_workers(
    pool: list[_Worker], n: int, lock_path: Path, work: Callable[[Any], Any]
) -> None:
    """Start `n` workers, appending each to `pool` (so that all started ones get stopped)."""
    ctx = multiprocessing.get_context("spawn")  # a fresh interpreter: no forked GL state
    # Spawned with SIGINT blocked, which they inherit: a Ctrl-C while a worker is still
    # importing would kill it with a traceback. The recorder still gets it (any thread).
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        for _ in range(n):
            mine, theirs = ctx.Pipe()
            proc = ctx.Process(
                target=_worker_main, args=(theirs, os.getpid(), lock_path, work), daemon=True
            )
            pool.append(_Worker(proc, mine))
            proc.start()
            theirs.close()
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


def _stop_workers(pool: list[_Worker], terminate: bool) -> None:
    """Wait for the workers to exit, after SIGTERM if `terminate` (they unwind their episodes,
    deleting the .tmp); SIGKILL those still there after STOP_WAIT_S (a .tmp stays, which the
    next run deletes)."""
    with _signals_only_remembered():
        started = [w for w in pool if w.process.pid is not None]
        if terminate:
            for w in started:
                if w.process.is_alive():
                    w.process.terminate()
        deadline = time.monotonic() + STOP_WAIT_S
        for w in started:
            w.process.join(max(0.0, deadline - time.monotonic()))
        for w in started:
            if w.process.is_alive():
                w.process.kill()
                w.process.join()
        for w in pool:
            w.conn.close()


def run_pool(
    plans: list[T], workers: int, lock_path: Path, work: Callable[[T], R]
) -> Generator[R, None, None]:
    """Run `work` (a module-level function, so that spawned workers import it) on `plans`
    on spawned workers, yielding results as they come.

    Any exception here (an episode's error, Ctrl-C, SIGTERM, a worker that died, the caller
    closing the generator) stops every worker before it propagates.
    """
    todo = list(plans)
    pool: list[_Worker] = []
    finished = False
    try:
        _start_workers(pool, min(workers, len(plans)), lock_path, work)
        for w in pool:
            w.give(todo.pop(0))
        while busy := [w for w in pool if w.plan is not None]:
            wait([w.conn for w in busy] + [w.process.sentinel for w in busy], timeout=_POLL_S)
            check_stop()
            for w in busy:
                if w.conn.poll():  # a reply first: a worker may reply and die at once
                    try:
                        reply = w.conn.recv()
                    except EOFError:
                        raise w.died() from None
                    if reply[0] == "error":
                        raise reply[1] from _WorkerTraceback(reply[2])
                    w.plan = None
                    if todo:
                        w.give(todo.pop(0))
                    yield reply[1]
                elif not w.process.is_alive():
                    raise w.died()
        for w in pool:
            with contextlib.suppress(OSError):  # one that died after its last reply
                w.conn.send(None)
        finished = True
    finally:
        _stop_workers(pool, terminate=not finished)
    check_stop()  # a Ctrl-C while they were exiting

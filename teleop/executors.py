"""Where the runs of a study and the episodes of a recording execute: in this process, one after
the other (`LocalExecutor`), or as Ray tasks on a cluster (`RayExecutor`, `--executor ray`).

Both yield ``(index, result)`` as each task finishes; the caller writes the outputs, so they
land where they always have. The Ray executor imports ray only when it connects (ray is the
optional extra ``pip install '.[ray]'``); it probes every node with CPUs first (the project
imports, its code is this host's, the input files are there), submits one task per item,
tries a failed task once more (an exception or a crashed worker alike) and, once every task
has finished, raises `TaskFailedError` naming those that failed twice. docs/scaling.md.
"""

from __future__ import annotations

import abc
import contextlib
import hashlib
import importlib.util
import logging
import os
import re
import secrets
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Generator, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Self, TypeVar

from tqdm import tqdm

from estimator.stop_signals import signals_deferred

T = TypeVar("T")
R = TypeVar("R")

#: The executors `--executor` names.
EXECUTOR_NAMES = ("local", "ray")
#: How `--executor ray` is installed, for the error when ray is missing.
RAY_INSTALL = "pip install '.[ray]'"
#: Attempts per Ray task: a failed one (exception or crashed worker) is tried once more.
RAY_ATTEMPTS = 2
#: Environment variables of this process that every Ray task gets (a node's `ray start` set
#: its own): the GL backend decides how frames are rendered, so every node renders alike.
FORWARDED_ENV = ("MUJOCO_GL", "PYOPENGL_PLATFORM")
#: Thread counts of the numeric libraries, which a task also gets as this process has them:
#: OpenBLAS splits its work by thread count, which moves the last bits of the results (a
#: recording at 1 thread and at 2 differs in dq by 1e-16), and Ray would set
#: OMP_NUM_THREADS=1 in its workers.
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
#: The packages whose source the node probe compares with this host's.
PROJECT_PACKAGES = ("robots", "teleop", "estimator")
#: [s] How long the node probe may take (a worker's start and the project's imports).
PROBE_TIMEOUT_S = 180.0
#: [s] How long a TCP connection to the head may take before the address is refused.
CONNECT_TIMEOUT_S = 3.0
#: [s] How long cancelled tasks get to unwind (their estimator services closed, their scratch
#: folders removed) before the driver disconnects.
CANCEL_WAIT_S = 10.0
#: [s] How often the driver looks up from waiting on tasks (Ctrl-C and SIGTERM land then).
_POLL_S = 0.5
#: Ray reads this at import: "0" gives the node the loopback address, so a cluster on this host
#: listens on 127.0.0.1 only (on Linux, `--node-ip-address 127.0.0.1` alone is replaced by the
#: host's address and every port listens on all interfaces). Set for a Ray instance of this
#: process; a driver of a head kept on loopback (`LocalRayHead`) needs it set as well.
LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
#: Lines of a failed task's traceback that `TaskFailedError` shows.
_TRACEBACK_LINES = 15


class ExecutorError(RuntimeError):
    """The executor cannot run anything: ray missing, the cluster unreachable, or a node that
    cannot run the project's tasks (nothing was run)."""


@dataclass(frozen=True)
class TaskFailure:
    """One failed attempt of a task.

    Attributes:
        index: The task's item in the list given to `Executor.run`.
        label: What the task is (``push / zero / seed 1``, an episode id).
        attempt: Which attempt failed, from 1.
        error: The error in one line (``RuntimeError: boom (node 10.0.0.5)``).
        traceback: The task's traceback as the node saw it ("" for a crashed worker).
    """

    index: int
    label: str
    attempt: int
    error: str
    traceback: str = ""


class TaskFailedError(RuntimeError):
    """Tasks that failed on every attempt; the others finished and their results were yielded."""

    def __init__(self, failures: Sequence[TaskFailure], total: int) -> None:
        self.failures = tuple(failures)
        lines = [f"{len(failures)} of {total} task(s) failed {RAY_ATTEMPTS} times:"]
        lines += [f"  {f.label}: {f.error}" for f in failures]
        first = failures[0].traceback.strip().splitlines()[-_TRACEBACK_LINES:]
        if first:
            lines += [f"the traceback of {failures[0].label} ends:", *first]
        super().__init__("\n".join(lines))


def executor_problem(
    executor: str, address: str | None, parallel: int, parallel_flag: str
) -> str | None:
    """Why `executor` with `address` and `parallel` local processes (given by
    `parallel_flag`: --jobs, --workers) cannot go together, in a sentence; None if they can."""
    if executor not in EXECUTOR_NAMES:
        return f"--executor must be one of {', '.join(EXECUTOR_NAMES)}, not {executor!r}"
    if address is not None and executor != "ray":
        return (
            "--ray-address names the Ray cluster of --executor ray: give --executor ray too "
            "(the local executor runs everything on this host)"
        )
    if address is not None and not address.strip():
        return "--ray-address is empty: give HOST:PORT of the cluster's head, or leave it out"
    if executor == "ray" and parallel > 1:
        return (
            f"{parallel_flag} {parallel} starts processes on this host; with --executor ray the "
            "cluster runs the tasks, as many at once as its nodes have CPUs (`ray start "
            f"--num-cpus N`): leave {parallel_flag} out"
        )
    return None


class Executor(abc.ABC):
    """Runs a function on each of a list of items; a context manager (`close` on exit)."""

    @abc.abstractmethod
    def run(
        self,
        work: Callable[[T], R],
        items: Sequence[T],
        labels: Sequence[str],
        on_start: Callable[[int], None] | None = None,
    ) -> Generator[tuple[int, R], None, None]:
        """Yield ``(index, work(items[index]))`` as each finishes (in any order).

        `work` must be a module-level function (the Ray executor sends it to other
        processes by name); `labels` name the items in messages; `on_start(index)` is called
        as an item starts where the executor knows when (the local one)."""

    def close(self) -> None:  # noqa: B027  (most executors hold nothing)
        """Release what the executor holds (the Ray connection)."""

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class LocalExecutor(Executor):
    """Each item in this process, one after the other, in order; an error propagates at once
    (what `teleop study` and `teleop record` always did without --jobs / --workers)."""

    def run(
        self,
        work: Callable[[T], R],
        items: Sequence[T],
        labels: Sequence[str],
        on_start: Callable[[int], None] | None = None,
    ) -> Generator[tuple[int, R], None, None]:
        for i, item in enumerate(items):
            if on_start is not None:
                on_start(i)
            yield i, work(item)


def project_fingerprint() -> str:
    """A digest of the project's Python source (PROJECT_PACKAGES) as this interpreter finds
    it: two hosts with equal fingerprints run the same code."""
    h = hashlib.sha256()
    for name in PROJECT_PACKAGES:
        spec = importlib.util.find_spec(name)
        if spec is None or not spec.submodule_search_locations:
            h.update(f"{name}: missing\0".encode())
            continue
        root = Path(list(spec.submodule_search_locations)[0])
        for path in sorted(root.rglob("*.py")):
            h.update(f"{name}/{path.relative_to(root).as_posix()}\0".encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def file_digest(path: str | Path) -> str:
    """sha256 of a file's bytes (hex), "" if it is not a readable file."""
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return ""


@contextlib.contextmanager
def _cwd(path: str) -> Iterator[None]:
    """In `path` (the driver's folder, so its relative paths mean the same here) when this node
    has it; back where it was after (Ray reuses its worker processes)."""
    before = os.getcwd()
    if os.path.isdir(path):
        os.chdir(path)
    try:
        yield
    finally:
        os.chdir(before)


def _probe(cwd: str, inputs: Mapping[str, str]) -> dict[str, Any]:
    """What the driver checks of a node, run there as a task."""
    with _cwd(cwd):
        differ = [p for p, digest in inputs.items() if file_digest(p) != digest]
    return {"host": socket.gethostname(), "fingerprint": project_fingerprint(), "differ": differ}


def _call(work: Callable[[T], R], item: T, cwd: str) -> R:
    """One task: `work(item)` in the driver's folder."""
    with _cwd(cwd):
        return work(item)


def task_environment() -> dict[str, str]:
    """The environment variables every Ray task gets: FORWARDED_ENV and THREAD_ENV as set
    here, and OMP_NUM_THREADS, when unset here, as the libraries count by default (one thread
    per CPU this process may run on)."""
    env = {k: os.environ[k] for k in (*FORWARDED_ENV, *THREAD_ENV) if k in os.environ}
    env.setdefault("OMP_NUM_THREADS", str(len(os.sched_getaffinity(0))))
    return env


def _local_instance_env() -> dict[str, str]:
    """What the environment of a Ray instance of this process sets: loopback only, no usage
    statistics, and token authentication with a token of its own, kept in the environment of
    its processes (Ray would write one to ~/.ray/auth_token), unless RAY_AUTH_MODE says
    otherwise."""
    env = {LOOPBACK_ENV: "0"}
    if "RAY_USAGE_STATS_ENABLED" not in os.environ:
        env["RAY_USAGE_STATS_ENABLED"] = "0"
    if "RAY_AUTH_MODE" not in os.environ:
        env |= {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32)}
    return env


@contextlib.contextmanager
def _signal_handlers_kept() -> Iterator[None]:
    """Put back the SIGINT and SIGTERM handlers after the block: ray.init sets its own (SIGTERM
    exits at once, with neither the command's clean-up nor its exit code)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    kept = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for signum, handler in kept.items():
            if handler is not None:
                signal.signal(signum, handler)


def _check_reachable(address: str) -> None:
    """Refuse a HOST:PORT nothing answers on within CONNECT_TIMEOUT_S (ray.init would retry
    for minutes); other forms (``auto``, ``ray://``) are left to Ray."""
    host, sep, port = address.rpartition(":")
    if not sep or "://" in address or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), CONNECT_TIMEOUT_S).close()
    except OSError as e:
        raise ExecutorError(
            f"cannot reach the Ray cluster at {address} ({e.strerror or e}): start its head "
            f"there with `ray start --head --port {port}`, or check --ray-address"
        ) from None


def _error_line(e: BaseException) -> tuple[str, str]:
    """(one line, traceback) of an error `ray.get` raised for a task."""
    from ray.exceptions import RayTaskError

    if isinstance(e, RayTaskError):
        cause = e.cause
        text = f"{type(cause).__name__}: {cause}".strip().splitlines()
        trace = str(e)  # "ray::_call() (pid=12, ip=10.0.0.5)", then the task's traceback
        node = re.search(r"\bip=([^,)\s]+)", trace.split("\n", 1)[0])
        where = f" (node {node.group(1)})" if node else ""
        return f"{text[0] if text else type(cause).__name__}{where}", trace
    first = str(e).strip().splitlines()
    return f"{type(e).__name__}: {first[0] if first else ''}", ""


class RayExecutor(Executor):
    """One Ray task per item on the cluster at `address` (None: a Ray instance of this
    process on this host, stopped by `close`).

    Args:
        address: The head's HOST:PORT (`ray start --head --port PORT`), ``auto``, or None.
        inputs: Files the tasks read (scenarios, models), as the driver names them; each node
            must have them with the same contents (checked before any task starts).
        num_cpus: CPUs a task holds: how many run at once on a node is its CPUs over this.
    """

    def __init__(
        self, address: str | None = None, inputs: Sequence[str | Path] = (), num_cpus: float = 1
    ) -> None:
        self.address = address
        self.inputs = {str(p): file_digest(p) for p in inputs}
        self.num_cpus = num_cpus
        self.retries: list[TaskFailure] = []  # failed attempts that were tried again
        self._ray: Any = None
        self._restore: dict[str, str | None] = {}

    def connect(self) -> None:
        """Connect (or start the local instance) and probe the nodes; done by `run` if not yet.

        Raises:
            ExecutorError: ray is missing, the cluster is unreachable, or a node cannot run the
                project's tasks (the message names it and says what to install).
        """
        if self._ray is not None:
            return
        if self.address is not None:
            _check_reachable(self.address)
        env = _local_instance_env() if self.address is None else {}
        self._restore = {k: os.environ.get(k) for k in env}
        os.environ.update(env)  # before ray is imported: it reads them then
        try:
            import ray
            from ray._private import ray_constants
        except ImportError:
            self._restore_env()
            raise ExecutorError(
                f"--executor ray needs the ray package, which is not installed here: {RAY_INSTALL} "
                "(in the checkout; every node of the cluster needs it too)"
            ) from None
        if self.address is None:  # LOOPBACK_ENV is read at import: ray may have been before
            ray_constants.ENABLE_RAY_CLUSTER = False
        try:
            with _signal_handlers_kept():
                ray.init(
                    address=self.address or "local",
                    runtime_env={"env_vars": task_environment()},
                    include_dashboard=False if self.address is None else None,
                    logging_level=logging.WARNING,
                )
        except Exception as e:
            self._restore_env()
            where = f"the Ray cluster at {self.address}" if self.address else "a Ray instance here"
            raise ExecutorError(f"cannot connect to {where}: {e}") from None
        self._ray = ray
        try:
            self._probe_nodes()
        except BaseException:
            self.close()
            raise

    def _probe_nodes(self) -> None:
        ray = self._ray
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        nodes = [n for n in ray.nodes() if n["Alive"] and n["Resources"].get("CPU", 0) > 0]
        if not nodes:
            raise ExecutorError(
                f"the Ray cluster at {self.address} has no node with CPUs to run tasks on"
            )
        probe = ray.remote(num_cpus=0, max_retries=0)(_probe)
        refs = {
            n["NodeID"]: probe.options(
                scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)
            ).remote(os.getcwd(), self.inputs)
            for n in nodes
        }
        mine = project_fingerprint()
        self._wait(list(refs.values()), len(refs), PROBE_TIMEOUT_S)
        for node in nodes:
            where = f"node {node['NodeManagerAddress']}"
            try:
                with signals_deferred():
                    seen = ray.get(refs[node["NodeID"]], timeout=1.0)
            except Exception as e:
                line, _ = _error_line(e)
                raise ExecutorError(
                    f"{where} cannot run the project's tasks ({line}): install the project "
                    f"there ({RAY_INSTALL}) in the environment whose `ray start` runs the node"
                ) from None
            where += f" ({seen['host']})"
            if seen["fingerprint"] != mine:
                raise ExecutorError(
                    f"{where} runs other project code than this host (source digest "
                    f"{seen['fingerprint']}, here {mine}): install the same checkout on every "
                    "node, or the results would not be this code's"
                )
            if seen["differ"]:
                raise ExecutorError(
                    f"{where} lacks these input files, or has other contents under their names: "
                    f"{', '.join(seen['differ'])} (tasks read them at the same paths, relative "
                    f"ones from {os.getcwd()}): copy them there or use a shared disk"
                )

    def run(
        self,
        work: Callable[[T], R],
        items: Sequence[T],
        labels: Sequence[str],
        on_start: Callable[[int], None] | None = None,
    ) -> Generator[tuple[int, R], None, None]:
        """As `Executor.run`; results come in the order tasks finish. A failed attempt is
        noted on stderr and tried again; `TaskFailedError` at the end names those that failed
        RAY_ATTEMPTS times. An exception here (Ctrl-C, SIGTERM, closing the generator) cancels
        the tasks still running (each unwinds, closing its estimator service).

        Raises:
            ExecutorError: As `connect`.
            TaskFailedError: After every other task has finished.
        """
        self.connect()
        ray = self._ray
        task = ray.remote(num_cpus=self.num_cpus, max_retries=0)(_call)
        cwd = os.getcwd()
        pending: dict[Any, tuple[int, int]] = {}  # ref -> (index, attempt)
        failures: list[TaskFailure] = []
        try:
            for i, item in enumerate(items):
                pending[task.remote(work, item, cwd)] = (i, 1)
            while pending:
                for ref in self._wait(list(pending), 1):
                    i, attempt = pending.pop(ref)
                    try:
                        with signals_deferred():
                            result = ray.get(ref)
                    except Exception as e:
                        line, trace = _error_line(e)
                        failure = TaskFailure(i, labels[i], attempt, line, trace)
                        if attempt < RAY_ATTEMPTS:
                            self.retries.append(failure)
                            tqdm.write(
                                f"teleop: {labels[i]} failed ({line}); trying it again "
                                f"(attempt {attempt + 1} of {RAY_ATTEMPTS})",
                                file=sys.stderr,
                            )
                            pending[task.remote(work, items[i], cwd)] = (i, attempt + 1)
                        else:
                            failures.append(failure)
                        continue
                    yield i, result
        finally:
            for ref in pending:  # an error, Ctrl-C, SIGTERM or the caller stopping early
                with contextlib.suppress(Exception):
                    ray.cancel(ref)  # KeyboardInterrupt in the task: it unwinds
            if pending:
                self._wait(list(pending), len(pending), CANCEL_WAIT_S)
        if failures:
            raise TaskFailedError(sorted(failures, key=lambda f: f.index), len(items))

    def _wait(self, refs: list[Any], n: int, timeout_s: float | None = None) -> list[Any]:
        """The first `n` of `refs` done (fewer after `timeout_s` [s]). Ctrl-C and SIGTERM are
        held while Ray waits and land between its calls: a handler's exception raised inside
        one comes out as a SystemError."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        done: list[Any] = []
        while len(done) < n and (deadline is None or time.monotonic() < deadline):
            with signals_deferred():
                ready, _ = self._ray.wait(
                    [r for r in refs if r not in done], num_returns=n - len(done), timeout=_POLL_S
                )
            done += ready
        return done

    def close(self) -> None:
        """Disconnect (a local instance stops with it) and restore the environment."""
        if self._ray is not None:
            self._ray.shutdown()
            self._ray = None
        self._restore_env()

    def _restore_env(self) -> None:
        for key, value in self._restore.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        self._restore = {}

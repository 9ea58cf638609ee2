"""The estimator service as a child process of the client: starting `estimator serve` on a free
loopback port, draining its output (a tail for error messages, the ready line), stopping it."""

from __future__ import annotations

import json
import os
import subprocess
import threading
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from estimator.transport.protocol import READY_MARKER, Keys
from estimator.transport.session import free_loopback_port

TERMINATE_WAIT_S = 2.0


KILL_WAIT_S = 5.0


_OUTPUT_TAIL_LINES = 40


class ChildOutput:
    """Drains a child's merged stdout/stderr on a thread; keeps a tail and the ready line."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.tail: deque[str] = deque(maxlen=_OUTPUT_TAIL_LINES)
        self.ready: dict[str, Any] | None = None
        self.ready_event = threading.Event()
        self._thread = threading.Thread(target=self._drain, args=(proc,), daemon=True)
        self._thread.start()

    def _drain(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            if self.ready is None and line.startswith(READY_MARKER):
                try:
                    self.ready = json.loads(line[len(READY_MARKER) :])
                except json.JSONDecodeError:
                    self.ready = {}
                self.ready_event.set()
            else:
                self.tail.append(line.rstrip("\n"))
        proc.stdout.close()
        self.ready_event.set()  # EOF: the child is gone, wake the waiter

    def join(self, timeout_s: float) -> None:
        self._thread.join(timeout_s)

    def text(self) -> str:
        return "\n".join(self.tail) or "(no output)"


@dataclass
class ServiceChild:
    """A spawned service: its process, its output, where it listens, its keys."""

    process: subprocess.Popen[str]
    output: ChildOutput
    endpoint: str
    keys: Keys


def stop_process(proc: subprocess.Popen[str], shutdown_wait_s: float) -> None:
    """Wait for a SHUTDOWN to take effect, then SIGTERM, then SIGKILL; always reaps."""
    for step, wait_s in (
        (None, shutdown_wait_s),
        (proc.terminate, TERMINATE_WAIT_S),
        (proc.kill, KILL_WAIT_S),
    ):
        if proc.poll() is not None:
            break
        if step is not None:
            step()
        try:
            proc.wait(timeout=wait_s)
            break
        except subprocess.TimeoutExpired:
            continue


def start_child(
    command: Sequence[str], keys: Keys, env: Mapping[str, str] | None = None
) -> ServiceChild:
    """Start one `estimator serve` child (`command`, without its key and endpoint options)
    under `keys` on a free loopback port; returns at once, its output drained on a thread."""
    child_env = dict(env if env is not None else os.environ)
    child_env.setdefault("PYTHONUNBUFFERED", "1")
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    proc = subprocess.Popen(
        [*command, "--run-id", keys.run_id, "--listen", endpoint],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=child_env,
    )
    return ServiceChild(proc, ChildOutput(proc), endpoint, keys)

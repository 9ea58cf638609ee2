"""`SpawnedService`: the `estimator serve` children of a client that runs its own service.

The child the client talks to (started again when another process took its port between
choosing and binding it), and, if wanted, a warm standby beside it (interpreter, torch and
model loaded) that `EstimatorClient.restart` takes over instead of starting from scratch.
Starting, waiting for the ready line and stopping one child is `child_process`.
"""

from __future__ import annotations

import secrets
import subprocess
import time
from collections.abc import Mapping, Sequence

from estimator.exceptions import ServiceUnavailableError
from estimator.stop_signals import signals_deferred
from estimator.transport.child_process import ChildOutput, ServiceChild, start_child, stop_process
from estimator.transport.protocol import EXIT_OPEN_FAILED, Keys

#: Spawn attempts when the chosen port was taken between choosing and binding.
SPAWN_ATTEMPTS = 3


class SpawnedService:
    """The current child of a spawning client and its standby; one thread only."""

    def __init__(
        self, command: Sequence[str], env: Mapping[str, str] | None, *, standby: bool
    ) -> None:
        """`command`: `estimator serve ...` without its key and endpoint options; `env`: the
        children's environment (default: ours); `standby`: keep a warm standby started."""
        self.command = list(command)
        self.env = dict(env) if env is not None else None
        self.standby_wanted = standby
        self.standby: ServiceChild | None = None
        self.process: subprocess.Popen[str] | None = None  # the current child, until stopped
        self.output: ChildOutput | None = None  # its output, kept after it stopped

    def output_note(self) -> str:
        """The tail of the current (or last) child's output, for an error message."""
        return f"; its output ends with:\n{self.output.text()}" if self.output else ""

    def start(self, keys: Keys, deadline: float, timeout_s: float) -> str:
        """Start a child under `keys` and wait until `deadline` (time.monotonic) for its
        ready line; returns the endpoint it listens on. `timeout_s` [s] is only named in
        the error.

        Raises:
            ServiceUnavailableError: It exited or did not come up in time (its output's tail
                in the message); a taken port is tried again, `SPAWN_ATTEMPTS` in all.
        """
        for _ in range(SPAWN_ATTEMPTS):
            # Ctrl-C or SIGTERM held until the child is this client's: one landing between
            # Popen and here left a child no close() knew of (it lived on until its
            # parent-pid watch noticed the exit)
            with signals_deferred():
                child = start_child(self.command, keys, self.env)
                self.process, self.output = child.process, child.output
            output, proc = child.output, child.process
            output.ready_event.wait(max(0.0, deadline - time.monotonic()))
            if output.ready is not None:
                return child.endpoint
            try:  # its output ended (it is exiting) or the deadline passed
                code = proc.wait(timeout=1.0)
            except subprocess.TimeoutExpired:
                raise ServiceUnavailableError(
                    f"estimator service did not come up within {timeout_s:g} s" + self.output_note()
                ) from None
            if code != EXIT_OPEN_FAILED:  # only a taken port is worth another try
                break
        raise ServiceUnavailableError(
            f"estimator service exited with code {self.process.returncode if self.process else '?'}"
            " before it was ready" + self.output_note()
        )

    def adopt(self, standby: ServiceChild, deadline: float) -> None:
        """Make `standby` the current child, waiting until `deadline` for its ready line.

        Raises:
            ServiceUnavailableError: It exited or was not ready in time.
        """
        self.process, self.output = standby.process, standby.output
        standby.output.ready_event.wait(max(0.0, deadline - time.monotonic()))
        if standby.output.ready is None:
            code = standby.process.poll()
            raise ServiceUnavailableError(
                "the standby estimator service "
                + (f"exited with code {code}" if code is not None else "was not ready in time")
                + self.output_note()
            )

    def launch_standby(self, prefix: str) -> None:
        """Start the standby child (its own run id under `prefix`), if wanted and none runs;
        returns at once (it loads in the background, and `adopt` waits for it)."""
        if self.standby_wanted and self.standby is None:
            with signals_deferred():  # as in `start`
                self.standby = start_child(
                    self.command, Keys(prefix, secrets.token_hex(6)), self.env
                )

    def take_standby(self) -> ServiceChild | None:
        """The standby, now no longer held as one; None if there is none or it died idle."""
        standby, self.standby = self.standby, None
        if standby is not None and standby.process.poll() is not None:
            standby.output.join(1.0)  # it died idle: start one from scratch instead
            return None
        return standby

    def stop_standby(self) -> None:
        """Kill the standby, if any (it holds no work)."""
        standby, self.standby = self.standby, None
        if standby is not None:
            stop_process(standby.process, 0.0)
            standby.output.join(1.0)

    def stop(self, shutdown_wait_s: float) -> None:
        """Stop the current child (`child_process.stop_process`) and reap it."""
        proc = self.process
        if proc is not None:
            stop_process(proc, shutdown_wait_s)
            if self.output is not None:
                self.output.join(1.0)
            self.process = None

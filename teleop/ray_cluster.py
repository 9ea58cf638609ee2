"""`LocalRayHead`: a one-node Ray cluster on 127.0.0.1, for the tests and benchmarks of
`--executor ray` (what `ray start --head` on a cluster's first host is, kept on loopback).

It is `ray start --head --block` in a session of its own, with a private temp folder, no
dashboard, nothing listening beyond 127.0.0.1 and a token of its own (Ray's token
authentication: no other process of this host can use it without `client_env`); `stop` ends
it by its own process ids (the `ray start` process, then whatever of its session is left),
never by name as `ray stop` would, which ends every Ray cluster of the user on this host.
ray itself is not imported.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from types import TracebackType
from typing import Self

from teleop.executors import LOOPBACK_ENV

#: The line `ray start --block` prints once the node is up.
_READY = "block forever"
#: [s] How long the head may take to come up.
START_TIMEOUT_S = 90.0
#: [s] How long its processes get to exit after SIGTERM before they are killed.
STOP_WAIT_S = 20.0


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _session_pids(sid: int) -> list[int]:
    """The live processes of session `sid` (Linux: /proc), but none that are zombies."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()  # after "pid (comm)": state ppid pgrp session
        if int(fields[3]) == sid and fields[0] != "Z":
            pids.append(int(entry.name))
    return pids


def _die_with_us() -> None:
    """In the `ray start` child: SIGTERM when the process that started it dies (Linux), so a
    test run killed with SIGKILL takes the cluster along (its processes share its fate)."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None).prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG


class LocalRayHead:
    """A Ray head on 127.0.0.1 with `num_cpus` CPUs (tasks at once); `address` is its
    HOST:PORT for `--ray-address`, and a driver connects with `client_env` in its environment.
    A context manager: started on entry, stopped on exit."""

    def __init__(self, num_cpus: int, port: int | None = None) -> None:
        self.num_cpus = num_cpus
        self.port = port or free_port()
        self.address = f"127.0.0.1:{self.port}"
        #: What a driver's environment needs to connect: the token, and the loopback setting
        #: (Ray reads both when it is first imported).
        self.client_env = {
            "RAY_AUTH_MODE": "token",
            "RAY_AUTH_TOKEN": secrets.token_hex(32),
            LOOPBACK_ENV: "0",
        }
        self.process: subprocess.Popen[str] | None = None
        self.sid = 0  # the session of its processes (the `ray start` process's id), once started
        self._temp_dir = ""
        self._lines: list[str] = []

    def start(self, timeout_s: float = START_TIMEOUT_S) -> None:
        """Start it and wait until it is up.

        Raises:
            RuntimeError: It exited or did not come up within `timeout_s` [s] (its output's
                tail in the message; nothing of it is left running).
        """
        ray_cli = Path(sys.executable).with_name("ray")
        if not ray_cli.exists():
            raise RuntimeError(f"no `ray` next to {sys.executable}: pip install '.[ray]'")
        self._temp_dir = tempfile.mkdtemp(prefix="teleop-ray-")
        argv = [str(ray_cli), "start", "--head", "--block", "--node-ip-address", "127.0.0.1"]
        argv += [f"--port={self.port}", f"--num-cpus={self.num_cpus}", "--num-gpus=0"]
        argv += ["--include-dashboard=false", "--disable-usage-stats"]
        argv += [f"--temp-dir={self._temp_dir}"]
        env = dict(os.environ, **self.client_env)
        self.process = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
            start_new_session=True,  # its processes are found, and ended, by its session id
            preexec_fn=_die_with_us,
        )
        self.sid = self.process.pid
        ready = threading.Event()
        threading.Thread(target=self._read, args=(ready,), daemon=True).start()
        if not ready.wait(timeout_s) or self.process.poll() is not None:
            tail = "".join(self._lines[-20:])
            self.stop()
            raise RuntimeError(f"`ray start --head` did not come up; its output ends:\n{tail}")

    def _read(self, ready: threading.Event) -> None:
        assert self.process is not None and self.process.stdout is not None
        for line in self.process.stdout:  # drained to the end: a full pipe would block it
            self._lines.append(line)
            if _READY in line:
                ready.set()
        ready.set()  # it exited

    def stop(self) -> None:
        """SIGTERM `ray start` (which stops its node), then SIGKILL what is left of its session
        after STOP_WAIT_S; remove its temp folder."""
        proc, self.process = self.process, None
        if proc is not None:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(STOP_WAIT_S)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            deadline = time.monotonic() + STOP_WAIT_S
            while (left := _session_pids(self.sid)) and time.monotonic() < deadline:
                time.sleep(0.1)  # its node's processes exit on their own after it
            for pid in left:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
        if self._temp_dir:
            shutil.rmtree(self._temp_dir, ignore_errors=True)
            self._temp_dir = ""

    def pids(self) -> list[int]:
        """The live processes of the cluster (its session), `ray start` included; after
        `stop`, those that outlived it (none)."""
        return _session_pids(self.sid) if self.sid else []

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

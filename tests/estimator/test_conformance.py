"""Conformance: a client written from docs/protocol.md alone drives a real `estimator serve`.

The client below is what a third party would write: it uses zenoh, struct, json and the
standard library only, imports nothing from this project, and hard-codes the magic, the
version, the type numbers and the byte layouts as the doc's tables give them. If the service
and the doc part ways, this test fails where a third party's client would.
"""

from __future__ import annotations

import json
import math
import os
import queue
import secrets
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, NamedTuple

import pytest
import zenoh

# ----------------------------------------------------------------- constants from the doc

MAGIC = b"HRCT"
VERSION = 1
OBSERVATION, WRENCH, CONTROL, STATUS = 1, 2, 3, 4  # header byte 6
RESET, SHUTDOWN, PING = 1, 2, 3  # control command
REJECTED, PONG, RESET_DONE, ESTIMATOR_ERROR, SHUTDOWN_NOTICE = 1, 2, 3, 4, 5  # status kind
UNKNOWN_SEQ = 2**64 - 1
RAW = 0  # frame encoding
READY_MARKER = "estimator-service-ready"
PREFIX = "haptic_rcnn_teleop"

#: Generous for a loaded two-core machine; nothing here waits unless something is wrong [s].
WAIT_S = 10.0


HEADER_SIZE = 12


def assert_layout(
    fields: list[tuple[int, str]], total: int, start: int = HEADER_SIZE
) -> struct.Struct:
    """The little-endian struct of a doc table's rows (offset, struct code) that begins at byte
    `start` of the message, after checking that each row starts where the doc says and that
    the table ends at byte `total`."""
    fmt = "<"
    for offset, code in fields:
        assert start + struct.calcsize(fmt) == offset, (fmt, code, offset)
        fmt += code
    assert start + struct.calcsize(fmt) == total, (fmt, total)
    return struct.Struct(fmt)


HEADER = assert_layout(  # magic, version, type, flags, body length
    [(0, "4s"), (4, "H"), (6, "B"), (7, "B"), (8, "I")], HEADER_SIZE, start=0
)
OBS_FIXED = assert_layout(  # seq, sim_time_s, wall_time_s, n_frames, nq, nv, task_len
    [(12, "Q"), (20, "d"), (28, "d"), (36, "H"), (38, "H"), (40, "H"), (42, "H")], 44
)
FRAME = assert_layout(  # encoding, channels, height, width, reserved, data_len
    [(0, "B"), (1, "B"), (2, "H"), (4, "H"), (6, "H"), (8, "I")], 12, start=0
)
WRENCH_BODY = assert_layout(  # seq, wrench (6), received_wall_s, computed_wall_s, compute_time_s
    [(12, "Q"), (20, "6d"), (68, "d"), (76, "d"), (84, "d")], 92
)
CONTROL_BODY = assert_layout(  # command, padding, token, wall_time_s
    [(12, "B"), (13, "7x"), (20, "Q"), (28, "d")], 36
)
STATUS_BODY = assert_layout(  # kind, padding, token, rejected_total, wall_time_s, text_len
    [(12, "B"), (13, "7x"), (20, "Q"), (28, "Q"), (36, "d"), (44, "H")], 46
)


# ----------------------------------------------------------------- the third party's codec


class Wrench(NamedTuple):
    seq: int
    wrench: tuple[float, ...]  # [Fx Fy Fz (N), Tx Ty Tz (N m)]
    received_wall_s: float
    computed_wall_s: float
    compute_time_s: float


class Notice(NamedTuple):
    kind: int
    token: int
    rejected_total: int
    wall_time_s: float
    text: str


def header(message_type: int, body: bytes) -> bytes:
    return HEADER.pack(MAGIC, VERSION, message_type, 0, len(body))


def body_of(payload: bytes, message_type: int) -> bytes:
    """The body of a message of `message_type`, after the doc's header checks."""
    magic, version, mtype, flags, body_len = HEADER.unpack_from(payload)
    assert (magic, version, mtype, flags) == (MAGIC, VERSION, message_type, 0)
    assert body_len == len(payload) - HEADER_SIZE
    return payload[HEADER_SIZE:]


def observation(
    seq: int,
    frames: list[tuple[int, int, bytes]],  # (height, width, raw RGB bytes)
    x_tool: list[float],  # P (3) [m], shaft axis (3), roll [rad], grasper (1 open)
    true_wrench: list[float],  # [N, N m]
    q: list[float],  # [rad]
    dq: list[float],  # [rad/s]
    tau: list[float],  # [N m]
    task: str = "",
    sim_time_s: float = 0.0,
) -> bytes:
    label = task.encode()
    floats = [*x_tool, *true_wrench, *q, *dq, *tau]
    body = OBS_FIXED.pack(seq, sim_time_s, time.time(), len(frames), len(q), len(dq), len(label))
    body += struct.pack(f"<{len(floats)}d", *floats) + label
    for h, w, data in frames:
        body += FRAME.pack(RAW, 3, h, w, 0, len(data)) + data
    return header(OBSERVATION, body) + body


def control(command: int, token: int) -> bytes:
    body = CONTROL_BODY.pack(command, token, time.time())
    return header(CONTROL, body) + body


def decode_wrench(payload: bytes) -> Wrench:
    body = body_of(payload, WRENCH)
    assert len(body) == WRENCH_BODY.size
    seq, *values = WRENCH_BODY.unpack(body)
    return Wrench(seq, tuple(values[:6]), *values[6:])


def decode_notice(payload: bytes) -> Notice:
    body = body_of(payload, STATUS)
    kind, token, rejected_total, wall_time_s, text_len = STATUS_BODY.unpack_from(body)
    assert body[1:8] == bytes(7), "status padding must be zero"
    assert len(body) == STATUS_BODY.size + text_len
    text = body[STATUS_BODY.size :].decode("utf-8")
    return Notice(kind, token, rejected_total, wall_time_s, text)


# ----------------------------------------------------------------- the third party's session


def client_config(endpoint: str, user: str, password: str) -> zenoh.Config:
    """A zenoh client that dials the service's endpoint and nothing else, and presents the
    run's credentials (docs/protocol.md, "zenoh settings")."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", json.dumps([]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("transport/link/tx/queue/size/interactive_high", "16")
    conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return conf


def write_credentials(path: Path, user: str, password: str) -> None:
    """One line user:password in a file only this user may read (mode 0600)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(f"{user}:{password}\n")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def ready_line(proc: subprocess.Popen[str], timeout_s: float) -> dict[str, Any]:
    """The JSON object of the service's ready line (other stdout lines are skipped)."""
    lines: queue.SimpleQueue[str] = queue.SimpleQueue()
    stdout = proc.stdout
    assert stdout is not None

    def read() -> None:
        for line in stdout:
            lines.put(line)

    threading.Thread(target=read, daemon=True).start()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=0.1)
        except queue.Empty:
            assert proc.poll() is None, f"estimator serve exited with code {proc.returncode}"
            continue
        if line.startswith(READY_MARKER + " "):
            doc = json.loads(line[len(READY_MARKER) + 1 :])
            assert isinstance(doc, dict)
            return doc
    raise AssertionError(f"no ready line within {timeout_s:g} s")


def next_item(q: queue.SimpleQueue[Any]) -> Any:
    try:
        return q.get(timeout=WAIT_S)
    except queue.Empty:
        raise AssertionError(f"nothing arrived within {WAIT_S:g} s") from None


# ----------------------------------------------------------------- the test


def test_a_client_from_the_doc_alone_talks_to_a_real_service(tmp_path: Path) -> None:
    """Ready line, liveliness, info, reset, ping, an estimate, four refusals counted one by
    one, and a shutdown that withdraws the token and exits 0, all by the doc's bytes."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_id = secrets.token_hex(6)
    base = f"{PREFIX}/{run_id}"
    user, password = "conformance", secrets.token_urlsafe(24)
    write_credentials(tmp_path / "run.credentials", user, password)
    stderr = (tmp_path / "serve.stderr").open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "estimator.cli", "serve", "--estimator", "zero"]
        + ["--listen", endpoint, "--run-id", run_id]
        + ["--credentials", str(tmp_path / "run.credentials")],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=stderr,
        text=True,
    )
    try:
        ready = ready_line(proc, 3 * WAIT_S)
        assert (ready["prefix"], ready["run_id"], ready["estimator"]) == (PREFIX, run_id, "zero")
        assert (ready["listen"], ready["connect"], ready["pid"]) == ([endpoint], [], proc.pid)

        with zenoh.open(client_config(endpoint, user, password)) as session:
            wrenches: queue.SimpleQueue[bytes] = queue.SimpleQueue()
            notices: queue.SimpleQueue[bytes] = queue.SimpleQueue()
            alive: queue.SimpleQueue[zenoh.SampleKind] = queue.SimpleQueue()
            session.declare_subscriber(
                f"{base}/wrench", lambda s: wrenches.put(s.payload.to_bytes())
            )
            session.declare_subscriber(
                f"{base}/status", lambda s: notices.put(s.payload.to_bytes())
            )
            session.liveliness().declare_subscriber(
                f"{base}/alive", lambda s: alive.put(s.kind), history=True
            )
            obs_pub = session.declare_publisher(
                f"{base}/obs",
                express=True,
                priority=zenoh.Priority.INTERACTIVE_HIGH,
                congestion_control=zenoh.CongestionControl.DROP,
            )
            control_pub = session.declare_publisher(
                f"{base}/control",
                express=True,
                priority=zenoh.Priority.INTERACTIVE_HIGH,
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            assert next_item(alive) == zenoh.SampleKind.PUT

            replies = [r.ok for r in session.get(f"{base}/info", timeout=WAIT_S) if r.ok]
            assert len(replies) == 1
            assert str(replies[0].encoding) == "application/json"
            info = json.loads(replies[0].payload.to_bytes())
            assert (info["estimator"], info["pid"]) == ("zero", proc.pid)
            assert isinstance(info["describe"], dict)
            needs = info["input_needs"]  # zero reads nothing (the doc's table)
            assert (needs["cameras"], needs["frame_hw"], needs["max_frame_px"]) == ([], None, 0)
            assert (needs["n_frames"], needs["tool"], needs["joints"]) == (0, False, None)
            max_bytes = info["max_observation_bytes"]

            control_pub.put(control(RESET, 101))
            notice = decode_notice(next_item(notices))
            assert (notice.kind, notice.token, notice.rejected_total) == (RESET_DONE, 101, 0)
            control_pub.put(control(PING, 102))
            notice = decode_notice(next_item(notices))
            assert (notice.kind, notice.token) == (PONG, 102)
            assert math.isfinite(notice.wall_time_s)

            def obs(seq: int, frames: list[tuple[int, int, bytes]] | None = None) -> bytes:
                """A 7-joint arm, the frames input_needs names (none for zero)."""
                tool = [0.5, 0.0, 0.12, 0.0, 0.0, -1.0, 0.0, 0.0]
                arm = [0.1] * 7, [0.0] * 7, [0.5] * 7
                return observation(seq, frames or [], tool, [0.0] * 6, *arm, sim_time_s=0.02 * seq)

            t_sent = time.time()
            obs_pub.put(obs(0))
            answer = decode_wrench(next_item(wrenches))
            assert answer.seq == 0
            assert all(map(math.isfinite, answer.wrench)) and len(answer.wrench) == 6
            assert t_sent - 1.0 <= answer.received_wall_s <= answer.computed_wall_s
            assert 0.0 <= answer.compute_time_s

            # one 224x224 frame more than zero reads: too large for it, refused unread
            framed = obs(1, [(224, 224, bytes(range(224)) * 224 * 3)])
            assert round(len(framed) / 1000, 1) == 150.9  # the doc's size of such a message
            assert len(framed) > max_bytes
            wrong_magic = b"XXXX" + obs(2)[4:]
            wrong_version = bytearray(obs(3))
            struct.pack_into("<H", wrong_version, 4, VERSION + 1)
            truncated = obs(4)[:-20]  # the header still announces the whole body
            for total, (payload, token) in enumerate(
                [
                    (framed, UNKNOWN_SEQ),
                    (wrong_magic, UNKNOWN_SEQ),  # not our magic: its seq is not read
                    (bytes(wrong_version), 3),
                    (truncated, 4),
                ],
                start=1,
            ):
                obs_pub.put(payload)
                notice = decode_notice(next_item(notices))
                assert (notice.kind, notice.token, notice.rejected_total) == (
                    REJECTED,
                    token,
                    total,
                ), notice
                assert notice.text
            obs_pub.put(obs(5))
            assert decode_wrench(next_item(wrenches)).seq == 5  # it keeps serving

            control_pub.put(control(SHUTDOWN, 103))
            notice = decode_notice(next_item(notices))
            assert (notice.kind, notice.token, notice.rejected_total) == (SHUTDOWN_NOTICE, 0, 4)
            assert next_item(alive) == zenoh.SampleKind.DELETE
        assert proc.wait(timeout=WAIT_S) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=WAIT_S)
        stderr.close()


def test_assert_layout_refuses_a_table_the_struct_does_not_match() -> None:
    """The layout helper fails a row at the wrong offset or a wrong total, so the tables
    above are really checked."""
    wrench = [(12, "Q"), (20, "6d"), (68, "d"), (76, "d"), (84, "d")]
    assert assert_layout(wrench, 92).size == 80
    with pytest.raises(AssertionError):
        assert_layout([(12, "Q"), (21, "6d")], 68)
    with pytest.raises(AssertionError):
        assert_layout(wrench, 93)

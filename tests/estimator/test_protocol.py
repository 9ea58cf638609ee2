"""The wire protocol: exact round trips, and every malformed message refused with ProtocolError."""

from __future__ import annotations

import json
import queue
import struct
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh

from estimator.exceptions import ProtocolError
from estimator.observation import Observation, WrenchEstimate
from estimator.transport.protocol import (
    HEADER_SIZE,
    MAGIC,
    PROTOCOL_VERSION,
    READY_MARKER,
    UNKNOWN_SEQ,
    ControlCommand,
    Keys,
    StatusKind,
    decode_control,
    decode_observation,
    decode_status,
    decode_wrench,
    encode_control,
    encode_observation,
    encode_status,
    encode_wrench,
    peek_header,
    peek_seq,
)
from estimator.transport.security import Credentials, Security, apply_client, write_credentials
from estimator.transport.session import PRIORITY, TX_QUEUE_BATCHES, session_config

# Byte offsets in an observation (docs/protocol.md): header 12, fixed part 32, then float64s.
X_TOOL_OFFSET = HEADER_SIZE + 32
TRUE_WRENCH_OFFSET = X_TOOL_OFFSET + 8 * 8
Q_OFFSET = TRUE_WRENCH_OFFSET + 6 * 8


def make_obs(seq: int = 3, n_frames: int = 2, nq: int = 7) -> Observation:
    rng = np.random.default_rng(seq)
    return Observation(
        seq=seq,
        sim_time_s=0.06,
        wall_time_s=1.7e9,
        frames=[rng.integers(0, 256, (24, 32, 3), dtype=np.uint8) for _ in range(n_frames)],
        x_tool=rng.normal(size=8),
        q=rng.normal(size=nq),
        dq=rng.normal(size=nq),
        tau=rng.normal(size=nq),
        true_wrench=rng.normal(size=6),
        task="palpate-é",
    )


def assert_obs_equal(a: Observation, b: Observation) -> None:
    assert (a.seq, a.sim_time_s, a.wall_time_s, a.task) == (
        b.seq,
        b.sim_time_s,
        b.wall_time_s,
        b.task,
    )
    for name in ("x_tool", "q", "dq", "tau", "true_wrench"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert len(a.frames) == len(b.frames)
    for fa, fb in zip(a.frames, b.frames, strict=True):
        np.testing.assert_array_equal(fa, fb)


def with_float(payload: bytes, offset: int, value: float) -> bytes:
    out = bytearray(payload)
    struct.pack_into("<d", out, offset, value)
    return bytes(out)


# --------------------------------------------------------------------------- round trips


def test_observation_round_trip_is_exact() -> None:
    """Raw frames, vectors, times, seq and the task label come back bit for bit."""
    obs = make_obs()
    assert_obs_equal(decode_observation(encode_observation(obs)), obs)


def test_observation_without_frames_or_joints_round_trips() -> None:
    """Zero cameras and zero joints are valid messages."""
    obs = make_obs(n_frames=0, nq=0)
    assert_obs_equal(decode_observation(encode_observation(obs)), obs)


def test_raw_frames_decode_as_read_only_views() -> None:
    """Decoded raw frames are not copied: an estimator cannot modify them in place."""
    frame = decode_observation(encode_observation(make_obs())).frames[0]
    assert not frame.flags.writeable
    with pytest.raises(ValueError):
        frame[0, 0, 0] = 1


def test_jpeg_frames_round_trip_within_compression_error() -> None:
    """JPEG frames keep their shape and RGB channel order (no BGR swap) within JPEG error."""
    obs = make_obs(n_frames=1)
    smooth = np.zeros((48, 64, 3), dtype=np.uint8)
    smooth[..., 0] = 200  # pure red: a channel swap would put it in the blue channel
    smooth[..., 2] = np.linspace(0, 100, 64, dtype=np.uint8)
    obs.frames = [smooth]
    payload = encode_observation(obs, jpeg_quality=95)
    frame = decode_observation(payload).frames[0]
    assert frame.shape == smooth.shape and frame.dtype == np.uint8
    assert np.abs(frame.astype(int) - smooth.astype(int)).mean() < 3.0


@pytest.mark.parametrize("kind", ["larger", "png"])
def test_a_jpeg_frame_is_sized_from_its_header_before_it_is_decoded(
    monkeypatch: pytest.MonkeyPatch, kind: str
) -> None:
    """A JPEG whose own header gives another size than the frame header (a small message
    can decode to gigabytes), or data that is no JPEG at all (a PNG), is refused without
    being decoded."""
    import cv2

    from estimator.transport import protocol

    obs = make_obs(n_frames=1)
    obs.frames = [np.zeros((48, 64, 3), dtype=np.uint8)]
    ext, shape = (".jpg", (480, 640, 3)) if kind == "larger" else (".png", (48, 64, 3))
    other = cv2.imencode(ext, np.zeros(shape, dtype=np.uint8))[1].tobytes()
    monkeypatch.setattr(protocol, "_jpeg_encode", lambda rgb, quality: other)
    payload = encode_observation(obs, jpeg_quality=90)

    def no_decoding(data: bytes, index: int) -> None:
        raise AssertionError("the frame was decoded")

    monkeypatch.setattr(protocol, "_jpeg_decode", no_decoding)
    message = "is 480x640, header says 48x64" if kind == "larger" else "is not a JPEG"
    with pytest.raises(ProtocolError, match=message):
        decode_observation(payload)
    assert protocol.jpeg_size(cv2.imencode(".jpg", np.zeros((17, 5000, 3), np.uint8))[1]) == (
        17,
        5000,
    )


def test_wrench_control_status_round_trip() -> None:
    """Wrench, control and status messages decode to what was encoded."""
    est = WrenchEstimate(7, np.arange(6.0) - 2.5, 10.0, 10.001)
    msg = decode_wrench(encode_wrench(est, compute_time_s=0.0004))
    assert msg.estimate.seq == 7 and msg.compute_time_s == 0.0004
    np.testing.assert_array_equal(msg.estimate.wrench, est.wrench)
    assert (msg.estimate.received_wall_s, msg.estimate.computed_wall_s) == (10.0, 10.001)

    ctl = decode_control(encode_control(ControlCommand.RESET, 42, 5.0))
    assert (ctl.command, ctl.token, ctl.wall_time_s) == (ControlCommand.RESET, 42, 5.0)

    st = decode_status(encode_status(StatusKind.REJECTED, 9, 3, 6.0, "bad magic"))
    assert (st.kind, st.token, st.rejected_total, st.text) == (
        StatusKind.REJECTED,
        9,
        3,
        "bad magic",
    )


def test_peek_seq_reads_seq_of_damaged_messages() -> None:
    """The seq of a truncated observation or NaN wrench can still be read for the notice."""
    assert peek_seq(encode_observation(make_obs(seq=11))[:60]) == 11
    assert peek_seq(encode_wrench(WrenchEstimate(5, np.full(6, np.nan)))) == 5
    assert peek_seq(b"garbage") == UNKNOWN_SEQ


# --------------------------------------------------------------------------- refusals


def test_every_truncation_is_refused() -> None:
    """Cutting a valid observation anywhere gives ProtocolError, never another exception."""
    payload = encode_observation(make_obs(n_frames=1))
    for cut in [0, 3, HEADER_SIZE - 1, HEADER_SIZE, 30, X_TOOL_OFFSET + 5, len(payload) - 1]:
        with pytest.raises(ProtocolError):
            decode_observation(payload[:cut])


def test_truncation_with_consistent_header_is_refused() -> None:
    """A body shorter than its own size fields says so, even when the header length matches."""
    payload = bytearray(encode_observation(make_obs(n_frames=1))[:-10])
    struct.pack_into("<I", payload, 8, len(payload) - HEADER_SIZE)
    with pytest.raises(ProtocolError, match="truncated"):
        decode_observation(bytes(payload))


def test_trailing_bytes_are_refused() -> None:
    """Extra bytes after the message are an error, not ignored."""
    with pytest.raises(ProtocolError, match="trailing|padded"):
        decode_observation(encode_observation(make_obs()) + b"\0")


def test_wrong_magic_is_refused() -> None:
    """A payload of another protocol is refused by its magic."""
    payload = b"XXXX" + encode_observation(make_obs())[4:]
    with pytest.raises(ProtocolError, match="magic"):
        decode_observation(payload)


def test_wrong_version_is_refused_with_both_numbers() -> None:
    """Another version is refused with a message naming both versions."""
    payload = bytearray(encode_wrench(WrenchEstimate(1, np.zeros(6))))
    struct.pack_into("<H", payload, 4, 3)
    with pytest.raises(ProtocolError, match=f"protocol version 3, expected {PROTOCOL_VERSION}"):
        decode_wrench(bytes(payload))
    assert PROTOCOL_VERSION == 1 and MAGIC == b"HRCT"


def test_wrong_message_type_is_refused() -> None:
    """An observation is not accepted where a wrench is expected, nor an unknown type."""
    with pytest.raises(ProtocolError, match="expected a WRENCH"):
        decode_wrench(encode_observation(make_obs()))
    payload = bytearray(encode_control(ControlCommand.PING))
    payload[6] = 99
    with pytest.raises(ProtocolError, match="unknown message type"):
        peek_header(bytes(payload))


def test_wrong_frame_shapes_are_refused() -> None:
    """A frame header that does not match its data (size, channels) is refused."""
    payload = encode_observation(make_obs(n_frames=1, nq=0))
    frame_header = payload.index(struct.pack("<BBHH", 0, 3, 24, 32))
    bad_height = bytearray(payload)
    struct.pack_into("<H", bad_height, frame_header + 2, 25)
    with pytest.raises(ProtocolError, match="needs"):
        decode_observation(bytes(bad_height))
    bad_channels = bytearray(payload)
    bad_channels[frame_header + 1] = 4
    with pytest.raises(ProtocolError, match="channels"):
        decode_observation(bytes(bad_channels))


def test_encoder_refuses_wrong_shapes_and_dtypes() -> None:
    """The sender cannot write an observation the receiver would misread."""
    obs = make_obs()
    obs.x_tool = np.zeros(7)
    with pytest.raises(ProtocolError, match="x_tool"):
        encode_observation(obs)
    obs = make_obs()
    obs.tau = np.zeros(3)
    with pytest.raises(ProtocolError, match="tau"):
        encode_observation(obs)
    obs = make_obs()
    obs.frames = [np.zeros((4, 4, 3), dtype=np.float32)]
    with pytest.raises(ProtocolError, match="uint8"):
        encode_observation(obs)
    with pytest.raises(ProtocolError, match="wrench"):
        encode_wrench(WrenchEstimate(0, np.zeros(5)))


@pytest.mark.parametrize(
    ("offset", "name"),
    [(X_TOOL_OFFSET, "x_tool"), (TRUE_WRENCH_OFFSET + 16, "true_wrench"), (Q_OFFSET, "q")],
)
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_tool_data_is_refused(offset: int, name: str, value: float) -> None:
    """NaN or Inf anywhere in the tool, joint or wrench vectors is refused, naming the field."""
    payload = with_float(encode_observation(make_obs()), offset, value)
    with pytest.raises(ProtocolError, match=name):
        decode_observation(payload)


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_non_finite_wrench_is_refused(value: float) -> None:
    """A wrench estimate with NaN/Inf is refused by the receiver (the sender lets it through)."""
    wrench = np.zeros(6)
    wrench[4] = value
    payload = encode_wrench(WrenchEstimate(2, wrench))
    with pytest.raises(ProtocolError, match="wrench"):
        decode_wrench(payload)


def test_observation_with_the_reserved_seq_is_refused() -> None:
    """Seq 2**64 - 1 is UNKNOWN_SEQ, the token of a rejection without a readable seq: an
    observation carrying it is refused, one below it is accepted."""
    payload = bytearray(encode_observation(make_obs(seq=0)))
    struct.pack_into("<Q", payload, HEADER_SIZE, UNKNOWN_SEQ)
    with pytest.raises(ProtocolError, match="out of range"):
        decode_observation(bytes(payload))
    struct.pack_into("<Q", payload, HEADER_SIZE, UNKNOWN_SEQ - 1)
    assert decode_observation(bytes(payload)).seq == UNKNOWN_SEQ - 1


@pytest.mark.parametrize(
    ("payload", "decode", "what"),
    [
        (encode_control(ControlCommand.PING, 1, 2.0), decode_control, "control"),
        (encode_status(StatusKind.PONG, 1, 0, 2.0, "pong"), decode_status, "status"),
    ],
    ids=["control", "status"],
)
@pytest.mark.parametrize("byte", range(HEADER_SIZE + 1, HEADER_SIZE + 8))
def test_nonzero_padding_of_control_and_status_is_refused(
    payload: bytes, decode: Callable[[bytes], object], what: str, byte: int
) -> None:
    """Bytes 13..19 of a control command or a status notice are reserved: any nonzero one
    is refused, naming the message."""
    decode(payload)  # the untouched message is valid
    bad = bytearray(payload)
    bad[byte] = 0x01
    with pytest.raises(ProtocolError, match=f"{what} padding"):
        decode(bytes(bad))


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_control_and_status_times_are_refused(value: float) -> None:
    """A control command's or a status notice's wall_time_s that is NaN or Inf is refused."""
    with pytest.raises(ProtocolError, match="control wall_time_s is not finite"):
        decode_control(with_float(encode_control(ControlCommand.RESET, 1, 2.0), 28, value))
    with pytest.raises(ProtocolError, match="status wall_time_s is not finite"):
        decode_status(with_float(encode_status(StatusKind.PONG, 1, 0, 2.0), 36, value))


def test_keys_refuse_wildcards_and_slashes_in_run_id() -> None:
    """A run id cannot widen the key space (no '*', no '/')."""
    assert Keys("a/b", "r1").obs == "a/b/r1/obs"
    for bad in ("*", "a/b", "", "x$"):
        with pytest.raises(ValueError):
            Keys("p", bad)


# --------------------------------------------------------------------------- across processes


def test_child_service_answers_and_parent_decodes_its_bytes(tmp_path: Path) -> None:
    """A real `estimator serve --estimator zero` child decodes our bytes; we decode its answer."""
    keys = Keys("test_protocol", "child")
    creds = Credentials.generate()
    creds_file = write_credentials(tmp_path / "credentials", creds)
    proc = subprocess.Popen(
        [sys.executable, "-m", "estimator.cli", "serve", "--estimator", "zero"]
        + ["--prefix", keys.prefix, "--run-id", keys.run_id, "--credentials", str(creds_file)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert proc.stdout is not None
        output: list[str] = []
        # the child prints this once its token is declared (its notes may come first)
        while not (line := proc.stdout.readline()).startswith(READY_MARKER):
            assert line, "".join(output)  # the child exited without a ready line
            output.append(line)
        endpoint = json.loads(line[len(READY_MARKER) :])["listen"][0]
        conf = session_config(connect=[endpoint])
        apply_client(conf, Security(credentials=creds))
        with zenoh.open(conf) as session:
            replies: queue.SimpleQueue[bytes] = queue.SimpleQueue()
            session.declare_subscriber(keys.wrench, lambda s: replies.put(s.payload.to_bytes()))
            alive = threading.Event()
            session.liveliness().declare_subscriber(keys.alive, lambda s: alive.set(), history=True)
            # The child declares its token after its subscriber: seeing it, we can publish.
            assert alive.wait(10.0), "no liveliness token from the child within 10 s"
            session.put(keys.obs, encode_observation(make_obs(seq=5)))
            msg = decode_wrench(replies.get(timeout=10.0))
            assert msg.estimate.seq == 5
            np.testing.assert_array_equal(msg.estimate.wrench, np.zeros(6))
            assert msg.compute_time_s >= 0
            assert msg.estimate.computed_wall_s >= msg.estimate.received_wall_s
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    assert proc.returncode == 0


def test_session_queue_of_the_publishing_priority_holds_a_burst() -> None:
    """Zenoh drops, silently, an express message that finds its priority's queue full for 1 ms.

    With zenoh's default of 2 batches a burst of 20 observations lost up to 18 on a loaded
    machine (the realtime burst of test_service); the queue of the priority both ends
    publish at must hold such a burst.
    """
    assert PRIORITY == zenoh.Priority.INTERACTIVE_HIGH  # the queue session_config enlarges
    sizes = json.loads(session_config().get_json("transport/link/tx/queue/size"))
    assert sizes["interactive_high"] == TX_QUEUE_BATCHES >= 16
    assert (
        sizes["data"] == json.loads(zenoh.Config().get_json("transport/link/tx/queue/size"))["data"]
    )

"""The wire protocol between the teleop loop and the estimator service (both sides import it).

Every payload is a 12-byte header followed by a body; all numbers are little-endian and arrays
are raw float64 / uint8 bytes (never pickle). docs/protocol.md has the byte tables. Decoding
validates everything (magic, version, type, lengths, reserved bytes, shapes, finiteness) and raises
`ProtocolError` with a sentence a person can act on; encoding checks only what it needs to write
a well-formed message (shapes, dtypes), so a non-finite estimate still reaches the other side,
which refuses it and counts it.
"""

from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

import numpy as np

from estimator.exceptions import ProtocolError
from estimator.observation import TOOL_DIM, FloatArray, ImageArray, Observation, WrenchEstimate

#: First four bytes of every message.
MAGIC = b"HRCT"
#: Bumped on any incompatible change of a layout below; a peer speaking another version is refused.
PROTOCOL_VERSION = 1
#: Default first key segment; keys are `<prefix>/<run_id>/<channel>`.
DEFAULT_PREFIX = "haptic_rcnn_teleop"
#: `token` of a rejection notice when the rejected message's seq could not be read.
UNKNOWN_SEQ = 2**64 - 1

# The child-process handshake (docs/protocol.md, "Starting a service"): `estimator serve`
# prints one line starting with READY_MARKER once its token is declared (the rest is JSON),
# and exits with EXIT_OPEN_FAILED when its zenoh session could not be opened (e.g. the port
# was taken), the one failure a client retries on another port.
READY_MARKER = "estimator-service-ready"
EXIT_OPEN_FAILED = 3

#: Largest sum of raw frame bytes an observation may carry over zenoh (8 MiB: a 1920x1440
#: RGB frame). Measured on loopback with this project's session config (zenoh 1.10): a
#: 9 MiB observation arrived every time, one of about 16 MiB or more was lost without a word,
#: so a lockstep run with a 4096x4096 camera got no estimate at all. The loop refuses larger
#: cameras before it starts (`frame_bytes_problem`); in-process estimators have no such limit.
MAX_OBSERVATION_FRAME_BYTES = 8 * 2**20

WRENCH_DIM = 6
MAX_FRAMES = 16
MAX_FRAME_SIDE = 8192  # [px]
MAX_JOINTS = 64
MAX_TEXT_BYTES = 4096

# magic, version, message type, flags (reserved, 0), body length [bytes]
_HEADER = struct.Struct("<4sHBBI")
# seq, sim_time_s, wall_time_s, n_frames, nq, nv, task length [bytes]
_OBS_FIXED = struct.Struct("<QddHHHH")
# encoding, channels, height, width, reserved (0), data length [bytes]
_FRAME = struct.Struct("<BBHHHI")
# seq, wrench (6), received_wall_s, computed_wall_s, compute_time_s
_WRENCH = struct.Struct("<Q6dddd")
# command, padding (7 bytes, 0), token, wall_time_s
_CONTROL = struct.Struct("<B7sQd")
# kind, padding (7 bytes, 0), token, rejected_total, wall_time_s, text length [bytes]
_STATUS = struct.Struct("<B7sQQdH")
_PADDING = bytes(7)  # the reserved bytes 13..19 of a control or status message

HEADER_SIZE = _HEADER.size  # 12


def frame_bytes_problem(sizes: list[tuple[int, int]]) -> str | None:
    """Why an observation of RGB frames of (width, height) `sizes` [px] cannot go over zenoh,
    or None (`MAX_OBSERVATION_FRAME_BYTES`)."""
    total = sum(3 * w * h for w, h in sizes)
    if total <= MAX_OBSERVATION_FRAME_BYTES:
        return None
    shown = " + ".join(f"{w}x{h}" for w, h in sizes)
    return (
        f"{shown} px frames are {total / 2**20:.1f} MiB per observation, more than the "
        f"{MAX_OBSERVATION_FRAME_BYTES / 2**20:g} MiB the zenoh link carries (larger ones are "
        "lost, and no estimate comes): use a smaller camera (1920x1440 at most), or "
        "--in-process"
    )


class MessageType(IntEnum):
    """Third header field: what the body holds."""

    OBSERVATION = 1
    WRENCH = 2
    CONTROL = 3
    STATUS = 4


class FrameEncoding(IntEnum):
    """How one camera frame is stored in an observation."""

    RAW = 0  # H*W*3 uint8 RGB, row-major
    JPEG = 1  # a JPEG file (cv2.imencode of the BGR image), decoded back to RGB


class ControlCommand(IntEnum):
    """Commands the client sends on the control key."""

    RESET = 1  # estimator.reset(); answered by StatusKind.RESET_DONE with the same token
    SHUTDOWN = 2  # the service closes its session and exits
    PING = 3  # answered by StatusKind.PONG with the same token


class StatusKind(IntEnum):
    """Notices the service publishes on the status key."""

    REJECTED = 1  # a malformed message was refused; token = its seq or UNKNOWN_SEQ
    PONG = 2  # answer to PING
    RESET_DONE = 3  # answer to RESET, after estimator.reset() returned
    ESTIMATOR_ERROR = 4  # estimator.update raised; token = the observation's seq
    SHUTDOWN = 5  # the service is going away


class Header(NamedTuple):
    """The decoded fixed header of a message."""

    version: int
    message_type: MessageType
    body_len: int  # [bytes]


class WrenchMessage(NamedTuple):
    """A decoded wrench message: the estimate and how long the estimator took."""

    estimate: WrenchEstimate
    compute_time_s: float  # [s] time spent in estimator.update


class ControlMessage(NamedTuple):
    """A decoded control message."""

    command: ControlCommand
    token: int  # echoed in the answer (PONG, RESET_DONE)
    wall_time_s: float  # [s] when it was sent


class StatusMessage(NamedTuple):
    """A decoded status notice."""

    kind: StatusKind
    token: int  # seq or control token this notice refers to
    rejected_total: int  # messages the service has rejected so far
    wall_time_s: float  # [s] when it was sent
    text: str  # human-readable reason


_KEY_SEGMENT = re.compile(r"^[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*$")


@dataclass(frozen=True)
class Keys:
    """The zenoh key expressions of one run: `<prefix>/<run_id>/<channel>`."""

    prefix: str
    run_id: str

    def __post_init__(self) -> None:
        for what, value in (("prefix", self.prefix), ("run id", self.run_id)):
            if not _KEY_SEGMENT.match(value):
                raise ValueError(
                    f"invalid {what} {value!r}: use letters, digits, '_', '-', '.' "
                    "(and '/' between segments of a prefix)"
                )
        if "/" in self.run_id:
            raise ValueError(f"invalid run id {self.run_id!r}: it must be one key segment")

    @property
    def base(self) -> str:
        return f"{self.prefix}/{self.run_id}"

    @property
    def obs(self) -> str:
        """Observations, client -> service."""
        return f"{self.base}/obs"

    @property
    def wrench(self) -> str:
        """Wrench estimates, service -> client."""
        return f"{self.base}/wrench"

    @property
    def control(self) -> str:
        """Control commands (reset, shutdown, ping), client -> service."""
        return f"{self.base}/control"

    @property
    def status(self) -> str:
        """Notices (rejections, pong, reset done, errors), service -> client."""
        return f"{self.base}/status"

    @property
    def alive(self) -> str:
        """The service's liveliness token."""
        return f"{self.base}/alive"

    @property
    def info(self) -> str:
        """Queryable: what the service hosts, a JSON object (`estimator`, `describe`, `pid`)."""
        return f"{self.base}/info"

    @property
    def clients(self) -> str:
        """Liveliness tokens ``<clients>/<id>`` of the clients a service serves (one at a time)."""
        return f"{self.base}/client"


Buffer = bytes | bytearray | memoryview


# --------------------------------------------------------------------------- header


def _header(message_type: MessageType, body_len: int) -> bytes:
    return _HEADER.pack(MAGIC, PROTOCOL_VERSION, int(message_type), 0, body_len)


def peek_header(payload: Buffer) -> Header:
    """Decode and check the header: magic, version, known type, body length."""
    if len(payload) < HEADER_SIZE:
        raise ProtocolError(
            f"message of {len(payload)} bytes is shorter than the {HEADER_SIZE}-byte header"
        )
    magic, version, mtype, flags, body_len = _HEADER.unpack_from(payload, 0)
    if magic != MAGIC:
        raise ProtocolError(f"bad magic {bytes(magic)!r}, expected {MAGIC!r}: not our protocol")
    if version != PROTOCOL_VERSION:
        raise ProtocolError(
            f"protocol version {version}, expected {PROTOCOL_VERSION}: "
            "update the estimator service and the teleop side to the same release"
        )
    try:
        message_type = MessageType(mtype)
    except ValueError:
        raise ProtocolError(f"unknown message type {mtype}") from None
    if flags != 0:
        raise ProtocolError(f"unknown header flags {flags:#x}")
    if body_len != len(payload) - HEADER_SIZE:
        raise ProtocolError(
            f"header announces a {body_len}-byte body, the message carries "
            f"{len(payload) - HEADER_SIZE} bytes (truncated or padded)"
        )
    return Header(version, message_type, body_len)


def _expect(payload: Buffer, message_type: MessageType) -> Header:
    header = peek_header(payload)
    if header.message_type != message_type:
        raise ProtocolError(
            f"expected a {message_type.name} message, got {header.message_type.name}"
        )
    return header


def _finite(name: str, values: FloatArray) -> None:
    if not np.all(np.isfinite(values)):
        raise ProtocolError(f"{name} has non-finite values: {values.tolist()}")


def _finite_scalar(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise ProtocolError(f"{name} is not finite ({value})")


def _zero_padding(what: str, padding: bytes) -> None:
    if padding != _PADDING:
        raise ProtocolError(
            f"{what} padding is {padding.hex(' ')}, expected zeros: bytes 13..19 are reserved"
        )


def _vector(name: str, value: object, size: int | None = None) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 1 or (size is not None and arr.shape[0] != size):
        want = f"({size},)" if size is not None else "1-D"
        raise ProtocolError(f"{name} must be {want}, got shape {arr.shape}")
    return np.ascontiguousarray(arr, dtype="<f8")


# --------------------------------------------------------------------------- observation


def encode_observation(obs: Observation, *, jpeg_quality: int | None = None) -> bytes:
    """Encode an observation; frames are raw unless `jpeg_quality` (1..100) is given."""
    x_tool = _vector("x_tool", obs.x_tool, TOOL_DIM)
    true_wrench = _vector("true_wrench", obs.true_wrench, WRENCH_DIM)
    q = _vector("q", obs.q)
    dq = _vector("dq", obs.dq)
    tau = _vector("tau", obs.tau, dq.shape[0])
    if q.shape[0] > MAX_JOINTS or dq.shape[0] > MAX_JOINTS:
        raise ProtocolError(f"more than {MAX_JOINTS} joints")
    if len(obs.frames) > MAX_FRAMES:
        raise ProtocolError(f"{len(obs.frames)} frames, at most {MAX_FRAMES}")
    task = obs.task.encode("utf-8")
    if len(task) > MAX_TEXT_BYTES:
        raise ProtocolError(f"task label longer than {MAX_TEXT_BYTES} bytes")
    if not 0 <= obs.seq < UNKNOWN_SEQ:
        raise ProtocolError(f"seq {obs.seq} out of range")

    # b"".join takes buffers: each array is copied once, straight into the message.
    parts: list[bytes | memoryview] = [
        b"",  # header, filled in below
        _OBS_FIXED.pack(
            obs.seq,
            obs.sim_time_s,
            obs.wall_time_s,
            len(obs.frames),
            q.shape[0],
            dq.shape[0],
            len(task),
        ),
        np.concatenate([x_tool, true_wrench, q, dq, tau]).astype("<f8").data.cast("B"),
        task,
    ]
    for i, frame in enumerate(obs.frames):
        img = np.asarray(frame)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ProtocolError(f"frame {i} must be uint8 (H, W, 3), got {img.dtype} {img.shape}")
        h, w = img.shape[:2]
        if not (0 < h <= MAX_FRAME_SIDE and 0 < w <= MAX_FRAME_SIDE):
            raise ProtocolError(f"frame {i} of {h}x{w} px is empty or too large")
        data: bytes | memoryview
        if jpeg_quality is None:
            data = np.ascontiguousarray(img).data.cast("B")
            encoding = FrameEncoding.RAW
        else:
            data = _jpeg_encode(img, jpeg_quality)
            encoding = FrameEncoding.JPEG
        parts.append(_FRAME.pack(int(encoding), 3, h, w, 0, len(data)))
        parts.append(data)
    body_len = sum(len(p) for p in parts)
    parts[0] = _header(MessageType.OBSERVATION, body_len)
    return b"".join(parts)


def decode_observation(payload: Buffer) -> Observation:
    """Decode and validate an observation.

    Raw frames come back as read-only (H, W, 3) uint8 views into `payload` (copy one to
    modify it in place); JPEG frames and all vectors are fresh, writable arrays.
    """
    _expect(payload, MessageType.OBSERVATION)
    payload = memoryview(payload).cast("B")  # slices below are views, not copies
    end = len(payload)
    off = HEADER_SIZE
    if end - off < _OBS_FIXED.size:
        raise ProtocolError("observation body is shorter than its fixed part")
    seq, sim_time_s, wall_time_s, n_frames, nq, nv, task_len = _OBS_FIXED.unpack_from(payload, off)
    off += _OBS_FIXED.size
    if seq >= UNKNOWN_SEQ:  # reserved: a rejection of an unreadable message carries it
        raise ProtocolError(f"seq {seq} out of range (the largest is {UNKNOWN_SEQ - 1})")
    _finite_scalar("sim_time_s", sim_time_s)
    _finite_scalar("wall_time_s", wall_time_s)
    if n_frames > MAX_FRAMES or nq > MAX_JOINTS or nv > MAX_JOINTS or task_len > MAX_TEXT_BYTES:
        raise ProtocolError(
            f"observation announces {n_frames} frames, nq={nq}, nv={nv}, task of {task_len} "
            f"bytes: beyond the limits ({MAX_FRAMES}, {MAX_JOINTS}, {MAX_TEXT_BYTES})"
        )
    n_floats = TOOL_DIM + WRENCH_DIM + nq + 2 * nv
    if end - off < 8 * n_floats + task_len:
        raise ProtocolError("observation is truncated in its vectors")
    # One private copy; the vectors below are views into it.
    floats = np.frombuffer(payload, dtype="<f8", count=n_floats, offset=off).astype(np.float64)
    off += 8 * n_floats
    x_tool = floats[:TOOL_DIM]
    true_wrench = floats[TOOL_DIM : TOOL_DIM + WRENCH_DIM]
    q = floats[TOOL_DIM + WRENCH_DIM : TOOL_DIM + WRENCH_DIM + nq]
    dq = floats[TOOL_DIM + WRENCH_DIM + nq : TOOL_DIM + WRENCH_DIM + nq + nv]
    tau = floats[TOOL_DIM + WRENCH_DIM + nq + nv :]
    if not np.isfinite(floats).all():  # one check on the hot path; names only on failure
        for name, values in (
            ("x_tool", x_tool),
            ("true_wrench", true_wrench),
            ("q", q),
            ("dq", dq),
            ("tau", tau),
        ):
            _finite(name, values)
    try:
        task = bytes(payload[off : off + task_len]).decode("utf-8")
    except UnicodeDecodeError:
        raise ProtocolError("task label is not UTF-8") from None
    off += task_len

    frames: list[ImageArray] = []
    for i in range(n_frames):
        if end - off < _FRAME.size:
            raise ProtocolError(f"observation is truncated in the header of frame {i}")
        encoding, channels, h, w, reserved, data_len = _FRAME.unpack_from(payload, off)
        off += _FRAME.size
        if (
            channels != 3
            or reserved != 0
            or not (0 < h <= MAX_FRAME_SIDE and 0 < w <= MAX_FRAME_SIDE)
        ):
            raise ProtocolError(
                f"frame {i}: {h}x{w} px with {channels} channels is not an RGB image we accept"
            )
        if end - off < data_len:
            raise ProtocolError(f"frame {i} is truncated ({end - off} of {data_len} bytes)")
        data = payload[off : off + data_len]
        off += data_len
        if encoding == FrameEncoding.RAW:
            if data_len != h * w * 3:
                raise ProtocolError(
                    f"raw frame {i} of {h}x{w}x3 needs {h * w * 3} bytes, has {data_len}"
                )
            # A read-only view into the message: no copy of the largest part on the hot path.
            img = np.frombuffer(data, dtype=np.uint8).reshape(h, w, 3)
        elif encoding == FrameEncoding.JPEG:
            # the size from the JPEG's own header, before decoding: a small message may
            # decode to gigabytes
            size = jpeg_size(data)
            if size is None:
                raise ProtocolError(f"frame {i} is not a JPEG (no start-of-frame header)")
            if size != (h, w):
                raise ProtocolError(f"JPEG frame {i} is {size[0]}x{size[1]}, header says {h}x{w}")
            img = _jpeg_decode(bytes(data), i)
            if img.shape != (h, w, 3):
                raise ProtocolError(f"JPEG frame {i} decodes to {img.shape}, header says {h}x{w}x3")
        else:
            raise ProtocolError(f"frame {i} has unknown encoding {encoding}")
        frames.append(img)
    if off != end:
        raise ProtocolError(f"observation has {end - off} trailing bytes")
    return Observation(
        seq=seq,
        sim_time_s=sim_time_s,
        wall_time_s=wall_time_s,
        frames=frames,
        x_tool=x_tool,
        q=q,
        dq=dq,
        tau=tau,
        true_wrench=true_wrench,
        task=task,
    )


def peek_seq(payload: Buffer) -> int:
    """Best-effort seq of a possibly malformed observation or wrench; UNKNOWN_SEQ if unreadable."""
    if (
        len(payload) >= HEADER_SIZE + 8
        and bytes(payload[:4]) == MAGIC
        and payload[6] in (MessageType.OBSERVATION, MessageType.WRENCH)
    ):
        (seq,) = struct.unpack_from("<Q", payload, HEADER_SIZE)
        return int(seq)
    return UNKNOWN_SEQ


def _jpeg_encode(rgb: ImageArray, quality: int) -> bytes:
    import cv2  # imported here: raw frames need no OpenCV

    if not 1 <= quality <= 100:
        raise ProtocolError(f"jpeg_quality must be in 1..100, got {quality}")
    ok, buf = cv2.imencode(
        ".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise ProtocolError("cv2.imencode failed to write a JPEG")
    return bytes(buf.tobytes())


#: JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic), which hold the size.
_JPEG_SOF = frozenset(
    {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
)
#: Markers without a length field.
_JPEG_BARE = frozenset({0x01, *range(0xD0, 0xD9)})


def jpeg_size(data: Buffer) -> tuple[int, int] | None:
    """(height, width) from a JPEG's start-of-frame header, or None if `data` is not a JPEG
    whose markers lead to one (nothing is decoded)."""
    b = memoryview(data).cast("B")
    if len(b) < 4 or b[0] != 0xFF or b[1] != 0xD8:
        return None
    i = 2
    while i + 4 <= len(b):
        if b[i] != 0xFF:
            return None
        marker = b[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in _JPEG_BARE:
            i += 2
            continue
        length = (b[i + 2] << 8) | b[i + 3]
        if marker in _JPEG_SOF:
            if length < 7 or i + 9 > len(b):
                return None
            return (b[i + 5] << 8) | b[i + 6], (b[i + 7] << 8) | b[i + 8]
        if marker == 0xDA or length < 2:  # scan data before any frame header: not a JPEG
            return None
        i += 2 + length
    return None


def _jpeg_decode(data: bytes, index: int) -> ImageArray:
    import cv2

    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ProtocolError(f"frame {index} is not a decodable JPEG")
    return np.ascontiguousarray(bgr[:, :, ::-1])


# --------------------------------------------------------------------------- wrench


def encode_wrench(estimate: WrenchEstimate, compute_time_s: float = 0.0) -> bytes:
    """Encode an estimate; non-finite values are sent as they are (the receiver refuses them)."""
    wrench = _vector("wrench", estimate.wrench, WRENCH_DIM)
    if not 0 <= estimate.seq < UNKNOWN_SEQ:
        raise ProtocolError(f"seq {estimate.seq} out of range")
    body = _WRENCH.pack(
        estimate.seq,
        *wrench.tolist(),
        estimate.received_wall_s,
        estimate.computed_wall_s,
        compute_time_s,
    )
    return _header(MessageType.WRENCH, len(body)) + body


def decode_wrench(payload: Buffer) -> WrenchMessage:
    """Decode and validate a wrench message: finite wrench, finite times, compute time >= 0."""
    header = _expect(payload, MessageType.WRENCH)
    if header.body_len != _WRENCH.size:
        raise ProtocolError(f"wrench body of {header.body_len} bytes, expected {_WRENCH.size}")
    seq, *rest = _WRENCH.unpack_from(payload, HEADER_SIZE)
    received_wall_s, computed_wall_s, compute_time_s = rest[WRENCH_DIM:]
    if not all(map(math.isfinite, rest)):
        _finite("wrench", np.array(rest[:WRENCH_DIM]))
        _finite_scalar("received_wall_s", received_wall_s)
        _finite_scalar("computed_wall_s", computed_wall_s)
        _finite_scalar("compute_time_s", compute_time_s)
    wrench = np.array(rest[:WRENCH_DIM], dtype=np.float64)
    if compute_time_s < 0:
        raise ProtocolError(f"negative compute time {compute_time_s}")
    estimate = WrenchEstimate(seq, wrench, received_wall_s, computed_wall_s)
    return WrenchMessage(estimate, compute_time_s)


# --------------------------------------------------------------------------- control, status


def encode_control(command: ControlCommand, token: int = 0, wall_time_s: float = 0.0) -> bytes:
    """Encode a control command (`token` is echoed in its answer)."""
    body = _CONTROL.pack(int(command), _PADDING, token, wall_time_s)
    return _header(MessageType.CONTROL, len(body)) + body


def decode_control(payload: Buffer) -> ControlMessage:
    """Decode and validate a control command: known command, zero padding, finite time."""
    header = _expect(payload, MessageType.CONTROL)
    if header.body_len != _CONTROL.size:
        raise ProtocolError(f"control body of {header.body_len} bytes, expected {_CONTROL.size}")
    command, padding, token, wall_time_s = _CONTROL.unpack_from(payload, HEADER_SIZE)
    try:
        cmd = ControlCommand(command)
    except ValueError:
        raise ProtocolError(f"unknown control command {command}") from None
    _zero_padding("control", padding)
    _finite_scalar("control wall_time_s", wall_time_s)
    return ControlMessage(cmd, token, wall_time_s)


def encode_status(
    kind: StatusKind, token: int, rejected_total: int, wall_time_s: float, text: str = ""
) -> bytes:
    """Encode a status notice; `text` is cut to MAX_TEXT_BYTES."""
    raw = text.encode("utf-8")[:MAX_TEXT_BYTES]
    body = _STATUS.pack(int(kind), _PADDING, token, rejected_total, wall_time_s, len(raw)) + raw
    return _header(MessageType.STATUS, len(body)) + body


def decode_status(payload: Buffer) -> StatusMessage:
    """Decode and validate a status notice: known kind, zero padding, finite time, its text."""
    header = _expect(payload, MessageType.STATUS)
    if header.body_len < _STATUS.size:
        raise ProtocolError("status body is shorter than its fixed part")
    kind, padding, token, rejected_total, wall_time_s, text_len = _STATUS.unpack_from(
        payload, HEADER_SIZE
    )
    if header.body_len != _STATUS.size + text_len:
        raise ProtocolError(
            f"status text of {text_len} bytes does not fit a {header.body_len}-byte body"
        )
    try:
        status_kind = StatusKind(kind)
    except ValueError:
        raise ProtocolError(f"unknown status kind {kind}") from None
    _zero_padding("status", padding)
    _finite_scalar("status wall_time_s", wall_time_s)
    start = HEADER_SIZE + _STATUS.size
    text = bytes(payload[start : start + text_len]).decode("utf-8", errors="replace")
    return StatusMessage(status_kind, token, rejected_total, wall_time_s, text)

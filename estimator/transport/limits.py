"""How large an observation a service accepts, from what its estimator reads (`InputNeeds`),
and how many bytes of them it queues: the service's memory bound."""

from __future__ import annotations

from estimator.base import InputNeeds
from estimator.observation import TOOL_DIM
from estimator.transport.protocol import (
    HEADER_SIZE,
    MAX_JOINTS,
    MAX_OBSERVATION_FRAME_BYTES,
    MAX_TEXT_BYTES,
    WRENCH_DIM,
)

#: An observation's fixed fields after the header: seq, two times, four u16 counts [bytes].
OBS_FIXED_SIZE = 32
#: A frame's header [bytes].
FRAME_HEADER_SIZE = 12
#: The service queues at most this many largest observations' worth of bytes.
BACKLOG_OBSERVATIONS = 8
#: ... and never less than this [bytes] (small observations of tool-only estimators).
MIN_BACKLOG_BYTES = 2**20


def max_observation_bytes(needs: InputNeeds) -> int:
    """The largest observation an estimator of `needs` can use: its frames (raw, at most
    `max_frame_px` each, `MAX_OBSERVATION_FRAME_BYTES` in all), the tool and wrench vectors,
    its joints (all `MAX_JOINTS` if it does not say) and the longest task label."""
    joints = needs.joints if needs.joints is not None else MAX_JOINTS
    fixed = HEADER_SIZE + OBS_FIXED_SIZE + 8 * (TOOL_DIM + WRENCH_DIM + 3 * joints)
    n = needs.n_frames
    pixels = min(n * needs.max_frame_px * 3, MAX_OBSERVATION_FRAME_BYTES)
    return fixed + MAX_TEXT_BYTES + n * FRAME_HEADER_SIZE + pixels


def backlog_bytes(max_observation: int) -> int:
    """Bytes of queued observations beyond which the service refuses more as overload."""
    return max(BACKLOG_OBSERVATIONS * max_observation, MIN_BACKLOG_BYTES)

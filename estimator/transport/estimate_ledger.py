"""`EstimateLedger`: the client's account of its observations and the answers to them.

Which observations await an estimate, which the client gave up on, which estimates were
accepted and not yet handed out, which observations the service refused or failed on, and
the answers to PING and RESET. It decodes what arrived on the wrench and status keys, keeps
only estimates it can use (decodable, of our protocol version, finite, answering an
observation still awaited) and counts everything else in the client's `ClientStats`.
"""

from __future__ import annotations

from collections import OrderedDict

from estimator.exceptions import ProtocolError
from estimator.observation import WrenchEstimate
from estimator.transport.client_stats import ClientStats
from estimator.transport.protocol import (
    UNKNOWN_SEQ,
    StatusKind,
    decode_status,
    decode_wrench,
    peek_seq,
)

#: Most observations waiting for an answer / remembered as given up, before the oldest go.
MAX_PENDING = 4096


class EstimateLedger:
    """Outstanding observations and accepted answers, keyed by seq; one thread only."""

    def __init__(self, stats: ClientStats) -> None:
        self.stats = stats
        self.pending: OrderedDict[int, float] = OrderedDict()  # seq -> published perf time
        self.expired: OrderedDict[int, None] = OrderedDict()  # seqs wait_for gave up on
        self.ready: OrderedDict[int, WrenchEstimate] = OrderedDict()  # accepted, not handed out
        self.failed: OrderedDict[int, None] = OrderedDict()  # seqs refused or failed on
        self.answers: dict[tuple[StatusKind, int], float] = {}  # (PONG|RESET_DONE, token)

    def published(self, seq: int, t_perf: float) -> None:
        """Await an estimate of `seq`, published at `t_perf` [s, perf_counter]."""
        self.expired.pop(seq, None)
        self.failed.pop(seq, None)
        self.pending[seq] = t_perf
        self.pending.move_to_end(seq)
        while len(self.pending) > MAX_PENDING:
            self.expire(next(iter(self.pending)))

    def clear(self) -> None:
        """Forget every observation and every estimate not handed out (answers stay)."""
        self.pending.clear()
        self.expired.clear()
        self.ready.clear()
        self.failed.clear()

    def on_wrench(self, payload: bytes, t_perf: float) -> None:
        try:
            msg = decode_wrench(payload)
        except ProtocolError as e:
            seq = peek_seq(payload)
            self.refuse(f"wrench refused: {e}")
            if seq in self.pending:  # its answer was unusable: stop waiting for it
                self.pending.pop(seq)
                self.mark_failed(seq)
            return
        seq = msg.estimate.seq
        if seq in self.pending:
            self.skip_before(seq)
            self.stats.latencies_s.append(t_perf - self.pending.pop(seq))
            self.stats.compute_times_s.append(msg.compute_time_s)
            self.stats.received += 1
            self.ready[seq] = msg.estimate
        elif seq in self.expired:
            self.stats.late += 1
        else:
            self.refuse(f"wrench for seq {seq}, which is not awaiting an estimate")

    def on_status(self, payload: bytes, t_perf: float) -> None:
        try:
            msg = decode_status(payload)
        except ProtocolError as e:
            self.refuse(f"status refused: {e}")
            return
        if msg.kind in (StatusKind.PONG, StatusKind.RESET_DONE):
            self.answers[(msg.kind, msg.token)] = t_perf
        elif msg.kind in (StatusKind.REJECTED, StatusKind.ESTIMATOR_ERROR):
            if msg.kind == StatusKind.REJECTED:
                self.stats.service_rejections += 1
                self.stats.last_rejection = f"service: {msg.text}"
            else:
                self.stats.estimator_errors += 1
            if msg.token != UNKNOWN_SEQ and msg.token in self.pending:
                self.pending.pop(msg.token)
                self.mark_failed(msg.token)

    def skip_before(self, seq: int) -> None:
        """Give up on the observations published before `seq` that are still unanswered.

        The service answers in arrival order and both ends publish at one priority, so once
        `seq` is answered no earlier one will be: zenoh's `drop` congestion control lost the
        observation or its answer (docs/protocol.md). Counted in `skipped`; `wait_for` on one
        returns None at once.
        """
        while self.pending:
            first = next(iter(self.pending))
            if first == seq:
                return
            del self.pending[first]
            self.stats.skipped += 1
            self.mark_failed(first)

    def refuse(self, reason: str) -> None:
        self.stats.rejected += 1
        self.stats.last_rejection = reason

    def mark_failed(self, seq: int) -> None:
        self.failed[seq] = None
        while len(self.failed) > MAX_PENDING:  # poll() users never collect them
            self.failed.popitem(last=False)

    def expire(self, seq: int) -> None:
        self.pending.pop(seq, None)
        self.expired[seq] = None
        while len(self.expired) > MAX_PENDING:
            self.expired.popitem(last=False)

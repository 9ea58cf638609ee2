"""`ClientStats`: what an `EstimatorClient` saw, for report.json and the run summary."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class ClientStats:
    """What the client saw since it was created (across restarts)."""

    published: int = 0  # observations sent
    received: int = 0  # estimates accepted and handed out
    rejected: int = 0  # messages refused: malformed, other version, non-finite, unknown seq
    late: int = 0  # valid estimates that came after wait_for gave up on them (dropped)
    skipped: int = 0  # observations left unanswered when a later one was answered (lost)
    timeouts: int = 0  # wait_for calls that ran out of time with the service alive
    lost: int = 0  # wait_for calls answered None early: outage, service refusal or error
    outages: int = 0  # times the service went from alive to gone
    restarts: int = 0
    standby_takeovers: int = 0  # restarts that took over the warm standby service
    service_rejections: int = 0  # our messages the service reported as refused
    estimator_errors: int = 0  # observations whose update() raised in the service
    last_rejection: str = ""  # reason of the last refusal, either side
    latencies_s: list[float] = field(default_factory=list)  # published -> received [s]
    compute_times_s: list[float] = field(default_factory=list)  # estimator.update [s]

    def summary(self) -> dict[str, Any]:
        """Counters and p50/p99 of latency and compute time [ms], JSON-able."""
        out: dict[str, Any] = {
            k: v for k, v in vars(self).items() if k not in ("latencies_s", "compute_times_s")
        }
        for name, values in (("latency", self.latencies_s), ("compute", self.compute_times_s)):
            for p in (50, 99):
                out[f"{name}_p{p}_ms"] = (
                    float(np.percentile(values, p) * 1e3) if values else float("nan")
                )
        return out

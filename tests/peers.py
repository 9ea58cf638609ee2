"""Other sessions on a run's keys, for tests: an authorised peer that misbehaves."""

from __future__ import annotations

from typing import Any

import pytest
import zenoh

from estimator.transport.client import EstimatorClient
from estimator.transport.security import apply_client
from estimator.transport.session import session_config


def peer_session(client: EstimatorClient) -> zenoh.Session:
    """A session to `client`'s service presenting `client`'s own credentials (and
    certificate): what a buggy peer holding the run's credentials could do."""
    conf = session_config(connect=client.endpoints)
    apply_client(conf, client.security)
    return zenoh.open(conf)


def spawn_without_access_control(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make every `EstimatorClient.spawn` start its service without access rules, so a
    peer with the run's credentials can publish estimates: for tests of what the client
    refuses (the credentials stay required)."""
    original = EstimatorClient.spawn.__func__  # type: ignore[attr-defined]

    def spawn(cls: type[EstimatorClient], *args: Any, **kwargs: Any) -> EstimatorClient:
        kwargs.setdefault("access_control", False)
        return original(cls, *args, **kwargs)  # type: ignore[no-any-return]

    monkeypatch.setattr(EstimatorClient, "spawn", classmethod(spawn))

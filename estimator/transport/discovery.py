"""Reaching a running service from the client side: a zenoh session dialling its endpoints,
and the run id of the one service that announces itself there (`EstimatorClient.connect`)."""

from __future__ import annotations

import time
from collections.abc import Sequence

import zenoh

from estimator.exceptions import ServiceUnavailableError
from estimator.transport.security import Security, apply_client
from estimator.transport.session import error_text, session_config

#: discover_run_id: pause between the two liveliness queries that must agree [s].
DISCOVERY_SETTLE_S = 0.1


def open_session(endpoints: Sequence[str], security: Security | None = None) -> zenoh.Session:
    """A client session connecting to `endpoints`, presenting `security`'s credentials and
    certificate.

    Raises:
        ServiceUnavailableError: zenoh could not open it (the message says why: a service
            that requires credentials or a certificate this session lacks refuses it).
    """
    conf = session_config(connect=endpoints)
    if security is not None:
        apply_client(conf, security)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        lacking = [] if security is None else security.lacking(endpoints)
        hint = (
            f" (a service that requires {' and '.join(lacking)} refuses a session without them)"
            if lacking
            else ""
        )
        raise ServiceUnavailableError(
            f"cannot reach {', '.join(endpoints)}: {error_text(e)}{hint}"
        ) from None


def discover_run_id(
    endpoints: Sequence[str], prefix: str, timeout_s: float, security: Security | None = None
) -> str:
    """The run id of the single service announcing `<prefix>/*/alive` at `endpoints`.

    One service must be the only one in two queries `DISCOVERY_SETTLE_S` apart: tokens of
    services that started a moment ago may still be on their way through a router.

    Raises:
        ServiceUnavailableError: None or several within `timeout_s` [s].
    """
    deadline = time.monotonic() + timeout_s
    session = open_session(endpoints, security)
    previous: set[str] = set()
    try:
        while True:
            found = set()
            for reply in session.liveliness().get(f"{prefix}/*/alive", timeout=0.5):
                if reply.ok is not None:
                    found.add(str(reply.ok.key_expr).split("/")[-2])
            if len(found) == 1 and found == previous:
                return found.pop()
            previous = found
            if len(found) > 1:
                raise ServiceUnavailableError(
                    f"several estimator services under {prefix!r}: {sorted(found)}; "
                    "pick one with run_id"
                )
            if time.monotonic() > deadline:
                raise ServiceUnavailableError(
                    f"no estimator service announced itself under {prefix!r} at "
                    f"{', '.join(endpoints)} within {timeout_s:g} s"
                )
            time.sleep(DISCOVERY_SETTLE_S)
    finally:
        session.close()

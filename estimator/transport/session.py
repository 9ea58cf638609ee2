"""The zenoh session both ends open: peer mode, no scouting, loopback-only unless told otherwise."""

from __future__ import annotations

import json
import re
import socket
from collections.abc import Sequence

import zenoh

#: Where `estimator serve` listens when given neither --listen nor --connect (port 0 = a free one).
DEFAULT_LISTEN = "tcp/127.0.0.1:0"

#: Both ends publish at one priority: zenoh keeps order only within a priority, and a reset must
#: stay behind the observations sent before it.
PRIORITY = zenoh.Priority.INTERACTIVE_HIGH

#: Transmission queue of PRIORITY, in batches (zenoh's default: 2). Express messages take a
#: batch each and zenoh's congestion control drops a message that finds the queue full for
#: 1 ms, silently: with 2, a realtime burst of 20 observations (or their 20 answers) lost
#: up to 18 whenever the machine was loaded. 16 batches cost at most 1 MiB per link.
TX_QUEUE_BATCHES = 16

_TCP_ENDPOINT = re.compile(
    r"^(?P<proto>tcp|udp|tls|quic)/(?P<host>\[[^\]]+\]|[^:/\[\]]+):(?P<port>\d+)(?P<rest>[?#].*)?$"
)
#: zenoh's Unix-socket transport: a stream socket at an absolute path (loopback by nature).
_UNIX_ENDPOINT = re.compile(r"^(?P<proto>unixsock-stream)/(?P<path>/[^?#]+)(?P<rest>[?#].*)?$")
_LOOPBACK_HOSTS = {"127.0.0.1", "localhost", "[::1]"}
#: Highest TCP/UDP port number.
MAX_PORT = 65535


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def check_endpoint(endpoint: str) -> re.Match[str]:
    """The parts of a zenoh endpoint: `proto`, `host`, `port`, `rest`, or for a Unix socket
    `proto` ("unixsock-stream"), `path`, `rest`.

    Raises:
        ValueError: `endpoint` is not of the form PROTO/HOST:PORT or unixsock-stream/PATH
            (an absolute path), or PORT is beyond `MAX_PORT` (0 is allowed: a free port,
            see `resolve_port`).
    """
    unix = _UNIX_ENDPOINT.match(endpoint)
    if unix is not None:
        return unix
    m = _TCP_ENDPOINT.match(endpoint)
    if m is None:
        raise ValueError(
            f"endpoint {endpoint!r} is not of the form PROTO/HOST:PORT, e.g. tcp/127.0.0.1:7447, "
            "or unixsock-stream/ABSOLUTE_PATH"
        )
    if int(m["port"]) > MAX_PORT:
        raise ValueError(f"endpoint {endpoint!r}: port {int(m['port'])} is not in 0..{MAX_PORT}")
    return m


def resolve_port(endpoint: str) -> str:
    """`tcp/HOST:0` -> `tcp/HOST:<free port>`, so the endpoint can be told to a peer."""
    m = check_endpoint(endpoint)
    if m["proto"] == "unixsock-stream" or m["port"] != "0":
        return endpoint
    if m["host"] not in _LOOPBACK_HOSTS:
        raise ValueError(f"port 0 is resolved on loopback only, not on {m['host']!r}")
    return f"{m['proto']}/127.0.0.1:{free_loopback_port()}{m['rest'] or ''}"


def is_loopback(endpoint: str) -> bool:
    """True for an endpoint on 127.0.0.1 / ::1 / localhost, or a Unix socket."""
    if _UNIX_ENDPOINT.match(endpoint):
        return True
    m = _TCP_ENDPOINT.match(endpoint)
    return m is not None and m["host"] in _LOOPBACK_HOSTS


def endpoint_problem(endpoint: str, tls: bool) -> str | None:
    """Why a service may not use `endpoint`, or None: beyond loopback only over `tls/`
    with a certificate set; a `tls/` endpoint needs one; `udp/` and `quic/` are not offered."""
    m = check_endpoint(endpoint)
    proto = m["proto"]
    if proto in ("udp", "quic"):
        return f"{endpoint}: {proto}/ is not offered; use tcp/ on loopback or tls/ beyond it"
    if proto == "tls" and not tls:
        return f"{endpoint}: a tls/ endpoint needs a certificate set (--tls DIR)"
    if tls and proto != "tls":
        return f"{endpoint}: --tls is given, so the endpoint must be tls/HOST:PORT"
    if not is_loopback(endpoint) and proto != "tls":
        return (
            f"{endpoint} is beyond loopback: the service listens or connects there only over "
            "mutual TLS (tls/HOST:PORT with --tls DIR; `estimator certs` makes a set)"
        )
    return None


def session_config(
    *, listen: Sequence[str] = (), connect: Sequence[str] = (), mode: str | None = None
) -> zenoh.Config:
    """A config that listens exactly on `listen` (nothing by default) and dials `connect`.

    A session that listens is a zenoh peer (the service others dial); one that only dials is a
    zenoh client, which works against such a peer and against a router alike (zenoh routers
    forward between their clients; between peers that cannot reach each other they do not).
    Multicast and gossip scouting are off, so a session finds only the endpoints it is given:
    two runs on one host never meet unless one connects to the other. A peer's dialing
    retries every 20-200 ms; a client fails at once if nothing answers.
    """
    for ep in (*listen, *connect):
        check_endpoint(ep)
    conf = zenoh.Config()
    if mode is None:
        mode = "peer" if listen else "client"
    conf.insert_json5("mode", json.dumps(mode))
    # An empty list matters: zenoh's peer default is to listen on tcp/[::]:0, every interface.
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5(
        "connect/retry", "{period_init_ms: 20, period_max_ms: 200, period_increase_factor: 1.5}"
    )
    conf.insert_json5("transport/link/tx/queue/size/interactive_high", json.dumps(TX_QUEUE_BATCHES))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    return conf


def error_text(e: BaseException) -> str:
    """A zenoh error without the Rust source location zenoh appends (`... at src/x.rs:41.`)."""
    return re.sub(r"\s+at \S+\.rs:\d+\.?\s*$", "", str(e)).strip()

"""Who may talk to an estimator service.

Two locks, both zenoh's own, and one rule:

- **Per-run credentials** (zenoh's user/password authentication). The service accepts a
  session only from a peer that presents the user and password of its credentials file; a
  spawned service gets fresh ones from its client (a file of mode 0600 in a private folder),
  so no other process, of this user or another, can open a session to it without reading
  that file. This closes loopback, where every local user can see the port.
- **Mutual TLS** (zenoh's `tls/` transport): both ends show a certificate signed by the run's
  CA (`estimator certs` makes a set). Required to listen beyond loopback.
- **Access control** (zenoh's ACL, on the service's session): the authorised client, named by
  its user or its certificate's common name, may publish only observations and control on the
  run's keys and declare its own client token; nobody may publish on the service's keys
  (wrench, status, alive) through the service, so a second session, even an authenticated
  one, cannot spoof an estimate, a notice or the liveliness token to the client.

A service that listens beyond loopback without TLS is refused (`listen_problem`).
"""

from __future__ import annotations

import json
import os
import re
import secrets
import stat
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from estimator.exceptions import EstimatorError
from estimator.transport.protocol import Keys

#: The user name of a client's per-run credentials.
CLIENT_USER = "teleop-client"
#: The common name of the client certificate `estimator certs` makes, and the one a service
#: authorises by default.
CLIENT_CN = "teleop-client"
#: The files `--tls DIR` reads: the CA both ends trust, then each side's certificate and key.
TLS_CA = "ca.pem"
TLS_FILES = {
    "service": ("service.pem", "service.key"),
    "client": ("client.pem", "client.key"),
}

_USER = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
_CN = re.compile(r"^[A-Za-z0-9_. -]{1,64}$")


class SecurityError(EstimatorError):
    """A credentials file or a certificate set is missing, malformed or readable by others."""


@dataclass(frozen=True)
class Credentials:
    """The user and password a client presents (`repr` hides the password)."""

    user: str
    password: str

    def __repr__(self) -> str:
        return f"Credentials(user={self.user!r}, password=<hidden>)"

    @classmethod
    def generate(cls, user: str = CLIENT_USER) -> Credentials:
        """Fresh credentials: `user` and 192 random bits."""
        return cls(user, secrets.token_urlsafe(24))


def write_credentials(path: Path, creds: Credentials) -> Path:
    """Create `path` (mode 0600, it must not exist) holding `user:password`; returns it.

    Raises:
        SecurityError: `path` exists already.
    """
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise SecurityError(f"{path}: exists already; credentials are never overwritten") from None
    with os.fdopen(fd, "w") as f:
        f.write(f"{creds.user}:{creds.password}\n")
    return path


def _private(path: Path, what: str) -> None:
    """Refuse `path` if its group or others may read or write it."""
    mode = path.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SecurityError(
            f"{path}: {what} is readable or writable by others (mode {stat.S_IMODE(mode):04o}); "
            f"`chmod 600 {path}`"
        )


def read_credentials(path: Path) -> Credentials:
    """The credentials in `path`: one line `user:password`, mode 0600 (or stricter).

    Raises:
        SecurityError: Missing, readable by others, or not one `user:password` line.
    """
    if not path.is_file():
        raise SecurityError(f"{path}: no such credentials file")
    _private(path, "a credentials file")
    lines = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
    if len(lines) != 1:
        raise SecurityError(f"{path}: expected one line user:password, found {len(lines)} lines")
    user, sep, password = lines[0].strip().partition(":")
    if not sep or not password:
        raise SecurityError(f"{path}: expected user:password, found no ':' or no password")
    if not _USER.match(user):
        raise SecurityError(f"{path}: user {user!r}: letters, digits, '_', '.', '-' (1-64)")
    return Credentials(user, password)


def private_dir(prefix: str = "hrct-") -> Path:
    """A new folder only this user can enter (mode 0700), for a run's credentials."""
    return Path(tempfile.mkdtemp(prefix=prefix))


@dataclass(frozen=True)
class TlsFiles:
    """One side's certificate set: the CA both trust, its certificate and private key."""

    ca: Path
    cert: Path
    key: Path

    @classmethod
    def from_dir(cls, folder: str | os.PathLike[str], side: str) -> TlsFiles:
        """The `side` ("service" or "client") files of a folder `estimator certs` wrote
        (`TLS_CA` and `TLS_FILES[side]`).

        Raises:
            SecurityError: A file is missing, or the key is readable by others.
        """
        d = Path(folder)
        cert, key = TLS_FILES[side]
        files = cls(d / TLS_CA, d / cert, d / key)
        for p in (files.ca, files.cert, files.key):
            if not p.is_file():
                raise SecurityError(
                    f"{d}: no {p.name} (a {side}'s TLS folder holds {TLS_CA}, {cert}, {key}; "
                    "`estimator certs --out DIR` makes them)"
                )
        _private(files.key, "a private key")
        return files


@dataclass(frozen=True)
class Security:
    """What a session presents (client) or requires (service).

    Attributes:
        credentials: Client: the user and password it presents. Service: the one user it
            accepts (its file is zenoh's dictionary).
        credentials_file: The service's credentials file (zenoh reads it as its dictionary).
        tls: This side's certificate set; endpoints must then be `tls/...`.
        client_cn: Service with TLS: the common name of the one client certificate it
            authorises to publish.
    """

    credentials: Credentials | None = None
    credentials_file: Path | None = None
    tls: TlsFiles | None = None
    client_cn: str = CLIENT_CN

    def __post_init__(self) -> None:
        if not _CN.match(self.client_cn):
            raise SecurityError(
                f"client common name {self.client_cn!r}: letters, digits, ' _.-' (1-64)"
            )

    @property
    def any(self) -> bool:
        """True if it asks for anything at all."""
        return self.credentials is not None or self.tls is not None

    def lacking(self, endpoints: Sequence[str]) -> list[str]:
        """What a client session to `endpoints` may lack: credentials, a certificate."""
        out = [] if self.credentials is not None else ["credentials (--estimator-credentials)"]
        if self.tls is None and any(ep.startswith("tls/") for ep in endpoints):
            out.append("a client certificate (--estimator-tls)")
        return out

    def describe(self) -> dict[str, Any]:
        """What a report may say about it (never the password)."""
        return {
            "credentials": self.credentials.user if self.credentials else None,
            "tls": self.tls is not None,
            "client_cn": self.client_cn if self.tls is not None else None,
        }


def apply_client(conf: zenoh.Config, sec: Security) -> None:
    """Make `conf` present `sec`'s credentials and client certificate."""
    if sec.credentials is not None:
        auth = {"user": sec.credentials.user, "password": sec.credentials.password}
        conf.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    if sec.tls is not None:
        tls = {
            "root_ca_certificate": str(sec.tls.ca),
            "connect_certificate": str(sec.tls.cert),
            "connect_private_key": str(sec.tls.key),
            "enable_mtls": True,
        }
        conf.insert_json5("transport/link/tls", json.dumps(tls))


def apply_service(conf: zenoh.Config, sec: Security, keys: Keys, *, acl: bool = True) -> None:
    """Make `conf` require `sec` of every peer and, with `acl`, allow the authorised client
    only the client's part of `keys` (`access_rules`)."""
    if sec.credentials_file is not None:
        conf.insert_json5(
            "transport/auth/usrpwd", json.dumps({"dictionary_file": str(sec.credentials_file)})
        )
    if sec.tls is not None:
        tls = {
            "root_ca_certificate": str(sec.tls.ca),
            "listen_certificate": str(sec.tls.cert),
            "listen_private_key": str(sec.tls.key),
            "connect_certificate": str(sec.tls.cert),
            "connect_private_key": str(sec.tls.key),
            "enable_mtls": True,
        }
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    if acl and sec.any:
        conf.insert_json5("access_control", json.dumps(access_rules(keys, sec)))


def access_rules(keys: Keys, sec: Security) -> dict[str, Any]:
    """zenoh's `access_control` section for the service's session.

    Deny by default. The authorised client (its user, and with TLS its certificate's common
    name) may: publish on `obs` and `control`; subscribe to and query the run's keys; hold a
    liveliness token under `clients/`. Towards it, the service may publish, reply and declare
    on the run's keys. Nothing else crosses, so no session, authorised or not, can publish a
    wrench, a status or an `alive` token through the service.
    """
    subject: dict[str, Any] = {"id": "client"}
    if sec.credentials is not None:
        subject["usernames"] = [sec.credentials.user]
    if sec.tls is not None:
        subject["cert_common_names"] = [sec.client_cn]
    run = f"{keys.base}/**"
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {
                "id": "client-publishes",
                "messages": ["put"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": [keys.obs, keys.control],
            },
            {
                "id": "client-listens",
                "messages": [
                    "declare_subscriber",
                    "query",
                    "declare_liveliness_subscriber",
                    "liveliness_query",
                ],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": [run],
            },
            {
                "id": "client-discovers",  # `discovery.discover_run_id`: which run is here
                "messages": ["liveliness_query"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": [f"{keys.prefix}/*/alive"],
            },
            {
                "id": "client-token",
                "messages": ["liveliness_token"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": [f"{keys.clients}/*"],
            },
            {
                "id": "service-answers",
                "messages": [
                    "put",
                    "reply",
                    "declare_subscriber",
                    "declare_queryable",
                    "liveliness_token",
                    "declare_liveliness_subscriber",
                    "query",
                    "liveliness_query",
                ],
                "flows": ["egress"],
                "permission": "allow",
                "key_exprs": [run],
            },
        ],
        "subjects": [subject],
        "policies": [
            {
                "rules": [
                    "client-publishes",
                    "client-listens",
                    "client-discovers",
                    "client-token",
                    "service-answers",
                ],
                "subjects": ["client"],
            }
        ],
    }

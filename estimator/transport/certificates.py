"""A certificate set for mutual TLS between the loop and an estimator service on another host.

`make_certificates(out, hosts)` writes, with the `openssl` command line tool: a CA (ca.pem,
ca.key), the service's certificate for `hosts` (service.pem, service.key; the names and IP
addresses a client dials), and one client certificate (client.pem, client.key; common name
`security.CLIENT_CN`). Keys are P-256, written with mode 0600. Copy ca.pem + service.* to the
service's host and ca.pem + client.* to the loop's; keep ca.key off both. For production,
sign with your own CA instead: any set of these six names works.
"""

from __future__ import annotations

import ipaddress
import os
import shutil
import subprocess
from collections.abc import Sequence
from pathlib import Path

from estimator.transport.security import CLIENT_CN, TLS_CA, TLS_FILES, SecurityError

#: Validity of the certificates made here [days].
DEFAULT_DAYS = 365
_CURVE = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]


def _openssl(args: Sequence[str], cwd: Path) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise SecurityError(
            "openssl not found: install it (Debian: apt-get install openssl; `make setup` does)"
        )
    proc = subprocess.run([exe, *args], cwd=cwd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise SecurityError(f"openssl {args[0]} failed: {proc.stderr.strip()[-500:]}")


def _san(hosts: Sequence[str]) -> str:
    names = []
    for h in hosts:
        try:
            ipaddress.ip_address(h)
            names.append(f"IP:{h}")
        except ValueError:
            names.append(f"DNS:{h}")
    return ",".join(names)


def make_certificates(
    out: Path, hosts: Sequence[str], *, client_cn: str = CLIENT_CN, days: int = DEFAULT_DAYS
) -> list[Path]:
    """Write a CA, a service certificate for `hosts` and a client certificate into `out`
    (made if missing, mode 0700); returns the files written.

    Raises:
        SecurityError: No hosts, a file of the set exists already (never overwritten), or
            openssl is missing or fails.
    """
    if not hosts:
        raise SecurityError("name at least one host (DNS name or IP address) of the service")
    names = [TLS_CA, "ca.key", *TLS_FILES["service"], *TLS_FILES["client"]]
    taken = [n for n in names if (out / n).exists()]
    if taken:
        raise SecurityError(
            f"{out}: {', '.join(taken)} exist already; certificates are "
            "never overwritten (choose another --out)"
        )
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    old = os.umask(0o077)  # keys (and everything else) readable by this user only
    try:
        _openssl(
            [
                "req",
                "-x509",
                *_CURVE,
                "-keyout",
                "ca.key",
                "-out",
                TLS_CA,
                "-days",
                str(days),
                "-subj",
                "/CN=haptic_rcnn_teleop CA",
            ],  # fmt: skip
            out,
        )
        for side, cn, usage in (
            ("service", "haptic_rcnn_teleop service", "serverAuth,clientAuth"),
            ("client", client_cn, "clientAuth,serverAuth"),
        ):
            cert, key = TLS_FILES[side]
            ext = out / f"{side}.ext"
            lines = [
                "basicConstraints=CA:FALSE",
                "keyUsage=digitalSignature",
                f"extendedKeyUsage={usage}",
            ]
            if side == "service":
                lines.append(f"subjectAltName={_san(hosts)}")
            ext.write_text("\n".join(lines) + "\n")
            csr = f"{side}.csr"
            _openssl(["req", *_CURVE, "-keyout", key, "-out", csr, "-subj", f"/CN={cn}"], out)
            _openssl(
                [
                    "x509",
                    "-req",
                    "-in",
                    csr,
                    "-CA",
                    TLS_CA,
                    "-CAkey",
                    "ca.key",
                    "-CAcreateserial",
                    "-out",
                    cert,
                    "-days",
                    str(days),
                    "-extfile",
                    ext.name,
                ],  # fmt: skip
                out,
            )
            (out / csr).unlink()
            ext.unlink()
        (out / "ca.srl").unlink(missing_ok=True)
    finally:
        os.umask(old)
    return [out / n for n in names]

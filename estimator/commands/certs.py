"""`estimator certs --out DIR --host HOST`: a certificate set for mutual TLS
(`estimator.transport.certificates`), so the estimator can run on another host."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from estimator.cli import EXIT_OK, EXIT_USAGE, positive_int, register_command


def _add_args(p: argparse.ArgumentParser) -> None:
    from estimator.transport.certificates import DEFAULT_DAYS
    from estimator.transport.security import CLIENT_CN

    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="folder to write")
    p.add_argument(
        "--host",
        action="append",
        required=True,
        metavar="HOST",
        help="a DNS name or IP address the client dials the service at (repeatable), "
        "e.g. --host gpu-host.lab --host 10.0.0.5; 127.0.0.1 for a loopback test",
    )
    p.add_argument(
        "--client-cn",
        default=CLIENT_CN,
        metavar="NAME",
        help="the client certificate's common name (default %(default)s; the service "
        "authorises it with --tls-client-cn)",
    )
    p.add_argument(
        "--days", type=positive_int, default=DEFAULT_DAYS, help="validity (default %(default)s)"
    )


def _run(args: argparse.Namespace) -> int:
    from estimator.transport.certificates import make_certificates
    from estimator.transport.security import SecurityError

    try:
        files = make_certificates(args.out, args.host, client_cn=args.client_cn, days=args.days)
    except SecurityError as e:
        print(f"estimator certs: {e}", file=sys.stderr)
        return EXIT_USAGE
    print(f"wrote {', '.join(f.name for f in files)} into {args.out}")
    print(
        f"service host: ca.pem service.pem service.key -> estimator serve --tls DIR "
        f"--listen tls/{args.host[0]}:PORT\n"
        "loop host:    ca.pem client.pem client.key -> teleop run --estimator-tls DIR "
        f"--estimator-endpoint tls/{args.host[0]}:PORT\n"
        "keep ca.key on neither"
    )
    return EXIT_OK


register_command("certs", _add_args, _run, "make a certificate set for mutual TLS")

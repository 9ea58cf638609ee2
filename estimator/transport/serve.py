"""`estimator serve`, the service's child process: parse its arguments, build the estimator,
open the zenoh session, print the ready line the client waits for, serve until stopped.

`estimator.cli` registers the verb and calls `add_args` and `run` here; `EstimatorClient.spawn`
starts it as `python -m estimator.cli serve ...` and reads the ready line (`READY_MARKER` and
a JSON object: prefix, run_id, estimator, listen, connect, pid). Exit codes: 0 stopped (SIGTERM,
SIGINT, a SHUTDOWN command or the parent gone); 2 bad options, estimator or endpoint
(`cli.EXIT_USAGE`); `protocol.EXIT_OPEN_FAILED` no zenoh session; 141 nobody read the ready line.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import secrets
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from estimator.cli import EXIT_OK, EXIT_USAGE, positive_int
from estimator.stop_signals import handled

if TYPE_CHECKING:
    from estimator.transport.security import Security


def _option(text: str) -> tuple[str, Any]:
    """argparse type of --option: KEY=VALUE, VALUE read as JSON where it is JSON."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value  # a bare string


def add_args(p: argparse.ArgumentParser) -> None:
    """Add `estimator serve`'s arguments to `p`."""
    from estimator.transport.protocol import DEFAULT_PREFIX
    from estimator.transport.security import CLIENT_CN
    from estimator.transport.session import DEFAULT_LISTEN

    p.add_argument("--estimator", required=True, metavar="NAME", help="registered estimator name")
    p.add_argument("--model", metavar="PATH", help="model file, passed as option model=PATH")
    p.add_argument(
        "--option",
        action="append",
        type=_option,
        default=[],
        metavar="KEY=VALUE",
        help="estimator option (VALUE parsed as JSON, else a string); repeatable",
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--listen",
        metavar="ENDPOINT",
        help=f"zenoh endpoint to listen on (default {DEFAULT_LISTEN}: loopback, a free port)",
    )
    where.add_argument(
        "--connect",
        metavar="ENDPOINT",
        help="zenoh endpoint to dial instead of listening, e.g. a router tcp/HOST:7447",
    )
    p.add_argument(
        "--prefix", default=DEFAULT_PREFIX, help="first key segment (default %(default)s)"
    )
    p.add_argument("--run-id", help="key namespace of the run (default: random, printed)")
    p.add_argument(
        "--threads",
        type=positive_int,
        default=1,
        metavar="N",
        help="CPU threads of torch/OpenCV inside the estimator (default 1: one frame "
        "at a time is latency-bound, and extra threads contend with the loop)",
    )
    p.add_argument(
        "--credentials",
        metavar="FILE",
        help="per-run credentials: a file of one line user:password, mode 0600, created with "
        "fresh ones if missing; only a client presenting them may open a session (default: "
        "fresh ones in a private temporary file, named in the ready line and on stderr, "
        "removed on exit; give the file to `teleop run --estimator-credentials`)",
    )
    p.add_argument(
        "--tls",
        metavar="DIR",
        help="mutual TLS with the certificate set in DIR (ca.pem, service.pem, service.key; "
        "`estimator certs` makes one): required to listen or connect beyond loopback, on a "
        "tls/HOST:PORT endpoint",
    )
    p.add_argument(
        "--tls-client-cn",
        default=CLIENT_CN,
        metavar="NAME",
        help="with --tls: the common name of the one client certificate allowed to publish "
        "observations and control (default %(default)s)",
    )
    # Tests of a client against a misbehaving peer: the peer must be able to publish estimates.
    p.add_argument("--no-access-control", action="store_true", help=argparse.SUPPRESS)
    # Used by EstimatorClient.spawn: exit when the spawning process is gone.
    p.add_argument("--parent-pid", type=int, help=argparse.SUPPRESS)


def limit_threads(n: int) -> None:
    """Cap the math libraries' thread pools (only those the estimator imported) at n >= 1."""
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(n)
    if "cv2" in sys.modules:
        sys.modules["cv2"].setNumThreads(n)


def option_problem(name: str, options: dict[str, Any]) -> str | None:
    """Why `options` cannot go to estimator `name`, or None: a key its factory does not read
    (`registry.option_names`), or a `device` torch cannot run on. Checked before the
    estimator is built, which may load a model.

    Raises:
        UnknownEstimatorError: No estimator is registered as `name`.
    """
    import difflib

    from estimator.registry import option_names

    known = option_names(name)
    if known is not None:
        for key in sorted(set(options) - known):
            what = "--model" if key == "model" else f"--option {key}"
            close = difflib.get_close_matches(key, sorted(known), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            takes = ", ".join(sorted(known)) or "none"
            return f"{what}: estimator {name!r} takes no option {key!r} (it takes: {takes}){hint}"
    if "model" in options and not isinstance(options["model"], str):
        return f"--option model={options['model']!r}: a model path must be a string"
    if "device" in options:
        from estimator.torch_device import device_problem

        why = device_problem(str(options["device"]))
        if why is not None:
            return f"--option device={options['device']}: {why}"
    return None


def security_of(args: argparse.Namespace, run_id: str) -> tuple[Security, Path | None]:
    """What `estimator serve` requires of its peers, and the credentials file it made (to be
    removed on exit) if it had to make one.

    Raises:
        SecurityError: An unusable credentials file or certificate set.
    """
    from estimator.transport.security import (
        Credentials,
        Security,
        SecurityError,
        TlsFiles,
        private_dir,
        read_credentials,
        write_credentials,
    )

    tls = TlsFiles.from_dir(args.tls, "service") if args.tls else None
    made: Path | None = None
    if args.connect:  # through a router: the router authenticates its peers, not we
        if args.credentials:
            raise SecurityError(
                "--credentials guards a service that listens; with --connect the router's "
                "own authentication and access control apply"
            )
        path, creds = None, None
    elif args.credentials:
        path = Path(args.credentials)
        if not path.exists():
            write_credentials(path, Credentials.generate())
        creds = read_credentials(path)
    elif tls is None:  # loopback without TLS: fresh credentials, told in the ready line
        path = made = private_dir() / f"{run_id}.credentials"
        creds = read_credentials(write_credentials(path, Credentials.generate()))
    else:
        path, creds = None, None
    return (
        Security(
            credentials=creds,
            credentials_file=path if creds is not None else None,
            tls=tls,
            client_cn=args.tls_client_cn,
        ),
        made,
    )


def run(args: argparse.Namespace) -> int:
    """Serve until stopped; returns the exit code (module docstring)."""
    made: list[Path] = []  # a credentials file it made: removed on exit, whatever the exit
    try:
        return _run(args, made)
    finally:
        for path in made:
            with contextlib.suppress(OSError):
                path.unlink()
                path.parent.rmdir()


def _run(args: argparse.Namespace, made: list[Path]) -> int:
    import zenoh

    from estimator.exceptions import EstimatorError
    from estimator.registry import create
    from estimator.transport.protocol import EXIT_OPEN_FAILED, READY_MARKER, Keys
    from estimator.transport.service import EstimatorService
    from estimator.transport.session import (
        DEFAULT_LISTEN,
        endpoint_problem,
        error_text,
        is_loopback,
        resolve_port,
    )

    options = dict(args.option)
    if args.model is not None:
        options["model"] = args.model
    try:
        keys = Keys(args.prefix, args.run_id or secrets.token_hex(4))
        where = args.connect or args.listen or DEFAULT_LISTEN
        why = endpoint_problem(where, tls=bool(args.tls))  # before a model loads
        if why is not None:
            raise ValueError(why)
        security, path = security_of(args, keys.run_id)
        if path is not None:
            made.append(path)
        problem = option_problem(args.estimator, options)
        if problem is not None:
            raise ValueError(problem)
        est = create(args.estimator, **options)
        # port 0 is resolved last: the less time between picking a free port and binding it,
        # the less chance another process takes it
        listen = [] if args.connect else [resolve_port(args.listen or DEFAULT_LISTEN)]
    except (EstimatorError, TypeError, ValueError) as e:  # unknown name, bad model or options
        print(f"estimator serve: {e}", file=sys.stderr)
        return EXIT_USAGE
    limit_threads(args.threads)
    connect = [args.connect] if args.connect else []
    for ep in listen:
        if not is_loopback(ep):
            print(f"estimator serve: note: listening on {ep}, beyond loopback", file=sys.stderr)
    if path is not None:
        print(
            f"estimator serve: credentials in {path} (give it to teleop run "
            "--estimator-credentials)",
            file=sys.stderr,
        )

    service = EstimatorService(
        est,
        keys,
        listen=listen,
        connect=connect,
        parent_pid=args.parent_pid,
        security=security,
        access_control=not args.no_access_control,
    )
    try:
        service.open()
    except zenoh.ZError as e:
        print(
            f"estimator serve: cannot open the zenoh session on {listen or connect}: "
            f"{error_text(e)}",
            file=sys.stderr,
        )
        return EXIT_OPEN_FAILED
    # From here the session is open: whatever ends this function closes it, or zenoh's
    # callback threads keep the interpreter from exiting (a parent killed while this started
    # left a service that never exited, writing the ready line into a broken pipe).
    # SIGTERM and SIGINT stop the service (exit 0), also while it closes.
    with handled(lambda *_: service.stop()):
        try:
            ready = {
                "prefix": keys.prefix,
                "run_id": keys.run_id,
                "estimator": args.estimator,
                "listen": listen,
                "connect": connect,
                "pid": os.getpid(),
                "credentials": str(security.credentials_file)
                if security.credentials_file is not None
                else None,
                "tls": security.tls is not None,
                "max_observation_bytes": service.max_observation_bytes,
            }
            try:
                print(f"{READY_MARKER} {json.dumps(ready)}", flush=True)
            except OSError:  # whoever started it is gone: nobody will ever connect
                return 141  # 128 + SIGPIPE, as a shell reports it
            service.serve()
            s = service.stats
            with contextlib.suppress(OSError):
                print(
                    f"estimator serve: stopped; received {s.received}, published {s.published}, "
                    f"rejected {s.rejected}, estimator errors {s.estimator_errors}, "
                    f"resets {s.resets}",
                    file=sys.stderr,
                )
            return EXIT_OK
        finally:
            service.close()

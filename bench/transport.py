"""Round trip of one observation through the estimator service vs a bare zenoh ping-pong,
over each transport a service offers: loopback TCP, a Unix socket, and mutual TLS.

Both run between two processes, with the same sizes on the wire: the ping is one encoded
observation (a 224x224x3 raw frame plus tool and joint data), the pong one encoded wrench.
The service path is what the teleop loop pays per frame in lockstep: encode, publish, the
service's size check, decode, `zero` estimator (told to read the frame, so it goes on the
wire) and encode, and the client's decode and checks; with the service's credentials (TCP,
Unix) or certificates (TLS) and its access rules on. The bare path is zenoh alone over the
same transport: a callback in the other process answers with a fixed payload.

    .venv/bin/python bench/transport.py [--n 2000] [--transports tcp,unix,tls]

Prints a table; the last line is one JSON object (`overhead_ratio_<transport>`: service p50
over bare p50; the goal is <= 1.5 on each).
"""

from __future__ import annotations

import argparse
import json
import queue
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

# `python bench/transport.py` puts bench/ first on sys.path, where a bench script named like a
# package (bench/estimator.py) would shadow it.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

from estimator.cli import positive_int  # noqa: E402
from estimator.observation import Observation, WrenchEstimate  # noqa: E402
from estimator.transport.certificates import make_certificates  # noqa: E402
from estimator.transport.client import ClientStats, EstimatorClient  # noqa: E402
from estimator.transport.protocol import (  # noqa: E402
    READY_MARKER,
    decode_observation,
    decode_wrench,
    encode_observation,
    encode_wrench,
)
from estimator.transport.security import TlsFiles  # noqa: E402
from estimator.transport.session import free_loopback_port, session_config  # noqa: E402

PING_KEY = "bench/transport/ping"
PONG_KEY = "bench/transport/pong"


def make_observation(seq: int, rng: np.random.Generator) -> Observation:
    return Observation(
        seq=seq,
        sim_time_s=seq * 0.02,
        wall_time_s=time.time(),
        frames=[rng.integers(0, 256, (224, 224, 3), dtype=np.uint8)],
        x_tool=rng.normal(size=8),
        q=rng.normal(size=7),
        dq=rng.normal(size=7),
        tau=rng.normal(size=7),
        true_wrench=rng.normal(size=6),
        task="push",
    )


TRANSPORTS = ("tcp", "unix", "tls")


def endpoint_of(transport: str, folder: Path) -> str:
    if transport == "unix":
        return f"unixsock-stream/{folder / 'bench.sock'}"
    return f"{transport}/127.0.0.1:{free_loopback_port()}"


def tls_conf(conf: zenoh.Config, files: TlsFiles, listen: bool) -> None:
    """The bare path's TLS: the same certificate set as the service's, mutual."""
    tls = {"root_ca_certificate": str(files.ca), "enable_mtls": True}
    tls.update(connect_certificate=str(files.cert), connect_private_key=str(files.key))
    if listen:
        tls.update(listen_certificate=str(files.cert), listen_private_key=str(files.key))
    conf.insert_json5("transport/link/tls", json.dumps(tls))


def echo_main(endpoint: str, pong_size: int, certs: str | None) -> None:
    """The bare peer: answer every ping with `pong_size` bytes, from the zenoh callback."""
    conf = session_config(listen=[endpoint])
    if certs:
        tls_conf(conf, TlsFiles.from_dir(certs, "service"), listen=True)
    session = zenoh.open(conf)
    pub = session.declare_publisher(PONG_KEY, express=True)
    pong = bytes(pong_size)

    def on_ping(sample: zenoh.Sample) -> None:
        sample.payload.to_bytes()  # the service reads its payload too
        pub.put(pong)

    session.declare_subscriber(PING_KEY, on_ping)
    print("ready", flush=True)
    sys.stdin.read()  # until the parent closes our stdin
    session.close()


def bare_rtts(n: int, ping: bytes, pong_size: int, transport: str, folder: Path) -> np.ndarray:
    endpoint = endpoint_of(transport, folder)
    cmd = [sys.executable, __file__, "--echo", endpoint, "--pong-size", str(pong_size)]
    if transport == "tls":
        cmd += ["--certs", str(folder / "certs")]
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        conf = session_config(connect=[endpoint])
        if transport == "tls":
            tls_conf(conf, TlsFiles.from_dir(folder / "certs", "client"), listen=False)
        session = zenoh.open(conf)
        inbox: queue.SimpleQueue[float] = queue.SimpleQueue()
        session.declare_subscriber(
            PONG_KEY, lambda s: inbox.put((s.payload.to_bytes(), time.perf_counter())[1])
        )
        pub = session.declare_publisher(PING_KEY, express=True)
        for _ in range(200):  # until the route is up and warm
            pub.put(ping)
            try:
                inbox.get(timeout=0.05)
                break
            except queue.Empty:
                continue
        out = np.empty(n)
        for i in range(n + 100):
            t0 = time.perf_counter()
            pub.put(ping)
            t1 = inbox.get(timeout=2.0)
            if i >= 100:
                out[i - 100] = t1 - t0
        session.close()
        return out
    finally:
        assert proc.stdin is not None
        proc.stdin.close()
        proc.wait(timeout=5)
        if transport == "unix":
            (folder / "bench.sock").unlink(missing_ok=True)


def start_service(transport: str, folder: Path) -> tuple[subprocess.Popen[str], EstimatorClient]:
    """`estimator serve` hosting `zero` (reading one frame) on `transport`, and a client."""
    endpoint = endpoint_of(transport, folder)
    cmd = [sys.executable, "-m", "estimator.cli", "serve", "--estimator", "zero"]
    cmd += ["--option", "frames=1", "--listen", endpoint]
    creds = folder / f"{transport}.credentials"
    if transport == "tls":
        cmd += ["--tls", str(folder / "certs")]
    else:
        cmd += ["--credentials", str(creds)]
    proc = subprocess.Popen(
        cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    assert proc.stdout is not None
    lines = []
    for line in proc.stdout:
        if line.startswith(READY_MARKER):
            break
        lines.append(line)
    else:
        raise RuntimeError(f"the service did not start: {''.join(lines)}")
    threading.Thread(target=proc.stdout.read, daemon=True).start()  # drain the rest
    client = EstimatorClient.connect(
        endpoint,
        timeout_s=10,
        credentials=creds if transport != "tls" else None,
        tls=folder / "certs" if transport == "tls" else None,
    )
    return proc, client


def service_rtts(
    n: int, observations: list[Observation], transport: str, folder: Path
) -> tuple[np.ndarray, ClientStats]:
    proc, client = start_service(transport, folder)
    try:
        out = np.empty(n)
        for i in range(n + 100):
            obs = observations[i % len(observations)]
            obs.seq = i
            t0 = time.perf_counter()
            client.publish(obs)
            est = client.wait_for(i, timeout_s=2.0)
            t1 = time.perf_counter()
            if est is None:
                raise RuntimeError(f"no estimate for {i}: {client.stats.summary()}")
            if i >= 100:
                out[i - 100] = t1 - t0
        return out, client.stats
    finally:
        client.close()
        proc.terminate()
        proc.wait(timeout=10)


def codec_times_us(obs: Observation, n: int = 2000) -> dict[str, float]:
    """Median time of each encode/decode step, for reading the overhead above."""
    payload = encode_observation(obs)
    wrench = encode_wrench(WrenchEstimate(obs.seq, np.zeros(6)))
    steps = {
        "encode obs": lambda: encode_observation(obs),
        "decode obs": lambda: decode_observation(payload),
        "encode wrench": lambda: encode_wrench(WrenchEstimate(obs.seq, np.zeros(6))),
        "decode wrench": lambda: decode_wrench(wrench),
    }
    out = {}
    for name, step in steps.items():
        times = np.empty(n)
        for i in range(n):
            t0 = time.perf_counter()
            step()
            times[i] = time.perf_counter() - t0
        out[name] = float(np.median(times) * 1e6)
    return out


def transports_arg(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [t for t in names if t not in TRANSPORTS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"choose from {', '.join(TRANSPORTS)}, got {text!r}")
    return names


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=positive_int, default=2000, help="round trips per path")
    parser.add_argument(
        "--transports",
        type=transports_arg,
        default=list(TRANSPORTS),
        help="comma-separated, of tcp, unix, tls (default all)",
    )
    parser.add_argument("--echo", metavar="ENDPOINT", help=argparse.SUPPRESS)
    parser.add_argument("--pong-size", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--certs", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.echo:
        echo_main(args.echo, args.pong_size, args.certs)
        return

    rng = np.random.default_rng(0)
    observations = [make_observation(i, rng) for i in range(8)]
    ping = encode_observation(observations[0])
    pong_size = len(encode_wrench(WrenchEstimate(0, np.zeros(6))))
    result: dict[str, object] = {"payload_bytes": len(ping), "n": args.n}
    print(f"payload: observation {len(ping)} B -> wrench {pong_size} B; {args.n} round trips each")
    print(f"{'path':<34}{'p50 ms':>9}{'p90 ms':>9}{'p99 ms':>9}{'max ms':>9}{'ratio':>8}")
    with tempfile.TemporaryDirectory(prefix="bench-transport-") as tmp:
        folder = Path(tmp)
        if "tls" in args.transports:
            make_certificates(folder / "certs", ["127.0.0.1"])
        for transport in args.transports:
            bare = bare_rtts(args.n, ping, pong_size, transport, folder) * 1e3
            service, stats = service_rtts(args.n, observations, transport, folder)
            service *= 1e3
            ratio = float(np.percentile(service, 50) / np.percentile(bare, 50))
            for name, v, r in (
                (f"{transport}: bare zenoh ping-pong", bare, ""),
                (f"{transport}: service round trip", service, f"{ratio:.2f}"),
            ):
                p50, p90, p99 = np.percentile(v, [50, 90, 99])
                print(f"{name:<34}{p50:>9.3f}{p90:>9.3f}{p99:>9.3f}{v.max():>9.3f}{r:>8}")
            result.update(
                {
                    f"service_rtt_p50_ms_{transport}": round(float(np.percentile(service, 50)), 4),
                    f"service_rtt_p99_ms_{transport}": round(float(np.percentile(service, 99)), 4),
                    f"bare_rtt_p50_ms_{transport}": round(float(np.percentile(bare, 50)), 4),
                    f"bare_rtt_p99_ms_{transport}": round(float(np.percentile(bare, 99)), 4),
                    f"overhead_ratio_{transport}": round(ratio, 3),
                }
            )
            if stats.rejected or stats.timeouts:
                print(f"  {transport}: client rejected {stats.rejected}, timeouts {stats.timeouts}")
    codec = codec_times_us(observations[0])
    print(
        "codec in one process, hot cache [us]: "
        + ", ".join(f"{k} {v:.1f}" for k, v in codec.items())
    )
    print(json.dumps(result))


if __name__ == "__main__":
    main()

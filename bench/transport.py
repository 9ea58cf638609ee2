"""Round trip of one observation through the estimator service vs a bare zenoh ping-pong.

Both run between two processes on loopback, with the same sizes on the wire: the ping is one
encoded observation (a 224x224x3 raw frame plus tool and joint data), the pong one encoded
wrench. The service path is what the teleop loop pays per frame in lockstep: encode,
publish, the service's decode + `zero` estimator + encode, and the client's decode and checks.
The bare path is zenoh alone: a callback in the other process answers with a fixed payload.

    .venv/bin/python bench/transport.py [--n 2000]

Prints a table; the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import queue
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

# `python bench/transport.py` puts bench/ first on sys.path, where a bench script named like a
# package (bench/estimator.py) would shadow it.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

from estimator.cli import positive_int  # noqa: E402
from estimator.observation import Observation, WrenchEstimate  # noqa: E402
from estimator.transport.client import EstimatorClient  # noqa: E402
from estimator.transport.protocol import (  # noqa: E402
    decode_observation,
    decode_wrench,
    encode_observation,
    encode_wrench,
)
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


def echo_main(endpoint: str, pong_size: int) -> None:
    """The bare peer: answer every ping with `pong_size` bytes, from the zenoh callback."""
    session = zenoh.open(session_config(listen=[endpoint]))
    pub = session.declare_publisher(PONG_KEY, express=True)
    pong = bytes(pong_size)

    def on_ping(sample: zenoh.Sample) -> None:
        sample.payload.to_bytes()  # the service reads its payload too
        pub.put(pong)

    session.declare_subscriber(PING_KEY, on_ping)
    print("ready", flush=True)
    sys.stdin.read()  # until the parent closes our stdin
    session.close()


def bare_rtts(n: int, ping: bytes, pong_size: int) -> np.ndarray:
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    proc = subprocess.Popen(
        [sys.executable, __file__, "--echo", endpoint, "--pong-size", str(pong_size)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        session = zenoh.open(session_config(connect=[endpoint]))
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


def service_rtts(n: int, observations: list[Observation]) -> tuple[np.ndarray, EstimatorClient]:
    client = EstimatorClient.spawn("zero")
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
    return out, client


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=positive_int, default=2000, help="round trips per path")
    parser.add_argument("--echo", metavar="ENDPOINT", help=argparse.SUPPRESS)
    parser.add_argument("--pong-size", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.echo:
        echo_main(args.echo, args.pong_size)
        return

    rng = np.random.default_rng(0)
    observations = [make_observation(i, rng) for i in range(8)]
    ping = encode_observation(observations[0])
    pong_size = len(encode_wrench(WrenchEstimate(0, np.zeros(6))))

    bare = bare_rtts(args.n, ping, pong_size) * 1e3
    service, client = service_rtts(args.n, observations)
    service *= 1e3
    stats = client.stats
    compute = np.array(stats.compute_times_s) * 1e3
    client.close()

    rows = [
        ("bare zenoh ping-pong", bare),
        ("service round trip (zero)", service),
    ]
    print(f"payload: observation {len(ping)} B -> wrench {pong_size} B; {args.n} round trips each")
    print(f"{'path':<28}{'p50 ms':>9}{'p90 ms':>9}{'p99 ms':>9}{'max ms':>9}")
    for name, v in rows:
        p50, p90, p99 = np.percentile(v, [50, 90, 99])
        print(f"{name:<28}{p50:>9.3f}{p90:>9.3f}{p99:>9.3f}{v.max():>9.3f}")
    print(
        f"estimator compute (zero): p50 {np.percentile(compute, 50):.4f} ms; client rejected "
        f"{stats.rejected}, timeouts {stats.timeouts}"
    )
    codec = codec_times_us(observations[0])
    print(
        "codec in one process, hot cache [us]: "
        + ", ".join(f"{k} {v:.1f}" for k, v in codec.items())
    )
    result = {
        "service_rtt_p50_ms": round(float(np.percentile(service, 50)), 4),
        "service_rtt_p99_ms": round(float(np.percentile(service, 99)), 4),
        "bare_rtt_p50_ms": round(float(np.percentile(bare, 50)), 4),
        "bare_rtt_p99_ms": round(float(np.percentile(bare, 99)), 4),
        "overhead_ratio": round(float(np.percentile(service, 50) / np.percentile(bare, 50)), 3),
        "payload_bytes": len(ping),
        "n": args.n,
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()

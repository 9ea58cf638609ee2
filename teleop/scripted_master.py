"""An example outside master: a scripted hand in its own process, over the zenoh keys of
`teleop.outside_master` (what a haptic device's driver would do).

Usage::

    teleop run scenarios/push.toml --clock realtime --master zenoh --out out/outside &
    python -m teleop.scripted_master --seconds 6 --depth 0.02 --out out/outside/master.json

It connects to the loop's endpoint, waits for the loop's first force message (which says
where the loop holds the handle), then moves the handle from there straight down by
`--depth` over `--press-s` seconds and holds, sending its state at `--rate` Hz, until the
loop's simulated time reaches `--seconds` (the script follows the simulated time the force
messages carry, so a loop slower than real time still gets all of it) or the loop stops
answering for `--end-after-s`. `--silence-at T --silence-s S` stops sending for S wall seconds
from simulated time T (to see the watchdog fade the force out). It writes what it sent and
the forces it received to `--out` (JSON). Exit codes: 0 done, 2 bad arguments, 3 no loop
answered within --wait-s.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from teleop.outside_master import FLAG_FADING, decode_force, encode_state


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return v


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m teleop.scripted_master",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    p.add_argument("--endpoint", default="tcp/127.0.0.1:7450", help="the loop's endpoint")
    p.add_argument("--prefix", default="teleop/master", help="key prefix (default %(default)s)")
    p.add_argument(
        "--seconds", type=_positive, default=4.0, help="until the loop's simulated time [s]"
    )
    p.add_argument("--rate", type=_positive, default=1000.0, help="states per second")
    p.add_argument("--depth", type=float, default=0.02, help="how far down to move [m]")
    p.add_argument("--press-s", type=_positive, default=1.5, help="time to go down [s]")
    p.add_argument("--start-s", type=float, default=0.5, help="simulated time before moving [s]")
    p.add_argument("--grasp", action="store_true", help="hold the grasp button closed")
    p.add_argument(
        "--silence-at", type=float, default=None, help="stop sending at simulated time T [s]"
    )
    p.add_argument("--silence-s", type=float, default=0.0, help="for this long (wall) [s]")
    p.add_argument(
        "--wait-s", type=_positive, default=60.0, help="wait for the loop's first answer [s]"
    )
    p.add_argument(
        "--end-after-s",
        type=_positive,
        default=2.0,
        help="the loop has ended when it has not answered for this long [s]",
    )
    p.add_argument("--out", type=Path, default=None, help="JSON of what was sent and received")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import zenoh

    from estimator.transport.session import session_config

    session = zenoh.open(session_config(connect=[args.endpoint], mode="peer"))
    received: list[dict[str, Any]] = []
    first = threading.Event()
    start_pos: list[np.ndarray] = []

    def on_force(sample: Any) -> None:
        try:
            flags, tick, sim_s, force, pos = decode_force(sample.payload.to_bytes())
        except ValueError:
            return
        if not start_pos:
            start_pos.append(pos)
            first.set()
        received.append(
            {
                "wall_s": time.perf_counter(),
                "tick": tick,
                "sim_s": sim_s,
                "force_N": force.tolist(),
                "fading": bool(flags & FLAG_FADING),
            }
        )

    sub = session.declare_subscriber(f"{args.prefix}/force", on_force)
    pub = session.declare_publisher(f"{args.prefix}/state", express=True)
    if not first.wait(args.wait_s):
        print(f"scripted_master: no loop answered at {args.endpoint} within {args.wait_s:g} s",
              file=sys.stderr)  # fmt: skip
        session.close()
        return 3
    x0 = start_pos[0]
    down = np.array([0.0, 0.0, -1.0])
    sent: list[dict[str, Any]] = []
    period = 1.0 / args.rate
    t0 = time.perf_counter()
    k = 0
    prev = x0.copy()
    silent_until = None
    while True:
        # the motion follows the loop's simulated time (the latest force message), so a loop
        # slower than real time still gets the whole script
        t = received[-1]["sim_s"] if received else 0.0
        quiet_s = time.perf_counter() - received[-1]["wall_s"] if received else 0.0
        if t >= args.seconds or quiet_s > args.end_after_s:
            break  # done, or the loop has ended
        u = min(max((t - args.start_s) / args.press_s, 0.0), 1.0)
        s = u * u * (3.0 - 2.0 * u)  # smooth step
        x = x0 + down * args.depth * s
        v = (x - prev) / period
        prev = x
        now = time.perf_counter()
        if silent_until is None and args.silence_at is not None and t >= args.silence_at:
            silent_until = now + args.silence_s  # the silence lasts wall seconds
        if silent_until is None or now >= silent_until:
            pub.put(encode_state(k, x, v, args.grasp, time.time()))
            sent.append({"wall_s": now, "t_s": t, "position_m": x.tolist()})
        k += 1
        time.sleep(max(0.0, t0 + k * period - time.perf_counter()))
    sub.undeclare()
    pub.undeclare()
    session.close()
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"t0_wall_s": t0, "sent": sent, "received": received}))
    print(f"scripted_master: sent {len(sent)} states, received {len(received)} forces")
    return 0


if __name__ == "__main__":
    sys.exit(main())

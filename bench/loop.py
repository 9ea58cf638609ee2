"""Benchmark of the whole haptic loop: tick time by section and real-time factor per scenario.

Usage: python bench/loop.py [--seconds S] [--scenarios push,pull,...]

Runs each scenario with the `oracle` estimator in-process (so the figures are the loop's own
cost, not the estimator's or the transport's) on the lockstep clock, and prints per scenario a
table of the tick's sections: p50 and p99 of the time per tick that entered the section, the
mean per tick over all ticks (what it costs the 1 ms budget) and its share of the tick. The
last line is one JSON object: {"realtime_factor": {scenario: x}, "tick_p50_ms": {...},
"tick_p99_ms": {...}, "sections": {scenario: {section: {"p50_ms", "p99_ms", "per_tick_ms"}}}}.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path = [p for p in sys.path if os.path.abspath(p or ".") != os.path.dirname(__file__)]

from estimator import registry  # noqa: E402
from estimator.cli import positive_float  # noqa: E402
from teleop.estimator_link import InProcessLink  # noqa: E402
from teleop.runner import TeleopLoop  # noqa: E402
from teleop.scenario import load_scenario  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ("push", "pull", "palpate", "free_space", "stiff_contact", "delay")
# section key in the clock's stats -> what it covers
SECTIONS = {
    "physics": "physics (MuJoCo step + state)",
    "control": "control (impedance torques)",
    "ruckig": "ruckig (scaling + smoothing)",
    "master": "master/feedback (operator, feedback path, device)",
    "render": "render (camera, 50 fps)",
    "estimator": "estimator (publish, wait, apply)",
}


def bench_one(name: str, seconds: float | None) -> dict:
    overrides = ['estimator.name="oracle"', 'clock.kind="lockstep"']
    if seconds:
        overrides.append(f"duration_s={seconds}")
    scn = load_scenario(ROOT / "scenarios" / f"{name}.toml", overrides)
    loop = TeleopLoop(scn, InProcessLink(registry.create("oracle")), seed=0, progress=False)
    try:
        log = loop.run()
    finally:
        loop.close()
    return log.clock_stats


def print_table(name: str, cs: dict) -> None:
    ticks = cs["ticks"]
    tick = cs["tick"]
    tick_mean = tick["mean_ms"]
    print(
        f"\n{name}: {cs['sim_time_s']:.2f} s simulated in {cs['wall_time_s']:.2f} s wall, "
        f"real-time factor {cs['realtime_factor']:.2f}"
    )
    print(
        f"  {'section':<52}{'ticks':>7}{'p50 ms':>9}{'p99 ms':>9}{'mean/tick ms':>14}{'share':>7}"
    )
    timed = 0.0
    for key, label in SECTIONS.items():
        s = cs["sections"].get(key)
        if not s:
            continue
        per_tick = s["mean_ms"] * s["count"] / ticks
        timed += per_tick
        print(
            f"  {label:<52}{s['count']:>7d}{s['p50_ms']:>9.3f}{s['p99_ms']:>9.3f}"
            f"{per_tick:>14.3f}{100 * per_tick / tick_mean:>6.0f}%"
        )
    other = tick_mean - timed
    print(
        f"  {'other (passivity observer, logging)':<52}{'':>25}{other:>14.3f}"
        f"{100 * other / tick_mean:>6.0f}%"
    )
    print(
        f"  {'whole tick':<52}{tick['count']:>7d}{tick['p50_ms']:>9.3f}{tick['p99_ms']:>9.3f}"
        f"{tick_mean:>14.3f}{100:>6.0f}%"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--seconds",
        type=positive_float,
        default=None,
        help="simulated seconds per scenario (default: each scenario's own length)",
    )
    ap.add_argument(
        "--scenarios",
        default=",".join(SCENARIOS),
        help="comma-separated scenario names from scenarios/",
    )
    args = ap.parse_args()
    try:
        import torch

        torch.set_num_threads(1)  # like the loop's process
    except ImportError:
        pass
    names = [n.strip() for n in args.scenarios.split(",") if n.strip()]
    missing = [n for n in names if not (ROOT / "scenarios" / f"{n}.toml").is_file()]
    if missing or not names:
        ap.error(f"--scenarios: no scenarios/{(missing or [''])[0]}.toml (names: {SCENARIOS})")
    results = {}
    for name in names:
        results[name] = bench_one(name, args.seconds)
        print_table(name, results[name])
    print(f"\n{'scenario':<15}{'real-time factor':>18}{'tick p50 ms':>13}{'tick p99 ms':>13}")
    for name, cs in results.items():
        print(
            f"{name:<15}{cs['realtime_factor']:>18.2f}{cs['tick']['p50_ms']:>13.3f}"
            f"{cs['tick']['p99_ms']:>13.3f}"
        )
    summary = {
        "realtime_factor": {n: cs["realtime_factor"] for n, cs in results.items()},
        "tick_p50_ms": {n: cs["tick"]["p50_ms"] for n, cs in results.items()},
        "tick_p99_ms": {n: cs["tick"]["p99_ms"] for n, cs in results.items()},
        "sections": {
            n: {
                k: {
                    "p50_ms": s["p50_ms"],
                    "p99_ms": s["p99_ms"],
                    "per_tick_ms": s["mean_ms"] * s["count"] / cs["ticks"],
                }
                for k, s in cs["sections"].items()
            }
            for n, cs in results.items()
        },
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()

"""Benchmark of `teleop record`: episodes per minute and MB per episode.

Usage: python bench/record.py [--episodes N] [--seconds S] [--workers K] [--camera-size WxH]
Records N episodes of S simulated seconds (push and pull in turn, the default recording
scenarios cut short with duration_s) into a temporary directory and prints a table. The last
line is one JSON object with episodes_per_min and mb_per_episode (for these short episodes),
the CPU seconds per episode (independent of other load), and the same per simulated second,
from which full-length figures follow.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path = [p for p in sys.path if os.path.abspath(p or ".") != os.path.dirname(__file__)]

from estimator.cli import positive_float, positive_int  # noqa: E402
from teleop.recording import RecordRequest, parse_size, record_dataset  # noqa: E402
from teleop.scenario import load_scenario  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = [ROOT / "scenarios" / "record_push.toml", ROOT / "scenarios" / "record_pull.toml"]


def _cpu_s() -> float:
    """CPU time of this process and its finished workers [s]: unlike wall time, it does not
    grow when other jobs share the cores."""
    me, kids = (
        resource.getrusage(resource.RUSAGE_SELF),
        resource.getrusage(resource.RUSAGE_CHILDREN),
    )
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--episodes", type=positive_int, default=4, help="episodes to record (default 4)"
    )
    ap.add_argument(
        "--seconds", type=positive_float, default=2.0, help="simulated s each (default 2)"
    )
    ap.add_argument("--workers", type=positive_int, default=1, help="parallel workers (default 1)")
    ap.add_argument("--camera-size", default=None, help="WxH (default: the scenarios', 320x240)")
    args = ap.parse_args()
    full_s = load_scenario(SCENARIOS[0]).run_duration_s()
    with tempfile.TemporaryDirectory(prefix="bench_record_") as tmp:
        req = RecordRequest(
            scenarios=SCENARIOS,
            out=Path(tmp),
            episodes=args.episodes,
            workers=args.workers,
            camera_size=parse_size(args.camera_size) if args.camera_size else None,
            overrides=[f"duration_s={args.seconds}"],
            progress=False,
        )
        t0, c0 = time.perf_counter(), _cpu_s()
        summary = record_dataset(req)
        wall, cpu = time.perf_counter() - t0, _cpu_s() - c0
    d = summary.to_dict()
    sim_s = d["samples"] / 50.0  # the scenarios' cameras run at 50 fps
    res = {
        "episodes": d["recorded"],
        "episode_sim_s": round(sim_s / d["recorded"], 3),
        "workers": args.workers,
        "camera": args.camera_size or "320x240",
        "wall_s": round(wall, 2),
        "cpu_s_per_episode": round(cpu / d["recorded"], 2),
        "episodes_per_min": round(60.0 * d["recorded"] / wall, 3),
        "mb_per_episode": round(d["mb_per_episode"], 3),
        "sim_s_per_wall_s": round(sim_s / wall, 3),
        "mb_per_sim_s": round(d["size_mb"] / sim_s, 3),
        f"full_{full_s:g}s_episodes_per_min": round(60.0 * sim_s / wall / full_s, 3),
        f"full_{full_s:g}s_mb_per_episode": round(d["size_mb"] / sim_s * full_s, 2),
    }
    print(f"{'measure':<34}{'value':>12}")
    print("-" * 46)
    for k, v in res.items():
        print(f"{k:<34}{v!s:>12}")
    print(json.dumps(res))


if __name__ == "__main__":
    main()

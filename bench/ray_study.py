"""Benchmark of `teleop study --executor ray`: one small study run locally and on a local Ray
cluster, wall seconds and speed-ups side by side, in the same run.

Usage: python bench/ray_study.py [--scenario push] [--estimators zero] [--seeds N]
                                 [--seconds S] [--cpus K]
Runs the study (each run of S simulated seconds, its estimator in its own zenoh service, as
by default) three ways into temporary folders: local (one run after the other in this
process), local --jobs K (`teleop run` processes), and --executor ray on a one-node cluster
of K CPUs on 127.0.0.1 that it starts and stops (`teleop.ray_cluster.LocalRayHead`; its start
is timed apart, the Ray wall time includes connecting and probing the node). It checks that
the three give the same study.json rows (but for wall-clock figures) and prints a table; the
last line is one JSON object with the figures (speed-ups: local wall time over each's).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path = [p for p in sys.path if os.path.abspath(p or ".") != os.path.dirname(__file__)]

from estimator.cli import positive_float, positive_int  # noqa: E402
from teleop.cli import main as teleop  # noqa: E402
from teleop.ray_cluster import LocalRayHead  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
#: study.json row entries measured on the wall clock or naming the output folder.
WALL = ("runs", "estimate_latency_p50_ms")


def _study(argv: list[str], out: Path) -> tuple[float, list[dict[str, Any]]]:
    """Wall seconds of `teleop study ARGV --out OUT` and its rows (but for WALL)."""
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):  # its table: the rows are compared here
        code = teleop(["study", *argv, "--quiet", "--out", str(out)])
    wall = time.perf_counter() - t0
    if code != 0:
        raise SystemExit(f"teleop study {' '.join(argv)} exited with {code}")
    rows = json.loads((out / "study.json").read_text())["rows"]
    return wall, [{k: v for k, v in r.items() if k not in WALL} for r in rows]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenario", default="push", help="scenario name or file (default push)")
    ap.add_argument("--estimators", default="zero", help="comma-separated (default zero)")
    ap.add_argument("--seeds", type=positive_int, default=4, help="seeds (default 4)")
    ap.add_argument(
        "--seconds", type=positive_float, default=2.0, help="simulated s per run (default 2)"
    )
    ap.add_argument(
        "--cpus", type=positive_int, default=2, help="local --jobs and Ray CPUs (default 2)"
    )
    args = ap.parse_args()
    scenario = args.scenario
    if not Path(scenario).is_file():
        scenario = str(ROOT / "scenarios" / f"{scenario}.toml")
    study = [scenario, "--estimators", args.estimators, "--seeds", str(args.seeds)]
    study += ["--set", f"duration_s={args.seconds}"]
    runs = args.seeds * len([e for e in args.estimators.split(",") if e.strip()])
    with tempfile.TemporaryDirectory(prefix="bench_ray_study_") as tmp:
        local_s, local_rows = _study(study, Path(tmp) / "local")
        jobs_s, jobs_rows = _study([*study, "--jobs", str(args.cpus)], Path(tmp) / "jobs")
        t0 = time.perf_counter()
        with LocalRayHead(num_cpus=args.cpus) as head:
            start_s = time.perf_counter() - t0
            os.environ.update(head.client_env)  # before ray is first imported (it connects)
            ray_argv = [*study, "--executor", "ray", "--ray-address", head.address]
            ray_s, ray_rows = _study(ray_argv, Path(tmp) / "ray")
    res = {
        "scenario": Path(scenario).stem,
        "runs": runs,
        "run_sim_s": args.seconds,
        "cpus": args.cpus,
        "host_cpus": len(os.sched_getaffinity(0)),
        "local_wall_s": round(local_s, 2),
        f"jobs{args.cpus}_wall_s": round(jobs_s, 2),
        "ray_wall_s": round(ray_s, 2),
        "ray_cluster_start_s": round(start_s, 2),
        f"speedup_jobs{args.cpus}": round(local_s / jobs_s, 3),
        "speedup_ray": round(local_s / ray_s, 3),
        "same_rows": local_rows == jobs_rows == ray_rows,
    }
    print(f"study: {res['scenario']} x {args.estimators}, {runs} runs of {args.seconds:g} s")
    print(f"{'executor':<34}{'wall [s]':>10}{'speed-up':>10}")
    print("-" * 54)
    print(f"{'local (one after the other)':<34}{local_s:>10.2f}{1.0:>10.2f}")
    print(f"{f'local --jobs {args.cpus}':<34}{jobs_s:>10.2f}{local_s / jobs_s:>10.2f}")
    print(f"{f'ray, 1 node of {args.cpus} CPUs':<34}{ray_s:>10.2f}{local_s / ray_s:>10.2f}")
    print(f"{'  (its cluster start, apart)':<34}{start_s:>10.2f}")
    print(f"same study.json rows (but wall-clock figures): {res['same_rows']}")
    print(json.dumps(res))


if __name__ == "__main__":
    main()

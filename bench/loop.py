"""Benchmark of the whole haptic loop: realtime and lockstep side by side, tick sections, a soak.

Usage: python bench/loop.py [--scenarios push,pull] [--estimator rcnn] [--seconds S]
       [--in-process] [--soak SECONDS]

Runs each scenario twice with the estimator in its own zenoh process, as `teleop run` does
(the shipped model of a learned estimator): on the `realtime` clock (paced to the wall clock:
deadline misses, slack, lag, resyncs) and on the `lockstep` clock (as fast as it goes: the
real-time factor, under the default latency model of one camera frame). The camera renders on
its own thread and the estimator computes in its own process, so on two cores the tick has
one core and the camera and the service share the other. Prints per scenario the two runs
side by side, then per run the tick's sections (p50, p99 and the mean per tick over all
ticks). `--in-process` runs the estimator in the loop's process instead (the loop's own cost,
with `oracle`).

`--soak S` runs S seconds of palpation in real time (`scenarios/palpate.toml`, repeated to
fill S) and reports the misses, the longest lag, the estimator outages and the memory (RSS)
of the loop's process and of the service: after a warm-up of a tenth of the run, and at its
end (the growth in %).

The last line is one JSON object: `realtime_miss_fraction`, `realtime_tick_p99_ms`,
`lockstep_rtf_rcnn` (of the first scenario; the RTF key names the estimator), `runs`
(per scenario and clock: the report's timing figures) and, with --soak, `soak`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

sys.path = [p for p in sys.path if os.path.abspath(p or ".") != os.path.dirname(__file__)]

from estimator.cli import positive_float  # noqa: E402
from teleop.report import build_report  # noqa: E402
from teleop.session import RunRequest, resolve, simulate  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ("push", "pull")
# section key in the clock's stats -> what it covers
SECTIONS = {
    "master": "master/feedback (operator, feedback path, device)",
    "ruckig": "ruckig (scaling, limits, smoothing)",
    "control": "control (impedance torques)",
    "physics": "physics (MuJoCo step + tissue + state)",
    "camera": "camera (snapshot for the camera thread)",
    "estimator": "estimator (collect, lockstep wait, apply)",
}


def rss_mb(pid: int) -> float:
    """Resident memory of process `pid` [MB] (nan if it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def run_one(
    name: str,
    clock: str,
    estimator: str,
    in_process: bool,
    overrides: list[str],
    sample_memory_s: float = 0.0,
) -> tuple[dict[str, Any], dict[str, Any], list[tuple[float, float, float]]]:
    """One run; (its report, its clock stats, memory samples (wall s, loop MB, service MB))."""
    req = RunRequest(
        ROOT / "scenarios" / f"{name}.toml",
        Path("unused"),
        estimator=estimator,
        clock=clock,
        overrides=overrides,
        in_process=in_process,
        progress=False,
    )
    scn = resolve(req, say=False)
    samples: list[tuple[float, float, float]] = []
    stop = threading.Event()
    service_pid: list[int] = []

    def sample() -> None:  # the service's pid is known once the link is open
        t0 = time.perf_counter()
        while not stop.wait(sample_memory_s):
            pid = service_pid[0] if service_pid else -1
            samples.append((time.perf_counter() - t0, rss_mb(os.getpid()), rss_mb(pid)))

    import teleop.session as session

    open_link = session.open_link

    def open_and_note(*a: Any, **kw: Any) -> Any:
        link, info = open_link(*a, **kw)
        if info.get("pid") and info.get("process") == "zenoh":
            service_pid.append(int(info["pid"]))
        return link, info

    sampler = threading.Thread(target=sample, daemon=True) if sample_memory_s > 0 else None
    session.open_link = open_and_note  # type: ignore[assignment]
    try:
        if sampler is not None:
            sampler.start()
        log, info = simulate(scn, in_process)
    finally:
        session.open_link = open_link  # type: ignore[assignment]
        stop.set()
        if sampler is not None:
            sampler.join()
    report = build_report(scn, log, estimator_info=info, clock=clock, seed=scn.seed)
    return report, log.clock_stats, samples


def fmt(v: Any, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def print_pair(name: str, runs: dict[str, dict[str, Any]]) -> None:
    rows = [
        ("real-time factor", "realtime_factor", ".2f"),
        ("deadline misses [%]", "miss_pct", ".2f"),
        ("real time held", "realtime_held", ""),
        ("tick p50 [ms]", "tick_p50_ms", ".3f"),
        ("tick p99 [ms]", "tick_p99_ms", ".3f"),
        ("slack p1 [ms]", "slack_p1_ms", ".3f"),
        ("slack p50 [ms]", "slack_p50_ms", ".3f"),
        ("max lag [ms]", "max_lag_ms", ".1f"),
        ("resyncs", "resyncs", "d"),
        ("estimate latency p50 [ms]", "estimate_latency_p50_ms", ".1f"),
        ("estimate latency p99 [ms]", "estimate_latency_p99_ms", ".1f"),
        ("estimator compute p50 [ms]", "estimator_compute_p50_ms", ".1f"),
        ("render p50 [ms] (camera thread)", "render_p50_ms", ".1f"),
        ("frames dropped", "dropped", "d"),
        ("force NRMSE", "nrmse", ".3f"),
    ]
    print(f"\n{name}: {'':<30}{'realtime':>14}{'lockstep':>14}")
    for label, key, spec in rows:
        cells = [fmt(runs[c].get(key), spec) for c in ("realtime", "lockstep")]
        print(f"  {label:<36}{cells[0]:>14}{cells[1]:>14}")


def print_sections(title: str, cs: dict[str, Any]) -> None:
    ticks, tick = cs["ticks"], cs["tick"]
    mean = tick["mean_ms"]
    print(f"\n{title}: tick sections over {ticks} ticks")
    print(f"  {'section':<52}{'ticks':>7}{'p50 ms':>9}{'p99 ms':>9}{'mean/tick':>11}{'share':>7}")
    timed = 0.0
    for key, label in SECTIONS.items():
        s = cs["sections"].get(key)
        if not s:
            continue
        per_tick = s["mean_ms"] * s["count"] / ticks
        timed += per_tick
        print(
            f"  {label:<52}{s['count']:>7d}{s['p50_ms']:>9.3f}{s['p99_ms']:>9.3f}"
            f"{per_tick:>11.3f}{100 * per_tick / mean:>6.0f}%"
        )
    other = mean - timed
    label = "other (passivity observer, logging)"
    print(f"  {label:<52}{'':>25}{other:>11.3f}{100 * other / mean:>6.0f}%")
    print(
        f"  {'whole tick':<52}{tick['count']:>7d}{tick['p50_ms']:>9.3f}{tick['p99_ms']:>9.3f}"
        f"{mean:>11.3f}{100:>6.0f}%"
    )


def figures(report: dict[str, Any]) -> dict[str, Any]:
    """The timing figures of a report, flat."""
    tm = report["timing"]
    miss = tm.get("deadline_miss_fraction")
    return {
        "realtime_factor": tm["realtime_factor"],
        "miss_fraction": miss,
        "miss_pct": None if miss is None else 100 * miss,
        "realtime_held": tm.get("realtime_held"),
        "tick_p50_ms": tm["tick_p50_ms"],
        "tick_p99_ms": tm["tick_p99_ms"],
        "slack_p1_ms": tm.get("slack_p1_ms"),
        "slack_p50_ms": tm.get("slack_p50_ms"),
        "max_lag_ms": tm.get("max_lag_ms"),
        "resyncs": tm.get("resyncs"),
        "estimate_latency_p50_ms": tm["estimate_latency_p50_ms"],
        "estimate_latency_p99_ms": tm["estimate_latency_p99_ms"],
        "estimator_compute_p50_ms": tm.get("estimator_compute_p50_ms"),
        "render_p50_ms": tm["camera"].get("render_p50_ms"),
        "dropped": tm["camera"].get("dropped"),
        "nrmse": report["transparency"].get("force_nrmse"),
        "outages": report["faults"]["estimator_outages"],
    }


def soak(seconds: float, estimator: str, in_process: bool) -> dict[str, Any]:
    print(f"\nsoak: {seconds:.0f} s of palpation in real time with {estimator} ...", flush=True)
    report, cs, samples = run_one(
        "palpate",
        "realtime",
        estimator,
        in_process,
        # palpate for all of it: the task's other primitives take 2.9 s, the run 0.5 s more
        [f"task.3.duration_s={max(1.0, seconds - 3.4)}"],
        sample_memory_s=1.0,
    )
    f = figures(report)
    # warm-up: a tenth of the run, and past the replay history's 1 GiB (90 s at most of a
    # 320x240 camera, then dropped: teleop.estimator_link.REPLAY_BUDGET_BYTES) in a long one
    warm_s = 0.1 * seconds if seconds < 200 else max(0.1 * seconds, 100.0)
    warm = [s for s in samples if s[0] >= warm_s] or samples
    first, last = warm[0], warm[-1]

    def growth(i: int) -> float | None:
        a, b = first[i], last[i]
        return None if not (a == a and b == b) or a <= 0 else 100.0 * (b - a) / a

    out = {
        "seconds": seconds,
        "miss_fraction": f["miss_fraction"],
        "max_lag_ms": f["max_lag_ms"],
        "resyncs": f["resyncs"],
        "outages": f["outages"],
        "dropped_frames": f["dropped"],
        "loop_rss_mb": [first[1], last[1]],
        "service_rss_mb": [first[2], last[2]],
        "loop_rss_growth_pct": growth(1),
        "service_rss_growth_pct": growth(2),
    }
    print(
        f"  misses {fmt(out['miss_fraction'] and 100 * out['miss_fraction'], '.2f')} % of "
        f"{cs['ticks']} ticks, max lag {fmt(out['max_lag_ms'], '.1f')} ms, resyncs "
        f"{out['resyncs']}, outages {out['outages']}, frames dropped {out['dropped_frames']}"
    )
    print(
        f"  memory after warm-up -> end: loop {first[1]:.0f} -> {last[1]:.0f} MB "
        f"({fmt(out['loop_rss_growth_pct'], '+.1f')} %), service {first[2]:.0f} -> "
        f"{last[2]:.0f} MB ({fmt(out['service_rss_growth_pct'], '+.1f')} %)"
    )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--scenarios", default=",".join(SCENARIOS), help="comma-separated names from scenarios/"
    )
    ap.add_argument("--estimator", default="rcnn", help="estimator (default %(default)s)")
    ap.add_argument(
        "--seconds",
        type=positive_float,
        default=None,
        help="simulated seconds per run (default: each scenario's own length)",
    )
    ap.add_argument(
        "--in-process", action="store_true", help="estimator in the loop's process (no zenoh)"
    )
    ap.add_argument("--soak", type=positive_float, metavar="S", help="also soak S seconds")
    args = ap.parse_args()
    names = [n.strip() for n in args.scenarios.split(",") if n.strip()]
    missing = [n for n in names if not (ROOT / "scenarios" / f"{n}.toml").is_file()]
    if missing or not names:
        ap.error(f"--scenarios: no scenarios/{(missing or [''])[0]}.toml")
    overrides = [f"duration_s={args.seconds}"] if args.seconds else []
    runs: dict[str, dict[str, Any]] = {}
    stats: dict[str, dict[str, Any]] = {}
    for name in names:
        runs[name] = {}
        for clock in ("realtime", "lockstep"):
            print(f"{name} [{args.estimator}] {clock} ...", file=sys.stderr, flush=True)
            report, cs, _ = run_one(name, clock, args.estimator, args.in_process, overrides)
            runs[name][clock] = figures(report)
            stats[f"{name} {clock}"] = cs
        print_pair(name, runs[name])
    for title, cs in stats.items():
        print_sections(title, cs)
    first = runs[names[0]]
    summary: dict[str, Any] = {
        "estimator": args.estimator,
        "realtime_miss_fraction": first["realtime"]["miss_fraction"],
        "realtime_tick_p99_ms": first["realtime"]["tick_p99_ms"],
        f"lockstep_rtf_{args.estimator.replace('-', '_')}": first["lockstep"]["realtime_factor"],
        "runs": runs,
    }
    if args.soak:
        summary["soak"] = soak(args.soak, args.estimator, args.in_process)
    print(json.dumps(summary))


if __name__ == "__main__":
    main()

"""`teleop`: run scripted teleoperation scenarios headlessly and report on them."""

from __future__ import annotations

import argparse
import json
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from estimator.checks import path_arg
from estimator.stop_signals import Stopped, exit_code, sigterm_raises_stopped

EXIT_USAGE = 2  # bad arguments, scenario or model file
EXIT_ESTIMATOR_LOST = 3  # the run finished, but the estimator was lost for good (report written)
EXIT_INTERRUPTED = 130  # Ctrl-C (128 + SIGINT)


class UsageError(Exception):
    """A user error: printed without a traceback, exit code 2."""


def _add_common_run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--estimator",
        metavar="NAME",
        help="estimator giving the feedback (default: the scenario's [estimator] name, "
        "oracle when it names none, as in scenarios/*.toml but record_*.toml, which name "
        "zero); `estimator list` shows them all",
    )
    p.add_argument(
        "--model",
        metavar="PATH",
        help="model file of a learned estimator (rcnn, tool-lstm, video-lstm, armax; "
        "without --model it runs its shipped file in models/ when that is there); refused "
        "for estimators that take none (oracle, zero, momentum)",
    )
    p.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        help="lockstep: deterministic, waits for each estimate; realtime: paced to "
        "the wall clock (default: the scenario's [clock] kind, lockstep when it names "
        "none, as in every scenarios/*.toml)",
    )
    p.add_argument(
        "--seed",
        type=int,
        help="seed, >= 0 (default: the scenario's seed, 0 when it names none, as in every "
        "scenarios/*.toml)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario field, e.g. --set tissue.youngs_modulus_Pa=8000 "
        "(repeatable; values are TOML, a bare word such as rcnn is taken as a string)",
    )
    p.add_argument(
        "--estimator-endpoint",
        metavar="ENDPOINT",
        help="use an estimator service that already runs instead of spawning one: on "
        "this host tcp/127.0.0.1:PORT (with --estimator-credentials), on another "
        "tls/HOST:PORT (with --estimator-tls)",
    )
    p.add_argument(
        "--estimator-credentials",
        metavar="FILE",
        help="with --estimator-endpoint: the service's credentials file (its ready line "
        "and stderr name it; estimator serve --credentials FILE picks it)",
    )
    p.add_argument(
        "--estimator-tls",
        metavar="DIR",
        help="with a tls/ --estimator-endpoint: the client's certificate set (ca.pem, "
        "client.pem, client.key; `estimator certs` makes one)",
    )
    p.add_argument(
        "--in-process",
        action="store_true",
        help="run the estimator inside this process (debugging only; the product "
        "runs it in its own zenoh process)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario TOML file (see scenarios/)")
    _add_common_run_args(p)
    p.add_argument(
        "--out",
        required=True,
        type=path_arg,
        metavar="DIR",
        help="output folder, made if missing; a run replaces the report.json, scenario.toml, "
        "plots and video.mp4 of an earlier run there and leaves other files alone",
    )
    p.add_argument(
        "--video",
        action="store_true",
        help="also write video.mp4: the estimator camera with the forces drawn over",
    )
    p.add_argument(
        "--master",
        choices=("scripted", "zenoh"),
        help="who holds the master handle: the scenario's scripted operator (default) or an "
        "outside program over zenoh (a haptic device's driver, a ROS 2 node; needs --clock "
        "realtime; keys in docs/protocol.md, an example driver: python -m "
        "teleop.scripted_master)",
    )
    p.add_argument(
        "--master-endpoint",
        metavar="ENDPOINT",
        help="where the loop listens for the outside master (default tcp/127.0.0.1:7450)",
    )


def _run_run(args: argparse.Namespace) -> int:
    from teleop.session import RunRequest, run_scenario

    req = RunRequest(
        scenario=args.scenario,
        out=Path(args.out),
        estimator=args.estimator,
        model=args.model,
        clock=args.clock,
        seed=args.seed,
        overrides=list(args.overrides),
        endpoint=args.estimator_endpoint,
        credentials=args.estimator_credentials,
        tls=args.estimator_tls,
        in_process=args.in_process,
        video=args.video,
        progress=not args.quiet,
        master=args.master,
        master_endpoint=args.master_endpoint,
    )
    report = run_scenario(req)
    print(summary_text(report))
    print(f"wrote {Path(args.out) / 'report.json'}")
    return EXIT_ESTIMATOR_LOST if report["faults"].get("gave_up_at_s") is not None else 0


def summary_text(report: dict[str, Any]) -> str:
    """A short human summary of transparency and stability."""
    tr, st, tm, sf = (report[k] for k in ("transparency", "stability", "timing", "safety"))

    pos = tr["position_rmse_m"]
    pos_mm = None if pos is None else pos * 1e3

    def f(v: Any, fmt: str) -> str:
        return "n/a" if v is None else format(v, fmt)

    lines = [
        f"scenario {report['scenario']}  estimator {report['estimator']['name']} "
        f"({report['estimator'].get('process', '?')})  clock {report['clock']}  "
        f"seed {report['seed']}  {report['duration_s']:.2f} s",
        f"  transparency: force RMSE {f(tr['force_rmse_N'], '.3f')} N, NRMSE "
        f"{f(tr['force_nrmse'], '.3f')}, PCC {f(tr['force_pcc'], '.3f')}, lag "
        f"{f(tr['lag_ms'], '.0f')} ms, position RMSE {f(pos_mm, '.2f')} mm",
        f"  stability:    passive {st['passive']} (min E {f(st['min_energy_J'], '.4f')} J), "
        f"oscillation {f(st['oscillation_index'], '.3f')}, PC "
        f"({st.get('passivity_mode', 'master')}) active "
        f"{100 * (st['pc_active_fraction'] or 0):.1f} %"
        + (
            f", slave side active {100 * (st.get('slave_pc_active_fraction') or 0):.1f} %, "
            f"drift up to {1e3 * (tr.get('position_drift_m') or 0):.2f} mm"
            if st.get("passivity_mode") == "bilateral"
            else ""
        ),
        f"  safety:       peak display {f(sf['max_display_force_N'], '.2f')} N, peak tissue force "
        f"{f(report['ground_truth']['peak_force_N'], '.2f')} N"
        + (
            f", slave target held at its limits {held:.3f} s"
            if (held := sf.get("slave_limited_s") or 0.0) > 0.0
            else ""
        )
        + (
            f", the grasped tissue slipped out of the jaws {slips} time(s)"
            if (slips := sf.get("grasp_slips") or 0) > 0
            else ""
        ),
        f"  timing:       tick p50 {f(tm['tick_p50_ms'], '.3f')} ms p99 "
        f"{f(tm['tick_p99_ms'], '.3f')} ms, real-time factor {f(tm['realtime_factor'], '.2f')}, "
        f"estimate latency p50 {f(tm['estimate_latency_p50_ms'], '.2f')} ms",
    ]
    fa = report.get("faults", {})
    if fa.get("estimator_outages") or fa.get("rejected_messages") or fa.get("lost_in_transit"):
        lines.append(
            f"  faults:       outages {fa['estimator_outages']}, restarts "
            f"{fa['estimator_restarts']} ({fa.get('cold_restarts', 0)} cold, "
            + (f"{n} by the standby, " if (n := fa.get("standby_takeovers", 0)) else "")
            + f"{fa.get('replayed_observations', 0)} observations replayed), rejected messages "
            f"{fa['rejected_messages']}, lost in transit {fa.get('lost_in_transit', 0)}; "
            f"no feedback for {fa.get('feedback_lost_s', 0.0):.2f} s"
        )
    lines += warnings(report)
    return "\n".join(lines)


#: Share of observations below which the estimation metrics are flagged as partial.
ANSWERED_WARN_BELOW = 0.95
#: Share of the run without a fresh estimate above which the summary warns.
STALE_WARN_ABOVE = 0.05


def warnings(report: dict[str, Any]) -> list[str]:
    """Summary lines for what makes a run's figures weaker than they look."""
    out = []
    fa = report.get("faults", {})
    if fa.get("gave_up_at_s") is not None:
        since = (fa.get("outage_times_s") or [fa["gave_up_at_s"]])[-1]
        out.append(
            f"  WARNING: the estimator was lost for good: the master felt no force from "
            f"t = {since:.2f} s on (restarts given up at {fa['gave_up_at_s']:.2f} s: "
            f"{fa.get('last_error', '')})"
        )
    elif fa.get("cold_restarts"):
        out.append(
            f"  WARNING: {fa['cold_restarts']} restart(s) resumed from a reset estimator, which "
            "had forgotten the episode: its estimates after that can be wrong"
        )
    answered = report.get("estimation", {}).get("answered_fraction")
    if answered is not None and answered < ANSWERED_WARN_BELOW:
        out.append(
            f"  WARNING: only {100 * answered:.0f} % of the observations got an estimate; "
            "estimation.rmse/pcc score those only"
        )
    fb = report.get("feedback", {})
    stale, accepted = fb.get("rejected_stale") or 0, fb.get("accepted") or 0
    if stale and stale >= accepted:
        out.append(
            f"  WARNING: {stale} estimates arrived older than feedback.max_age_s and were not "
            f"displayed, against {accepted} displayed (clock.latency_ms above max_age_s "
            "leaves no feedback at all)"
        )
    stale_s, duration_s = fa.get("feedback_stale_s"), report.get("duration_s") or 0.0
    if stale_s is not None and duration_s > 0 and stale_s > STALE_WARN_ABOVE * duration_s:
        out.append(
            f"  WARNING: the master had no estimate younger than feedback.max_age_s for "
            f"{stale_s:.3f} s of {duration_s:.3f} s (faults.feedback_stale_s)"
        )
    tm = report.get("timing", {})
    misses, ticks = tm.get("deadline_misses") or 0, tm.get("ticks") or 0
    held = tm.get("realtime_held")
    if held is None and ticks:  # a report from before the key: the same rule
        from teleop.report import REALTIME_MISS_FRACTION

        held = misses <= REALTIME_MISS_FRACTION * ticks and not tm.get("resyncs")
    if report.get("clock") == "realtime" and held is False:
        share = f" of {ticks} ticks ({100 * misses / ticks:.1f} %)" if ticks else ""
        out.append(
            f"  WARNING: real time was NOT held: {misses} deadline misses{share}, the latest "
            f"tick {tm.get('max_lag_ms') or 0:.1f} ms past its deadline, "
            f"{tm.get('resyncs') or 0} resyncs, real-time factor "
            f"{tm.get('realtime_factor') or 0:.2f} (timing.realtime_held)"
        )
    dropped = (tm.get("camera") or {}).get("dropped") or 0
    if dropped:
        out.append(
            f"  WARNING: the camera thread fell behind and dropped {dropped} frames "
            "(timing.camera.dropped): the estimator saw fewer frames than the camera's rate"
        )
    return out


COMMANDS: dict[
    str, tuple[Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int], str]
] = {
    "run": (_add_run_args, _run_run, "run one scenario and write report.json and plots"),
}


def register_command(
    name: str,
    add_args: Callable[[argparse.ArgumentParser], None],
    run: Callable[[argparse.Namespace], int],
    help: str,
) -> None:
    """Add a `teleop NAME` subcommand (used by teleop.commands.record and teleop.commands.study)."""
    COMMANDS[name] = (add_args, run, help)


def build_parser() -> argparse.ArgumentParser:
    import teleop.commands  # noqa: F401  (registers record, study)

    ap = argparse.ArgumentParser(
        prog="teleop",
        description="Headless haptic teleoperation testbed with sensorless force feedback.",
        epilog="Example: teleop run scenarios/push.toml --estimator oracle --out out/push\n\n"
        + EXIT_CODES_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (add_args, _, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        add_args(p)
        if not p.epilog:
            p.epilog = RECORD_EXIT_CODES_HELP if name == "record" else EXIT_CODES_HELP
            p.formatter_class = argparse.RawDescriptionHelpFormatter
    return ap


#: The exit codes of `teleop run` and `teleop study`, wrapped for a terminal.
EXIT_CODES_HELP = """\
Exit codes:
  0    done
  2    bad arguments, scenario or model file (nothing run or written)
  3    the run finished and wrote its report, but the estimator was lost for good
       (no force feedback from faults.gave_up_at_s on)
  130  interrupted (Ctrl-C)
  143  stopped by SIGTERM (`kill`)
Interrupted or stopped, a run leaves none of its outputs half-written and closes the
estimator service it started; report.json (study.json for a study) is written last."""


#: The exit codes of `teleop record`.
RECORD_EXIT_CODES_HELP = """\
Exit codes:
  0    done: every episode asked for is in --out (recorded now or already there)
  1    a worker process died (killed, or crashed below Python); finished episodes are kept
  2    bad arguments or scenario files, or another recorder writing into --out (nothing
       recorded)
  130  interrupted (Ctrl-C)
  143  stopped by SIGTERM (`kill`)
Interrupted or stopped, a recording keeps the whole episodes written so far and leaves no
partial one: the same command records the rest."""


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    from estimator.exceptions import EstimatorError
    from robots.config import ConfigError

    # SIGTERM unwinds like Ctrl-C; `teleop record` installs its own handler over this one.
    with sigterm_raises_stopped():
        try:
            return COMMANDS[args.command][1](args)
        except (ConfigError, UsageError, FileNotFoundError, EstimatorError) as e:
            print(f"teleop {args.command}: error: {e}", file=sys.stderr)
            return EXIT_USAGE
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED
        except Stopped as e:
            print(f"stopped by {signal.Signals(e.signum).name}", file=sys.stderr)
            return exit_code(e.signum)


def _dump(obj: Any) -> str:
    return json.dumps(obj, indent=2)


if __name__ == "__main__":
    from teleop.cli import main as _main

    sys.exit(_main())

"""`teleop record`: randomized scripted push/pull episodes written as HDF5 training data."""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from estimator.checks import path_arg
from teleop.cli import UsageError, register_command
from teleop.commands.executor_options import add_executor_args, check_executor_args


def _add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "scenarios",
        nargs="+",
        metavar="SCENARIO",
        help="scenario TOML files with [record] ranges (scenarios/record_push.toml, "
        "record_pull.toml); episode i uses the (i mod count)-th",
    )
    p.add_argument(
        "--episodes",
        type=int,
        required=True,
        metavar="N",
        help="episodes in all, spread over the scenarios in turn",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the recording: episode i depends on (seed, i) only (default 0)",
    )
    p.add_argument(
        "--out",
        required=True,
        type=path_arg,
        metavar="DIR",
        help="directory of the episode files; complete episodes already there are skipped (resume)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        metavar="K",
        help="parallel processes, each with its own simulation (default 1)",
    )
    p.add_argument(
        "--camera-size",
        metavar="WxH",
        help="resolution of every camera, e.g. 320x240 (default: the scenario's)",
    )
    p.add_argument(
        "--test-set",
        action="store_true",
        help="held-out test set: tissue stiffness, thickness, pose and camera jitter "
        "drawn from outside the [record] ranges (docs/dataset.md)",
    )
    p.add_argument(
        "--inside",
        metavar="KEY[,KEY...]",
        default="",
        help="with --test-set: draw these [record] keys inside their training ranges after "
        "all (e.g. youngs_modulus_Pa,thickness_m), every other value as the plain test set "
        "of the same seed draws it",
    )
    p.add_argument(
        "--all-views",
        action="store_true",
        help="record every camera of the scenario in each episode (default: one "
        "view per episode, chosen at random)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="[STEM:]KEY=VALUE",
        help="override a scenario field before randomizing (repeatable); STEM: only in the "
        "scenario of that file name, e.g. record_push:record.depth_scale.hi=1.6",
    )
    p.add_argument(
        "--compression",
        choices=("gzip", "lzf"),
        default="gzip",
        help="frame compression (default gzip level 1; gzip files are about 30 %% smaller than "
        "lzf, lzf reads back faster)",
    )
    add_executor_args(p, "episode", "--workers")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _run(args: argparse.Namespace) -> int:
    from teleop.executors import ExecutorError, TaskFailedError
    from teleop.randomization import check_inside
    from teleop.record_errors import RecordError, RecordWorkerError
    from teleop.recording import RecordRequest, parse_size, record_dataset
    from teleop.worker_pool import exit_on_sigterm

    check_executor_args(args, "--workers", args.workers)
    exit_on_sigterm()  # `kill` stops the workers and leaves only whole episodes, like Ctrl-C
    try:
        req = RecordRequest(
            scenarios=[Path(s) for s in args.scenarios],
            out=Path(args.out),
            episodes=args.episodes,
            seed=args.seed,
            workers=args.workers,
            camera_size=parse_size(args.camera_size) if args.camera_size else None,
            test_set=args.test_set,
            inside=check_inside(k for k in args.inside.split(",") if k),
            all_views=args.all_views,
            overrides=list(args.overrides),
            compression=args.compression,
            progress=not args.quiet,
            executor=args.executor,
            ray_address=args.ray_address,
        )
        summary = record_dataset(req)
    except (RecordError, ExecutorError) as e:  # also: another recorder writing into --out
        raise UsageError(str(e)) from None
    except (RecordWorkerError, TaskFailedError) as e:  # the finished episodes are kept
        print(f"teleop record: error: {e}", file=sys.stderr)
        return 1
    d = summary.to_dict()
    tasks = ", ".join(f"{n} {t}" for t, n in sorted(d["tasks"].items()))
    print(
        f"{d['episodes']} episodes ({tasks}) in {d['out']}: {d['recorded']} recorded, "
        f"{d['skipped']} already there"
    )
    print(
        f"  {d['wall_s']:.0f} s, {d['episodes_per_min']:.2f} episodes/min, "
        f"{d['size_mb']:.1f} MB ({d['mb_per_episode']:.2f} MB/episode)"
    )
    if summary.recorded:
        peaks = sorted(r.peak_force_N for r in summary.recorded)
        print(
            f"  peak force per episode recorded now ({len(peaks)}): min {peaks[0]:.2f} N, "
            f"median {statistics.median(peaks):.2f} N, max {peaks[-1]:.2f} N"
        )
    print(json.dumps(d))
    return 0


register_command(
    "record",
    _add_args,
    _run,
    "record randomized push/pull episodes as HDF5 training data (docs/dataset.md)",
)

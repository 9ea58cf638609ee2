"""The --executor and --ray-address options `teleop study` and `teleop record` share."""

from __future__ import annotations

import argparse

from teleop.cli import UsageError
from teleop.executors import EXECUTOR_NAMES, RAY_INSTALL, executor_problem


def add_executor_args(p: argparse.ArgumentParser, what: str, parallel_flag: str) -> None:
    """Add --executor and --ray-address; `what` is what one task is ("run", "episode"),
    `parallel_flag` the option that runs several at once locally (--jobs, --workers)."""
    p.add_argument(
        "--executor",
        choices=EXECUTOR_NAMES,
        default="local",
        help=f"where the {what}s execute: local (default): on this host, {parallel_flag} at "
        f"once; ray: each {what} a "
        "task on a Ray cluster (--ray-address; without it a Ray instance on this host, for "
        f"this command only), its outputs written here as local ones are. Needs {RAY_INSTALL} "
        "here and on every node; docs/scaling.md",
    )
    p.add_argument(
        "--ray-address",
        metavar="HOST:PORT",
        help="with --executor ray: the head of the cluster (`ray start --head --port PORT` "
        "there; other hosts join it with `ray start --address HOST:PORT`)",
    )


def check_executor_args(args: argparse.Namespace, parallel_flag: str, parallel: int) -> None:
    """Refuse --executor / --ray-address that do not go with the other options.

    Raises:
        UsageError: In a sentence (`executor_problem`).
    """
    why = executor_problem(args.executor, args.ray_address, parallel, parallel_flag)
    if why is not None:
        raise UsageError(why)

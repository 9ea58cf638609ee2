"""`estimator experiments`: the paper's experiments trained, scored and written as a report.

Examples::

    estimator experiments --quick --out /tmp/report             # synthetic data, < 1 min
    estimator experiments --data data/train --test-data data/test --out docs/results \\
        --reuse-cnn models/rcnn_compact_IIIA --work out/exp_v3_work --threads 2

Writes OUT/report.md (every table with the paper's figure beside ours), OUT/results.json and
the PNG figures; models and caches go to --work (default runs/experiments, resumable).
Documented in docs/results/README.md.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from estimator.checks import path_arg
from estimator.cli import (
    EXIT_OK,
    EXIT_USAGE,
    non_negative_int,
    options_from_args,
    positive_int,
    register_command,
    torch_device,
)
from estimator.exceptions import EstimatorError


def _add_args(p: argparse.ArgumentParser) -> None:
    p.epilog = (
        "The full run on recipe v3 (120 training episodes) with --reuse-cnn took 107 min on "
        "2 CPU cores; --quick takes about a minute. A rerun with the same --work resumes from "
        "the models finished there. See docs/results/README.md."
    )
    p.add_argument(
        "--data",
        type=Path,
        metavar="DIR",
        help="training episodes (required unless --quick, which writes synthetic ones)",
    )
    p.add_argument("--out", required=True, type=path_arg, metavar="DIR", help="report directory")
    p.add_argument(
        "--test-data",
        type=Path,
        metavar="DIR",
        help="held-out test episodes (default: the held-out split of --data)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="tiny budgets; without --data, on synthetic episodes written to --work (CI)",
    )
    p.add_argument(
        "--reuse-cnn",
        type=Path,
        metavar="MODEL",
        help="reuse this trained compact CNN (a case II/III model: its stem or either file, "
        "or MODEL.run/cnn) "
        "instead of training stage 1; a case III model is also scored as 'shipped'",
    )
    p.add_argument(
        "--work",
        type=Path,
        default=Path("runs/experiments"),
        metavar="DIR",
        help="models and caches; a rerun resumes from them (default %(default)s)",
    )
    p.add_argument(
        "--paper-tables",
        type=Path,
        metavar="PATH",
        help="the paper's tables (default: the shipped docs/paper_tables.json)",
    )
    p.add_argument(
        "--seed", type=non_negative_int, default=0, help="seed, >= 0 (default %(default)s)"
    )
    p.add_argument("--device", default="cpu", type=torch_device, help="torch device (default cpu)")
    p.add_argument(
        "--threads", type=positive_int, metavar="N", help="torch CPU threads (1 on busy cores)"
    )
    p.add_argument("--lstm-epochs", type=float, metavar="E", help="override stage-2 epochs")
    p.add_argument("--vgg16-iterations", type=int, metavar="N", help="override VGG16 steps")
    p.add_argument("--fresh", action="store_true", help="retrain models found in --work")


def _command_line(args: argparse.Namespace) -> str:
    """The command as it would be typed again (options in a fixed order, defaults left out)."""
    words = ["estimator", "experiments"]
    for name in ("data", "test_data", "out", "reuse_cnn", "work", "paper_tables", "seed",
                 "device", "threads", "lstm_epochs", "vgg16_iterations"):  # fmt: skip
        value = getattr(args, name)
        if value is not None and not (name == "seed" and value == 0) and value != "cpu":
            words += [f"--{name.replace('_', '-')}", str(value)]
    words += [f"--{flag}" for flag in ("quick", "fresh") if getattr(args, flag)]
    return shlex.join(words)


def _run(args: argparse.Namespace) -> int:
    import torch

    from estimator.experiments import ExperimentOptions, run_experiments

    if args.data is None and not args.quick:
        print("estimator experiments: --data is required (or --quick)", file=sys.stderr)
        return EXIT_USAGE
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    opts = options_from_args(
        ExperimentOptions,
        args,
        out_dir=args.out,
        work_dir=args.work,
        data_dir=args.data,
        test_dir=args.test_data,
        command=_command_line(args),
    )
    try:
        result = run_experiments(opts)
    except (EstimatorError, ValueError) as e:
        print(f"estimator experiments: {e}", file=sys.stderr)
        return EXIT_USAGE
    print(f"estimator experiments: {result.report} ({result.total_s / 60:.1f} min)")
    return EXIT_OK


register_command("experiments", _add_args, _run, "the paper's experiments: train, score, report.md")

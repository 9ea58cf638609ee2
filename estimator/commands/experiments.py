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

from estimator.cli import (
    EXIT_OK,
    EXIT_USAGE,
    add_options,
    options_from_args,
    positive_int,
    register_command,
)
from estimator.exceptions import EstimatorError


def _add_args(p: argparse.ArgumentParser) -> None:
    from estimator.experiments.config import ExperimentOptions

    p.epilog = (
        "The full run on recipe v3 (120 training episodes) with --reuse-cnn took 107 min on "
        "2 CPU cores; --quick takes about a minute. A rerun with the same --work resumes from "
        "the models finished there. See docs/results/README.md."
    )
    add_options(p, ExperimentOptions)  # its options, declared on ExperimentOptions
    p.add_argument(
        "--threads", type=positive_int, metavar="N", help="torch CPU threads (1 on busy cores)"
    )


def _command_line(args: argparse.Namespace) -> str:
    """The command as it would be typed again (options in a fixed order, defaults left out)."""
    words = ["estimator", "experiments"]
    for flag, name in (("data", "data_dir"), ("test-data", "test_dir"), ("out", "out_dir"),
                       ("reuse-cnn", "reuse_cnn"), ("work", "work_dir"),
                       ("paper-tables", "paper_tables"), ("seed", "seed"), ("device", "device"),
                       ("threads", "threads"), ("lstm-epochs", "lstm_epochs"),
                       ("vgg16-iterations", "vgg16_iterations")):  # fmt: skip
        value = getattr(args, name)
        if value is not None and not (name == "seed" and value == 0) and value != "cpu":
            words += [f"--{flag}", str(value)]
    words += [f"--{flag}" for flag in ("quick", "fresh") if getattr(args, flag)]
    return shlex.join(words)


def _run(args: argparse.Namespace) -> int:
    import torch

    from estimator.experiments import ExperimentOptions, run_experiments

    if args.data_dir is None and not args.quick:
        print("estimator experiments: --data is required (or --quick)", file=sys.stderr)
        return EXIT_USAGE
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    opts = options_from_args(ExperimentOptions, args, command=_command_line(args))
    try:
        result = run_experiments(opts)
    except (EstimatorError, ValueError) as e:
        print(f"estimator experiments: {e}", file=sys.stderr)
        return EXIT_USAGE
    print(f"estimator experiments: {result.report} ({result.total_s / 60:.1f} min)")
    return EXIT_OK


register_command("experiments", _add_args, _run, "the paper's experiments: train, score, report.md")

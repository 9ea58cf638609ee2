"""`estimator train`: the paper's two-stage RCNN training, or the ARMAX baseline (--case armax).

Examples::

    estimator train --data data/ --case III --loss A --preset cpu --out models/rcnn_IIIA
    estimator train --data data/ --case III --backbone vgg16 --preset paper \\
        --init-weights vgg16-397923af.pth --device cuda --out models/rcnn_vgg16_IIIA
    torchrun --nproc_per_node=2 --standalone -m estimator.cli train --data data/ ... (DDP)
    estimator train --data data/ --case armax --out models/armax

Documented in docs/training.md.
"""

from __future__ import annotations

import argparse
import sys

from estimator.cli import EXIT_OK, EXIT_USAGE, add_options, options_from_args, register_command
from estimator.exceptions import EstimatorError

#: Exit code when --stop-after interrupted training (resume with --resume).
EXIT_INTERRUPTED = 4


def _add_args(p: argparse.ArgumentParser) -> None:
    from estimator.training.options import BUDGET_GROUP, TrainOptions

    add_options(p, TrainOptions)  # every option of TrainOptions, declared there
    budget = next(g for g in p._action_groups if g.title == BUDGET_GROUP)
    budget.add_argument("--epochs", type=float, metavar="E", help="epochs of both stages")
    p.add_argument(
        "--armax-orders",
        default="auto",
        metavar="NA,NB,NC[,NK]",
        help="ARMAX orders for --case armax, or auto (the default): chosen by AIC of the "
        "simulation error on the training episodes over na 1-3, nb 1-3, nc 0-2, nk 0",
    )


def _run(args: argparse.Namespace) -> int:
    from estimator.estimators.armax import ArmaxOrders
    from estimator.training.armax_fit import train_armax
    from estimator.training.options import TrainOptions
    from estimator.training.trainer import train

    cnn_epochs = args.cnn_epochs if args.cnn_epochs is not None else args.epochs
    lstm_epochs = args.lstm_epochs if args.lstm_epochs is not None else args.epochs
    try:
        # every option is a TrainOptions field (add_options), carried across by name
        opts = options_from_args(
            TrainOptions,
            args,
            cnn_epochs=cnn_epochs if args.cnn_iterations is None else None,
            lstm_epochs=lstm_epochs if args.lstm_iterations is None else None,
        )
        if args.case == "armax":
            auto = args.armax_orders.strip().lower() == "auto"
            path = train_armax(opts, None if auto else ArmaxOrders.parse(args.armax_orders))
            print(f"estimator train: ARMAX model written to {path}")
            return EXIT_OK
        result = train(opts)
    except (EstimatorError, ValueError, FileExistsError) as e:
        print(f"estimator train: {e}", file=sys.stderr)
        return EXIT_USAGE
    if not result.completed:
        print(f"estimator train: interrupted; continue with --resume ({result.run_dir})")
        return EXIT_INTERRUPTED
    print(f"estimator train: {result.plan.label}")
    print(f"estimator train: model written to {result.model.config} (+ .safetensors)")
    return EXIT_OK


register_command("train", _add_args, _run, "train the paper's RCNN (two stages) or ARMAX")

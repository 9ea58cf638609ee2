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

#: Exit code when --stop-after interrupted training (resume with --resume).
EXIT_INTERRUPTED = 4
_CASES = ("I", "II", "III", "armax")


def _add_args(p: argparse.ArgumentParser) -> None:
    from estimator.models.recurrent import CELLS
    from estimator.training.presets import LOSSES, PRESETS

    p.add_argument("--data", required=True, type=Path, metavar="DIR", help="episode directory")
    p.add_argument(
        "--out",
        required=True,
        type=path_arg,
        metavar="MODEL",
        help="model path stem: writes MODEL.safetensors + MODEL.json, run in MODEL.run/",
    )
    p.add_argument(
        "--case",
        default="III",
        choices=_CASES,
        help="I tool only, II video only, III video + tool, armax: the baseline "
        "(default %(default)s)",
    )
    p.add_argument(
        "--loss",
        default="A",
        choices=sorted(LOSSES),
        help="LSTM loss: A = 0.75 RMSE + 0.25 GDL, B = RMSE (default %(default)s)",
    )
    p.add_argument(
        "--backbone",
        default="compact",
        choices=("compact", "vgg16"),
        help="CNN (default %(default)s; vgg16 is the paper's)",
    )
    p.add_argument(
        "--preset",
        default="cpu",
        choices=sorted(PRESETS),
        help="hyper-parameters and budget (default %(default)s; see docs/training.md)",
    )
    p.add_argument(
        "--init-weights",
        type=Path,
        metavar="PATH",
        help="CNN start: torchvision vgg16 .pth (ImageNet) or a model checkpoint",
    )
    p.add_argument(
        "--reuse-cnn",
        type=Path,
        metavar="MODEL",
        help="skip stage 1: take the trained CNN of a case II/III model or a run's cnn checkpoint",
    )
    p.add_argument(
        "--cell",
        choices=sorted(CELLS),
        help="recurrent cell instead of the paper's LSTM-CIFG (cifg)",
    )
    p.add_argument(
        "--video-dropout",
        type=float,
        metavar="P",
        help="stage 2: dropout on the video features at the LSTM input, training only "
        "(default: the preset's)",
    )
    p.add_argument(
        "--stored-state",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="stage 2: start each training window from the state the net reaches there over "
        "the whole episode (refreshed every epoch) instead of from zeros (default: the preset's)",
    )
    p.add_argument(
        "--stored-state-share",
        type=float,
        metavar="F",
        help="with --stored-state: the share of windows that start from their stored state, "
        "the others from zeros (default: the preset's, 1)",
    )
    p.add_argument(
        "--tool-position-jitter",
        type=float,
        metavar="M",
        dest="tool_position_jitter_m",
        help="stage 2: in every epoch move each training episode's tool position by one "
        "offset, uniform in +/- M metres per axis, as if tool and tissue had moved together "
        "(default: the preset's, 0; `make model` uses 0.004 for the RCNN)",
    )
    p.add_argument(
        "--time-steps",
        type=int,
        metavar="T",
        help="stage 2: window length T of the training sequences (default: the preset's, "
        "the paper's 64); the trained model runs over whole episodes whatever T",
    )
    p.add_argument(
        "--tool-readout",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="case I/III: add a head term linear in the tool inputs, its gains set by the "
        "LSTM state, so estimates can exceed the forces of training (not the paper's; "
        "default: the preset's, off; see docs/training.md)",
    )
    p.add_argument("--resume", action="store_true", help="continue the run in MODEL.run/")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="discard an earlier run's checkpoints in MODEL.run/ (caches are kept) and replace "
        "the model at MODEL (refused without it); armax over an RCNN also removes its "
        "MODEL.safetensors",
    )
    p.add_argument(
        "--seed", type=non_negative_int, default=0, help="seed, >= 0 (default %(default)s)"
    )
    p.add_argument("--camera", type=int, default=0, metavar="K", help="camera index (default 0)")
    budget = p.add_argument_group("budget overrides (otherwise the preset's)")
    budget.add_argument("--epochs", type=float, help="epochs of both stages")
    budget.add_argument("--cnn-epochs", type=float, help="epochs of stage 1 (CNN)")
    budget.add_argument("--lstm-epochs", type=float, help="epochs of stage 2 (LSTM)")
    budget.add_argument("--cnn-iterations", type=int, help="optimizer steps of stage 1")
    budget.add_argument("--lstm-iterations", type=int, help="optimizer steps of stage 2")
    p.add_argument(
        "--test-fraction",
        type=float,
        default=0.25,
        help="share of episodes held out, per task (default %(default)s)",
    )
    p.add_argument(
        "--test-episodes",
        metavar="ID,ID,...",
        help="hold out exactly these episodes (ids or file names)",
    )
    p.add_argument(
        "--max-train-episodes",
        type=positive_int,
        metavar="N",
        help="train on at most N of the training episodes: when the split holds more, N are "
        "drawn by a shuffle seeded by --seed, the tasks in turn (pull, push, pull, ...) so "
        "both stay in (default: all; --case armax always uses all)",
    )
    p.add_argument(
        "--max-heldout-episodes",
        type=positive_int,
        metavar="N",
        help="score at most N held-out episodes, drawn the same way",
    )
    p.add_argument(
        "--cache",
        type=Path,
        metavar="DIR",
        help="frame and feature cache (default MODEL.run/cache)",
    )
    p.add_argument(
        "--device",
        default="cpu",
        type=torch_device,
        help="torch device: cpu, cuda, cuda:N (default cpu)",
    )
    p.add_argument(
        "--threads",
        type=positive_int,
        metavar="N",
        help="torch CPU threads (default: torch's; 1 is faster on busy shared cores)",
    )
    p.add_argument(
        "--train-preprocessing",
        default="offline",
        choices=("offline", "realtime"),
        help="space-time frames both stages learn from: offline (the paper, whole-sequence "
        "mean) or realtime (causal, as the running estimator sees them); default "
        "%(default)s, but the shipped models use realtime (as `make model` does) and "
        "`estimator evaluate` streams realtime frames by default, so an offline-trained "
        "model gets a mismatch note there",
    )
    p.add_argument(
        "--armax-orders",
        default="2,2,2,0",
        metavar="NA,NB,NC[,NK]",
        help="ARMAX orders for --case armax (default %(default)s)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--stop-after", type=int, help=argparse.SUPPRESS)  # tests: interrupt


def _run(args: argparse.Namespace) -> int:
    from estimator.estimators.armax import ArmaxOrders
    from estimator.training.armax_fit import train_armax
    from estimator.training.options import TrainOptions
    from estimator.training.trainer import train

    cnn_epochs = args.cnn_epochs if args.cnn_epochs is not None else args.epochs
    lstm_epochs = args.lstm_epochs if args.lstm_epochs is not None else args.epochs
    tests = tuple(t for t in args.test_episodes.split(",") if t) if args.test_episodes else None
    try:
        # every option whose dest is a TrainOptions field goes across by name
        opts = options_from_args(
            TrainOptions,
            args,
            data_dir=args.data,
            test_episodes=tests,
            cnn_epochs=cnn_epochs if args.cnn_iterations is None else None,
            lstm_epochs=lstm_epochs if args.lstm_iterations is None else None,
            cache_dir=args.cache,
            preprocessing=args.train_preprocessing,
            progress=not args.no_progress,
        )
        if args.case == "armax":
            path = train_armax(opts, ArmaxOrders.parse(args.armax_orders))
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

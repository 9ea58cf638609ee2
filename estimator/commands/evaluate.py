"""`estimator evaluate`: metrics.json and plots of a trained model on episode files.

Example::

    estimator evaluate --model models/rcnn_IIIA --data data/ --out results/rcnn_IIIA

Streams each episode through the causal estimator by default (``--realtime``); ``--offline``
uses the paper's whole-sequence preprocessing instead. Documented in docs/training.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from estimator.checks import path_arg
from estimator.cli import EXIT_OK, EXIT_USAGE, positive_int, register_command, torch_device
from estimator.exceptions import EstimatorError


def _add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, metavar="MODEL", help="model file or stem")
    p.add_argument("--data", required=True, type=Path, metavar="DIR", help="episode directory")
    p.add_argument("--out", required=True, type=path_arg, metavar="DIR", help="output directory")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument(
        "--realtime",
        dest="mode",
        action="store_const",
        const="realtime",
        help="stream through the causal estimator (default)",
    )
    mode.add_argument(
        "--offline",
        dest="mode",
        action="store_const",
        const="offline",
        help="the paper's offline preprocessing of whole sequences",
    )
    p.set_defaults(mode="realtime")
    p.add_argument(
        "--split",
        default="auto",
        choices=("auto", "test", "all"),
        help="episodes: the model's held-out ones (test), all, or test if present (auto, default)",
    )
    p.add_argument("--device", default="cpu", type=torch_device, help="torch device (default cpu)")
    p.add_argument(
        "--threads", type=positive_int, metavar="N", help="torch CPU threads (default torch's)"
    )
    p.add_argument(
        "--paper-tables",
        type=Path,
        metavar="PATH",
        help="the paper's tables for its column (default: the shipped docs/paper_tables.json)",
    )
    p.add_argument("--no-plots", action="store_true", help="metrics.json only")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _row(group: str, m: dict[str, Any]) -> str:
    if not m.get("n_samples"):
        return f"{group:<5} (no episodes)"

    def fmt(values: list[float | None]) -> str:
        return " ".join("  n/a " if v is None else f"{v:6.3f}" for v in values)

    return (
        f"{group:<5} {m['n_episodes']:>3} ep  PCC {fmt(m['pcc'])}\n"
        f"{'':<12}PCC/episode {fmt(m['pcc_episode_mean'])}\n"
        f"{'':<12}RMSE[N,Nm] {fmt(m['rmse'])}\n"
        f"{'':<12}RMSE(+/-5) {fmt(m['rmse_normalized'])}  MRE {fmt([m['mre']])}"
    )


def _run(args: argparse.Namespace) -> int:
    import torch

    from estimator.checks import check_out_dir
    from estimator.evaluation.evaluate import evaluate

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    try:
        check_out_dir(args.out, "--out")  # before minutes of scoring
        doc = evaluate(
            args.model,
            args.data,
            args.out,
            mode=args.mode,
            selection=args.split,
            device=args.device,
            paper_tables=args.paper_tables,
            progress=not args.no_progress,
            plots=not args.no_plots,
        )
    except (EstimatorError, ValueError) as e:
        print(f"estimator evaluate: {e}", file=sys.stderr)
        return EXIT_USAGE
    print(f"{doc['estimator']}: {doc['label']}  [{doc['mode']} preprocessing]")
    if doc.get("preprocessing_mismatch"):
        print(f"estimator evaluate: note: {doc['preprocessing_mismatch']}", file=sys.stderr)
    if "none of the model's held-out episodes" in doc["episodes"]["selection"]:
        print(
            "estimator evaluate: note: none of the model's held-out episodes is in --data, so "
            "every episode there was scored; if the model trained on some, those scores are "
            "not held-out ones (--split test insists on the held-out episodes)",
            file=sys.stderr,
        )
    for key in ("scene_mismatch", "frame_size_mismatch"):
        if doc.get(key):
            print(f"estimator evaluate: note: {doc[key]}", file=sys.stderr)
    print("components: Fx Fy Fz Tx Ty Tz")
    for group in ("push", "pull", "all"):
        print(_row(group, doc[group]))
    print(f"estimator evaluate: wrote {args.out / 'metrics.json'} and {len(doc['plots'])} plots")
    return EXIT_OK


register_command("evaluate", _add_args, _run, "metrics and plots of a model on episode files")

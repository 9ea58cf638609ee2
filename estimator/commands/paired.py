"""`estimator paired A B --metrics MA --metrics MB --key KEY`: one drawn parameter's effect.

A and B hold the same episodes (same scenarios, --episodes and --seed) recorded with KEY
drawn otherwise; MA and MB are `estimator evaluate`'s metrics.json of one model on each. Per
pair it prints KEY in both, how far the inputs moved (tip path, pixels) and the ratio B / A
of the true and of the estimated component's standard deviation (estimator.analysis.paired). The
last line is one JSON object. Exit code 2, naming the file, for folders of different
episodes, a metrics.json of other episodes, or a damaged episode file.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from estimator.cli import EXIT_OK, EXIT_USAGE, register_command


def _add_args(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = (
        "Example (is the tissue's stiffness visible to the shipped model?):\n"
        "  teleop record scenarios/record_push.toml scenarios/record_pull.toml --episodes 16 \\\n"
        "    --seed 1 --test-set --inside youngs_modulus_Pa --out data/test_inE\n"
        "  estimator evaluate --model models/rcnn_compact_IIIA.json --data data/test_inE \\\n"
        "    --out out/inE   (and the same on data/test --out out/test)\n"
        "  estimator paired data/test data/test_inE --metrics out/test --metrics out/inE \\\n"
        "    --key youngs_modulus_Pa"
    )
    p.add_argument("a", metavar="A", type=Path, help="directory of episode files")
    p.add_argument("b", metavar="B", type=Path, help="the same episodes, KEY drawn otherwise")
    p.add_argument(
        "--metrics",
        type=Path,
        metavar="PATH",
        action="append",
        required=True,
        help="metrics.json (or its directory) of `estimator evaluate` on A, then on B",
    )
    p.add_argument(
        "--key",
        required=True,
        help="the [record] key the two sets draw differently, e.g. youngs_modulus_Pa",
    )
    p.add_argument(
        "--component",
        default="Fz",
        help="wrench component whose spread is compared (default Fz)",
    )
    p.add_argument("--camera", type=int, default=0, help="camera index (default 0)")


def _run(args: argparse.Namespace) -> int:
    from estimator.analysis.paired import pair_episodes, summarize
    from estimator.exceptions import DatasetError

    if args.camera < 0:
        print(f"estimator paired: --camera must be >= 0, got {args.camera}", file=sys.stderr)
        return EXIT_USAGE
    if len(args.metrics) != 2:
        print(
            f"estimator paired: give --metrics twice (A's, then B's), got {len(args.metrics)}",
            file=sys.stderr,
        )
        return EXIT_USAGE
    try:
        ma, mb = args.metrics
        pairs = pair_episodes(args.a, args.b, ma, mb, args.key, args.component, args.camera)
        doc = summarize(pairs)
    except (DatasetError, ValueError) as e:
        print(f"estimator paired: {e}", file=sys.stderr)
        return EXIT_USAGE
    c = args.component

    def f(v: float | None, width: int, digits: int = 2) -> str:
        return ("n/a" if v is None else f"{v:.{digits}f}").rjust(width)

    print(f"{args.key}: A = {args.a}, B = {args.b}; {c} spread ratios B / A")
    print(f"{'episode':<22} {'A':>9} {'B':>9} {'B/A':>5}  {'tool dx mm':>10} {'pixel |d|':>9}"
          f"  {'true ' + c:>8} {'est ' + c:>7}")  # fmt: skip
    for p in pairs:
        print(
            f"{p.episode_id:<22} {p.value_a:9.4g} {p.value_b:9.4g} {f(p.value_ratio, 5)}  "
            f"{p.tool_dx_max_m * 1e3:10.3f} {p.frame_abs_diff:9.2f}  "
            f"{f(p.true_std_ratio, 8)} {f(p.estimate_std_ratio, 7)}"
        )
    print(
        f"log ratio correlation with {args.key}'s: truth "
        f"{f(doc['log_corr_true'], 0)}, estimate {f(doc['log_corr_estimate'], 0)}; "
        f"tip paths within {doc['tool_dx_max_m'] * 1e3:.3f} mm, "
        f"pixels {doc['frame_abs_diff_mean']:.2f} of 255 apart on average"
    )
    if any(p.value_ratio is None or p.true_std_ratio is None for p in pairs):
        print(
            "estimator paired: note: n/a where a value or spread is 0, or the two values of "
            "other signs (no ratio); those pairs are left out of the correlations",
            file=sys.stderr,
        )
    if doc["unequal_lengths"]:
        ids = ", ".join(doc["unequal_lengths"][:3])
        print(
            f"estimator paired: note: {len(doc['unequal_lengths'])} pair(s) differ in length "
            f"({ids}): paths and pixels compared over the common samples, spreads over each "
            "whole episode",
            file=sys.stderr,
        )
    print(json.dumps({"a": str(args.a), "b": str(args.b), "key": args.key, **doc}))
    return EXIT_OK


register_command(
    "paired", _add_args, _run, "what one drawn parameter does to inputs, truth and a model"
)

"""`estimator ceiling DATA [--fit-data DIR]`: Fz PCC from the true geometry, a reference.

Prints, per task, the PCC of Fz against its least-squares fit on the tip's true depth below
the tissue surface and the lift of a grasp (cubic polynomials), without and with the true
stiffness (estimator.ceiling). With `--fit-data` the fit comes from other episodes (e.g. the
training set); otherwise from DATA itself (optimistic). The last line is one JSON object.
Exit code 2, naming the file, for a missing or empty directory or a damaged episode file.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from estimator.cli import EXIT_OK, EXIT_USAGE, register_command


def _add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", metavar="DATA", type=Path, help="directory of episode files to score")
    p.add_argument(
        "--fit-data",
        type=Path,
        metavar="DIR",
        default=None,
        help="fit on these episodes instead of DATA (e.g. data/train when DATA is data/test)",
    )


def _fmt(v: float | None) -> str:
    return "  n/a" if v is None else f"{v:5.3f}"


def _run(args: argparse.Namespace) -> int:
    from estimator.ceiling import read_directory, reference_table
    from estimator.dataset import DatasetError

    try:
        scored = read_directory(args.data)
        fit = read_directory(args.fit_data) if args.fit_data is not None else None
        table = reference_table(scored, fit)
    except (DatasetError, ValueError) as e:
        print(f"estimator ceiling: {e}", file=sys.stderr)
        return EXIT_USAGE
    where = f"fit on {args.fit_data}" if fit is not None else "fit on the scored data"
    print(f"Fz PCC of a least-squares fit on the true geometry ({where}), {args.data}:")
    print("task  episodes  geometry  geometry+stiffness")
    for task, row in table.items():
        print(
            f"{task:<5} {int(row['episodes'] or 0):8d}     {_fmt(row['geometry'])}"
            f"             {_fmt(row['geometry_and_stiffness'])}"
        )
    doc: dict[str, object] = {
        "data": str(args.data),
        "fit_data": None if fit is None else str(args.fit_data),
    }
    doc.update(table)
    print(json.dumps(doc))
    return EXIT_OK


register_command(
    "ceiling", _add_args, _run, "Fz PCC reachable from the true tool-tissue geometry (a reference)"
)

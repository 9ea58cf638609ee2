"""`estimator ceiling DATA [--fit-data DIR]`: Fz PCC from the true geometry, a reference.

Prints, per task, the PCC of Fz against its least-squares fit on the tip's true depth below
the tissue surface and the lift of a grasp (polynomials of degree 1, 2 or 3: the best is kept
and named, each degree's PCC follows), without and with the true stiffness, and below the
nominal surface instead of the true one: where the scenario put the tissue before the recorder
moved it up or down, i.e. the depth that tool data alone can tell (estimator.analysis.ceiling). With
`--fit-data` the fit comes from other episodes (e.g. the training set); otherwise from DATA
itself (optimistic). The last line is one JSON object.
Exit code 2, naming the file, for a missing or empty directory or a damaged episode file.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from estimator.cli import EXIT_OK, EXIT_USAGE, register_command


def _add_args(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = (
        "columns, per task:\n"
        "  geometry            Fz fitted on the tip's depth below the true tissue surface and\n"
        "                      the lift of a grasp (the best of degrees 1, 2, 3; degree given)\n"
        "  nominal surface     the same below the surface the scenario put before the\n"
        "                      recorder moved it: what tool data alone tells of the depth\n"
        "  geometry+stiffness  the true geometry with the true E / thickness, which no\n"
        "                      estimator sees\n"
        "Scoring data/test with --fit-data data/train is a stiffness-blind static estimator\n"
        "with an oracle for the surface; without it the fit is on DATA itself (optimistic)."
    )
    p.add_argument("data", metavar="DATA", type=Path, help="directory of episode files to score")
    p.add_argument(
        "--fit-data",
        type=Path,
        metavar="DIR",
        default=None,
        help="fit on these episodes instead of DATA (e.g. data/train when DATA is data/test)",
    )
    p.add_argument(
        "--metrics",
        type=Path,
        metavar="PATH",
        action="append",
        default=[],
        help="metrics.json (or its directory) of `estimator evaluate` on DATA: prints the "
        "model's Fz PCC and how much of the way from the nominal-surface fit to the "
        "geometry fit it covers (repeatable)",
    )


def _fmt(v: object) -> str:
    return "  n/a" if not isinstance(v, float) else f"{v:5.3f}"


def _run(args: argparse.Namespace) -> int:
    from estimator.analysis.ceiling import read_directory, reference_table
    from estimator.exceptions import DatasetError

    try:
        scored = read_directory(args.data)
        fit = read_directory(args.fit_data) if args.fit_data is not None else None
        table = reference_table(scored, fit)
        models = [_model_fz(m, args.data, table) for m in args.metrics]
    except (DatasetError, ValueError) as e:
        print(f"estimator ceiling: {e}", file=sys.stderr)
        return EXIT_USAGE
    where = f"fit on {args.fit_data}" if fit is not None else "fit on the scored data"
    print(f"Fz PCC of a least-squares fit on the true geometry ({where}), {args.data}:")
    head = ["task", "episodes", "geometry", "degree", "nominal surface", "degree"]
    head += ["geometry+stiffness", "degree"]
    print("  ".join(head) + "  geometry at degree 1 / 2 / 3")
    for task, row in table.items():
        by_degree = row["geometry_by_degree"]
        assert isinstance(by_degree, dict)
        cells = [task, str(row["episodes"]), _fmt(row["geometry"]), str(row["geometry_degree"])]
        cells += [_fmt(row["nominal_surface"]), str(row["nominal_surface_degree"])]
        cells += [_fmt(row["geometry_and_stiffness"]), str(row["geometry_and_stiffness_degree"])]
        line = "  ".join(
            c.rjust(len(h)) if i else c.ljust(len(h))
            for i, (c, h) in enumerate(zip(cells, head, strict=True))
        )
        print(line + "  " + " / ".join(_fmt(v).strip() for v in by_degree.values()))
    if models:
        print("model Fz PCC, and its share of the way from the nominal-surface fit to the")
        print("geometry fit (0 %: what tool data alone tells; 100 %: the true depth):")
        for m in models:
            for task, v in m["tasks"].items():
                share = v["share_of_geometry_gap"]
                pct = "  n/a" if share is None else f"{100 * share:4.0f} %"
                print(f"  {m['metrics']}  {task:<4}  {_fmt(v['fz_pcc'])}  {pct}")
    doc: dict[str, object] = {
        "data": str(args.data),
        "fit_data": None if fit is None else str(args.fit_data),
    }
    doc.update(table)
    if models:
        doc["models"] = models
    print(json.dumps(doc))
    return EXIT_OK


def _model_fz(path: Path, data: Path, table: dict[str, dict[str, object]]) -> dict[str, Any]:
    """A model's Fz PCC per task from its metrics.json on `data`, and the share of the way from
    the nominal-surface reference to the geometry reference it covers (None when they tie).

    Raises:
        ValueError: Not a metrics.json, or scored on other episodes than `data` holds.
    """
    from estimator.data.episode_file import episode_info, list_episodes
    from estimator.evaluation.metrics_file import read_metrics

    doc = read_metrics(path)
    mine = sorted(episode_info(p).meta.episode_id for p in list_episodes(data))
    ids = doc.get("episodes", {}).get("ids") if isinstance(doc.get("episodes"), dict) else None
    if not isinstance(ids, list) or sorted(ids) != mine:
        raise ValueError(f"{doc['_file']}: not scored on the episodes of {data}")
    tasks: dict[str, dict[str, float | None]] = {}
    for task, row in table.items():
        try:
            fz = float(doc[task]["pcc"][2])
        except (KeyError, IndexError, TypeError, ValueError):
            raise ValueError(f"{doc['_file']}: no {task} Fz PCC") from None
        geo, nom = row["geometry"], row["nominal_surface"]
        share = None
        if isinstance(geo, float) and isinstance(nom, float) and abs(geo - nom) > 1e-9:
            share = (fz - nom) / (geo - nom)
        tasks[task] = {"fz_pcc": fz, "share_of_geometry_gap": share}
    return {"metrics": doc["_file"], "tasks": tasks}


register_command(
    "ceiling", _add_args, _run, "Fz PCC reachable from the true tool-tissue geometry (a reference)"
)

"""`estimator compare A B`: is estimator A's pooled PCC really above B's on the same episodes?

A and B are metrics.json files of `estimator evaluate` (or the directories holding them) on
the same episodes. Per group (push, pull, all) and component the command prints both PCCs,
their difference, its 95 % episode-bootstrap interval (paired: every resample draws the same
episodes for both) and the share of resamples in which A comes out ahead
(estimator.evaluation.bootstrap); for a group of fewer than `bootstrap.MIN_EPISODES`
episodes those two are n/a (null in the JSON), with a note. The last line is one JSON object
with the same numbers. Exit code 2, naming the file, for a missing or foreign file or episodes
that differ between A and B.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from estimator.cli import EXIT_OK, EXIT_USAGE, non_negative_int, positive_int, register_command

GROUPS = ("push", "pull", "all")
COMPONENTS = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")
_NA_SPREAD = f"{'n/a':<16}  {'n/a':>7}"  # interval and share of a group too small to resample


def _add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("a", metavar="A", type=Path, help="metrics.json (or its directory) of A")
    p.add_argument("b", metavar="B", type=Path, help="metrics.json (or its directory) of B")
    p.add_argument(
        "--resamples",
        type=positive_int,
        default=2000,
        help="episode resamples (default %(default)s)",
    )
    p.add_argument(
        "--seed", type=non_negative_int, default=0, help="resampling seed (default %(default)s)"
    )


def _load(path: Path) -> dict[str, Any]:
    from estimator.evaluation.metrics_file import read_metrics

    doc = read_metrics(path)
    if not all("moments" in e for e in doc["per_episode"]):
        raise ValueError(f"{doc['_file']}: no episode moments; evaluate again with this version")
    return doc


def _moments(doc: dict[str, Any], row: dict[str, Any]) -> Any:
    from estimator.evaluation.bootstrap import EpisodeMoments

    try:
        return EpisodeMoments.from_dict(row["moments"])
    except ValueError as e:
        raise ValueError(f"{doc['_file']}: episode {row.get('episode_id')}: {e}") from None


def _fmt(v: float) -> str:
    return "   n/a" if not math.isfinite(v) else f"{v:+6.3f}"


def _run(args: argparse.Namespace) -> int:
    from estimator.evaluation.bootstrap import MIN_EPISODES, paired_difference
    from estimator.signal_metrics import json_floats

    try:
        a, b = _load(args.a), _load(args.b)
        ids_a = [e["episode_id"] for e in a["per_episode"]]
        ids_b = {e["episode_id"]: e for e in b["per_episode"]}
        missing = [i for i in ids_a if i not in ids_b]
        if missing or len(ids_b) != len(ids_a):
            raise ValueError(
                f"{a['_file']} and {b['_file']} score other episodes "
                f"(only in one of them: {sorted(set(ids_a) ^ set(ids_b))[:4]})"
            )
        results: dict[str, Any] = {}
        for group in GROUPS:
            rows = [e for e in a["per_episode"] if group == "all" or e.get("task") == group]
            if not rows:
                continue
            ma = [_moments(a, e) for e in rows]
            mb = [_moments(b, ids_b[e["episode_id"]]) for e in rows]
            results[group] = paired_difference(ma, mb, args.resamples, args.seed)
    except ValueError as e:
        print(f"estimator compare: {e}", file=sys.stderr)
        return EXIT_USAGE
    name_a, name_b = a.get("estimator", "A"), b.get("estimator", "B")
    print(f"A = {name_a} ({a['_file']}), B = {name_b} ({b['_file']})")
    print(f"pooled PCC, A - B with its 95 % episode-bootstrap interval, {args.resamples} resamples")
    doc: dict[str, Any] = {"a": a["_file"], "b": b["_file"], "resamples": args.resamples}
    for group, r in results.items():
        boot = r.episodes >= MIN_EPISODES
        print(f"{group} ({r.episodes} episodes)")
        print("      PCC A   PCC B   A - B   interval          A ahead")
        for c, comp in enumerate(COMPONENTS):
            lo, hi = r.interval[c]
            spread = f"[{_fmt(lo)}, {_fmt(hi)}]  {100 * r.share_a_better[c]:5.1f} %"
            print(
                f"  {comp}  {_fmt(r.pcc_a[c])}  {_fmt(r.pcc_b[c])}  {_fmt(r.difference[c])}"
                f"  {spread if boot else _NA_SPREAD}"
            )
        doc[group] = {
            "episodes": r.episodes,
            "pcc_a": json_floats(r.pcc_a),
            "pcc_b": json_floats(r.pcc_b),
            "difference": json_floats(r.difference),
            "interval95": [json_floats(row) for row in r.interval] if boot else None,
            "share_a_better": json_floats(r.share_a_better) if boot else None,
        }
        if not boot:
            note = (
                f"{r.episodes} episode(s): too few for an episode bootstrap (it needs at least "
                f"{MIN_EPISODES} to resample), so no interval and no share"
            )
            print(f"  note: {note}")
            doc[group]["note"] = note
    print(json.dumps(doc))
    return EXIT_OK


register_command(
    "compare", _add_args, _run, "is A's pooled PCC above B's? episode bootstrap of two evaluations"
)

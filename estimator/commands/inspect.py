"""`estimator inspect DATA --out DIR`: print a dataset's statistics, draw its video inputs.

Writes DIR/stats.json (the printed statistics) and DIR/preprocessing.png (per task, the
regions of interest of raw, mean-normalized and space-time frames at a few instants of the
task's first episode, like the paper's fig. 4). Exit code 2, with a message naming the file,
for a missing or empty directory, a corrupt or foreign episode file, damaged frames, a missing
camera, or an --out that cannot be made (checked first).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tqdm import tqdm

from estimator.checks import path_arg
from estimator.cli import EXIT_OK, EXIT_USAGE, positive_int, register_command

#: Files written into --out.
FIGURE_NAME = "preprocessing.png"
STATS_NAME = "stats.json"


def _camera(text: str) -> int | str:
    return int(text) if text.isdigit() else text


def _add_args(p: argparse.ArgumentParser) -> None:
    from estimator.preprocessing import PAPER_K

    p.add_argument("data", metavar="DATA", type=Path, help="directory of episode files (*.h5)")
    p.add_argument(
        "--out",
        required=True,
        type=path_arg,
        metavar="DIR",
        help="where to write the figure and stats",
    )
    p.add_argument(
        "--camera",
        type=_camera,
        default=0,
        metavar="K",
        help="camera shown in the figure: index or name (default %(default)s)",
    )
    p.add_argument(
        "--k",
        type=positive_int,
        default=PAPER_K,
        help="spacing of the space-time channels [frames] (default %(default)s, the paper's)",
    )
    p.add_argument(
        "--instants",
        type=positive_int,
        default=4,
        metavar="N",
        help="instants per task shown in the figure (default %(default)s)",
    )


def _fail(message: str) -> int:
    print(f"estimator inspect: {message}", file=sys.stderr)
    return EXIT_USAGE


def _run(args: argparse.Namespace) -> int:
    from estimator.analysis import inspection
    from estimator.checks import out_dir_problem
    from estimator.data.episode_file import EPISODE_SUFFIXES, list_episodes, read_episode
    from estimator.exceptions import DatasetError
    from estimator.preprocessing import PreprocessConfig

    why = out_dir_problem(args.out)
    if why is not None:  # before reading every frame of the first episode of each task
        return _fail(f"--out {args.out}: {why}")
    try:
        paths = list_episodes(args.data)
        if not paths:
            patterns = ", ".join(f"*{s}" for s in EPISODE_SUFFIXES)
            return _fail(f"{args.data}: no episode files ({patterns})")
        episodes = [
            read_episode(p)
            for p in tqdm(paths, desc="reading", unit="episode", delay=inspection.PROGRESS_DELAY_S)
        ]
        stats = inspection.dataset_stats(args.data, episodes)
        config = PreprocessConfig(k=args.k)
        shown: dict[str, inspection.TaskPanels] = {}
        for task in stats.tasks:
            ep = next(e for e in episodes if e.meta.task == task)
            cam = ep.camera_index(args.camera)
            instants = inspection.pick_instants(ep.n_samples, args.k, args.instants)
            panels = inspection.episode_panels(ep, cam, instants, config, progress=True)
            shown[task] = inspection.TaskPanels(ep, cam, panels)
    except DatasetError as e:
        return _fail(str(e))
    except KeyError as e:  # no such camera; the message names the file
        return _fail(str(e.args[0]) if e.args else "unknown camera")

    try:
        args.out.mkdir(parents=True, exist_ok=True)
        stats_path = args.out / STATS_NAME
        stats_path.write_text(
            json.dumps(stats.to_dict(), indent=2, ensure_ascii=False) + "\n", encoding="utf-8"
        )
        figure_path = args.out / FIGURE_NAME
        inspection.render_figure(shown, figure_path, args.k)
    except OSError as e:
        return _fail(f"{args.out}: cannot write ({e})")
    print(stats.format())
    print(f"\nwrote {figure_path} and {stats_path}")
    for task, tp in shown.items():
        ts = ", ".join(str(p.t) for p in tp.panels)
        print(f"figure: {task} = episode {tp.episode.meta.episode_id}, samples {ts}")
    return EXIT_OK


register_command(
    "inspect",
    _add_args,
    _run,
    "print a dataset's statistics and draw its preprocessed frames (paper fig. 4)",
)

"""Train/test splits of episode files, by whole episode (never by frame)."""

from __future__ import annotations

import random
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import NamedTuple

from estimator.data.episode_file import PathLike, episode_info

# -- splitting ------------------------------------------------------------------------------


class Split(NamedTuple):
    """Episode files for training and for testing (disjoint)."""

    train: tuple[Path, ...]
    test: tuple[Path, ...]


def split_by_episode(
    paths: Sequence[PathLike],
    test_fraction: float = 0.25,
    *,
    test: Iterable[str | PathLike] | None = None,
    seed: int = 0,
    stratify: bool = True,
) -> Split:
    """Split episodes, never frames, into train and test.

    Args:
        paths: Episode files.
        test_fraction: Share of episodes for testing (per task if `stratify`); each task
            with at least two episodes gets at least one test episode when > 0, and keeps at
            least one training episode.
        test: Explicit test episodes instead: episode ids, file names, stems or paths.
        seed: Seed of the shuffle (the split is deterministic for a seed).
        stratify: Split each task separately, so push and pull are both in train and test.

    Raises:
        ValueError: Unknown explicit test episodes, duplicate paths, or a bad fraction.
        DatasetError: A file is corrupt or foreign.
    """
    ps = sorted(Path(p) for p in paths)
    if len(set(ps)) != len(ps):
        raise ValueError("split_by_episode: the same episode file is listed twice")
    infos = [episode_info(p) for p in ps]
    first_of: dict[str, Path] = {}
    for info in infos:  # a copy under another name would sit on both sides of the split
        other = first_of.setdefault(info.meta.episode_id, info.path)
        if other != info.path:
            raise ValueError(
                f"{other} and {info.path} are the same episode {info.meta.episode_id!r} "
                "(episode ids must be unique in a dataset: a copy, or two recordings merged?)"
            )
    if test is not None:
        # each wanted name with the forms it may match: as given, and as a resolved path
        wanted = {str(t): {str(t), str(Path(t).resolve())} for t in test}
        chosen: set[Path] = set()
        for info in infos:
            keys = {info.meta.episode_id, info.path.name, info.path.stem, str(info.path)}
            keys.add(str(info.path.resolve()))
            for name in [n for n, forms in wanted.items() if forms & keys]:
                chosen.add(info.path)
                del wanted[name]
        if wanted:
            raise ValueError(f"unknown test episodes {sorted(wanted)} (ids, file names or paths)")
        return Split(tuple(p for p in ps if p not in chosen), tuple(p for p in ps if p in chosen))
    if not 0.0 <= test_fraction < 1.0:
        raise ValueError(f"test_fraction must lie in [0, 1), got {test_fraction}")
    groups: dict[str, list[Path]] = {}
    for info in infos:
        groups.setdefault(info.meta.task if stratify else "", []).append(info.path)
    rng = random.Random(seed)
    test_set: set[Path] = set()
    for key in sorted(groups):
        members = groups[key]
        rng.shuffle(members)
        n_test = round(test_fraction * len(members))
        if test_fraction > 0 and len(members) >= 2:
            n_test = min(max(n_test, 1), len(members) - 1)
        test_set.update(members[:n_test])
    return Split(tuple(p for p in ps if p not in test_set), tuple(p for p in ps if p in test_set))

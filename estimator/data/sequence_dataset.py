"""`SequenceDataset`: windows of T consecutive steps of episodes, loaded a few at a time."""

from __future__ import annotations

import random
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from estimator.data.episode_file import PathLike, episode_info, read_episode
from estimator.normalization import Normalizer
from estimator.preprocessing.pipeline import (
    PreprocessConfig,
    RealtimePreprocessor,
    preprocess_offline,
)

# -- training windows -----------------------------------------------------------------------

#: The paper's LSTM window [steps].
PAPER_WINDOW = 64

EpisodeArrays = Mapping[str, npt.NDArray[Any]]


class EpisodeSource(NamedTuple):
    """One episode for `SequenceDataset`: its length and how to load its arrays."""

    n_samples: int
    load: Callable[[], EpisodeArrays]  # -> name -> (n_samples, ...) arrays
    name: str = ""


def load_episode_arrays(
    path: PathLike,
    normalizer: Normalizer | None = None,
    camera: int | str | None = None,
    preprocess: PreprocessConfig | None = None,
    realtime: bool = False,
) -> dict[str, npt.NDArray[Any]]:
    """An episode's training arrays: float32, per step.

    Keys: ``x_tool`` (N, 8) and ``wrench`` (N, 6), normalized if `normalizer` is given,
    ``wrench_phys`` (N, 6) [N, N m]; with `camera` and `preprocess`, ``frames`` (N, 3, S, S):
    offline space-time frames (the paper's training data) or, with `realtime`, the causal
    ones the running estimator will see.
    """
    ep = read_episode(path)
    x_tool, wrench = ep.x_tool, ep.wrench
    if normalizer is not None:
        x_tool, wrench = normalizer.normalize_tool(x_tool), normalizer.normalize_wrench(wrench)
    out: dict[str, npt.NDArray[Any]] = {
        "x_tool": x_tool.astype(np.float32),
        "wrench": wrench.astype(np.float32),
        "wrench_phys": ep.wrench.astype(np.float32),
    }
    if camera is not None:
        cfg = preprocess or PreprocessConfig()
        with ep.open_frames(camera) as ds:
            if realtime:
                pre = RealtimePreprocessor(cfg)
                frames = np.empty((ep.n_samples, *cfg.output_shape), np.float32)
                for t in range(ep.n_samples):
                    frames[t] = pre.process(ds[t])
            else:
                frames = preprocess_offline(ds, cfg)
        out["frames"] = frames
    return out


def window_starts(n_samples: int, window: int, stride: int = 1) -> range:
    """Start indices of the windows of `window` steps inside an episode of `n_samples`."""
    return range(0, max(0, n_samples - window + 1), stride)


class SequenceDataset:
    """Windows of `window` consecutive steps, never crossing an episode boundary.

    Item i is a dict name -> (window, ...) array. Episodes shorter than `window` give no
    window. Episodes are loaded on demand; `iter_batches` keeps at most
    `episodes_in_memory` loaded at once.

    Args:
        sources: The episodes.
        window: Steps per window T (paper: 64).
        stride: Steps between the starts of consecutive windows.
        cache_episodes: Episodes kept loaded for random access (`__getitem__`).
    """

    def __init__(
        self,
        sources: Sequence[EpisodeSource],
        window: int = PAPER_WINDOW,
        stride: int = 1,
        cache_episodes: int = 1,
    ) -> None:
        if window < 1 or stride < 1 or cache_episodes < 1:
            raise ValueError(
                f"window, stride, cache_episodes must be >= 1, got "
                f"{window}, {stride}, {cache_episodes}"
            )
        self.sources = list(sources)
        self.window = window
        self.stride = stride
        self._starts = [window_starts(s.n_samples, window, stride) for s in self.sources]
        self._offsets = np.cumsum([0] + [len(r) for r in self._starts])
        self._cache: OrderedDict[int, EpisodeArrays] = OrderedDict()
        self._cache_size = cache_episodes

    @classmethod
    def from_arrays(
        cls, episodes: Sequence[EpisodeArrays], window: int = PAPER_WINDOW, stride: int = 1
    ) -> SequenceDataset:
        """Over in-memory episodes (e.g. CNN features per step)."""
        sources = []
        for i, arrays in enumerate(episodes):
            lengths = {len(v) for v in arrays.values()}
            if len(lengths) != 1:
                raise ValueError(f"episode {i}: arrays of different lengths {sorted(lengths)}")
            sources.append(EpisodeSource(lengths.pop(), _returns(arrays), f"episode {i}"))
        return cls(sources, window, stride, cache_episodes=max(1, len(sources)))

    @classmethod
    def from_files(
        cls,
        paths: Sequence[PathLike],
        normalizer: Normalizer | None = None,
        window: int = PAPER_WINDOW,
        stride: int = 1,
        camera: int | str | None = None,
        preprocess: PreprocessConfig | None = None,
        realtime: bool = False,
    ) -> SequenceDataset:
        """Over episode files, loaded with `load_episode_arrays` when needed."""
        sources = []
        for p in paths:
            info = episode_info(p)

            def load(p: PathLike = p) -> EpisodeArrays:
                return load_episode_arrays(p, normalizer, camera, preprocess, realtime)

            sources.append(EpisodeSource(info.n_samples, load, str(p)))
        return cls(sources, window, stride)

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def window_index(self, i: int) -> tuple[int, int]:
        """(episode, start step) of window i."""
        if not 0 <= i < len(self):
            raise IndexError(f"window {i} out of range (0..{len(self) - 1})")
        e = int(np.searchsorted(self._offsets, i, side="right")) - 1
        return e, self._starts[e][i - int(self._offsets[e])]

    def _episode(self, e: int) -> EpisodeArrays:
        if e in self._cache:
            self._cache.move_to_end(e)
            return self._cache[e]
        arrays = self.sources[e].load()
        self._cache[e] = arrays
        while len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return arrays

    def __getitem__(self, i: int) -> dict[str, npt.NDArray[Any]]:
        e, s = self.window_index(i)
        return {k: v[s : s + self.window] for k, v in self._episode(e).items()}

    def iter_batches(
        self,
        batch_size: int,
        *,
        shuffle: bool = True,
        seed: int = 0,
        episodes_in_memory: int = 4,
        drop_last: bool = False,
    ) -> Iterator[dict[str, npt.NDArray[Any]]]:
        """Batches name -> (B, window, ...), one pass over all windows.

        With `shuffle`, episodes are visited in random order, `episodes_in_memory` at a time,
        and windows are shuffled among the loaded ones (a batch mixes episodes).
        """
        if batch_size < 1 or episodes_in_memory < 1:
            raise ValueError("batch_size and episodes_in_memory must be >= 1")
        rng = random.Random(seed)
        order = [e for e in range(len(self.sources)) if len(self._starts[e])]
        if shuffle:
            rng.shuffle(order)
        pending: list[dict[str, npt.NDArray[Any]]] = []
        for b in range(0, len(order), episodes_in_memory):
            block = {e: self.sources[e].load() for e in order[b : b + episodes_in_memory]}
            items = [(e, s) for e in block for s in self._starts[e]]
            if shuffle:
                rng.shuffle(items)
            for e, s in items:
                pending.append({k: v[s : s + self.window] for k, v in block[e].items()})
                if len(pending) == batch_size:
                    yield _collate(pending)
                    pending = []
            # windows still pending are views into this block: copy them before freeing it
            pending = [{k: v.copy() for k, v in w.items()} for w in pending]
        if pending and not drop_last:
            yield _collate(pending)


def _returns(arrays: EpisodeArrays) -> Callable[[], EpisodeArrays]:
    return lambda: arrays


def _collate(windows: list[dict[str, npt.NDArray[Any]]]) -> dict[str, npt.NDArray[Any]]:
    return {k: np.stack([w[k] for w in windows]) for k in windows[0]}

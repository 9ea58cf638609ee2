"""Episode datasets: one HDF5 file per episode, written atomically, read lazily.

The schema is written down in docs/dataset.md. In short, per file: ``frames/cam{i}`` uint8
(N, H, W, 3), chunked one frame per chunk and compressed; ``x_tool`` (N, 8), ``q`` (N, nq),
``dq`` and ``tau`` (N, nv), ``wrench`` (N, 6) true wrench in the sensor frame, ``sim_time_s``
and ``wall_time_s`` (N,); root attributes name the schema and version, the task, episode id,
seed, resolved scenario (TOML text), software versions (JSON text), fps and camera names.

- `EpisodeWriter` appends samples to ``<path>.tmp`` and renames it to `path` only when closed
  without error, so a crash never leaves a file that looks complete.
- `read_episode`, `list_episodes` refuse corrupt and foreign files with `DatasetError` naming
  the file; so does reading frames (`Episode.open_frames`) from a damaged chunk.
- `split_by_episode` splits whole episodes (never frames) into train and test.
- `SequenceDataset` serves windows of T consecutive steps (T = 64 in the paper) as numpy arrays,
  loading a few episodes at a time.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import platform
import random
import tomllib
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple

import h5py
import numpy as np
import numpy.typing as npt

from estimator.exceptions import DatasetError
from estimator.normalization import Normalizer
from estimator.observation import TOOL_DIM, WRENCH_COMPONENTS, Observation
from estimator.preprocessing.pipeline import (
    PreprocessConfig,
    RealtimePreprocessor,
    preprocess_offline,
)

FloatArray = npt.NDArray[np.float64]
ImageArray = npt.NDArray[np.uint8]
PathLike = str | os.PathLike[str]

SCHEMA = "haptic-rcnn-teleop/episode"
SCHEMA_VERSION = 1
#: Tasks of the paper's dataset.
TASKS = ("push", "pull")
#: File name endings `list_episodes` reads (``*.tmp`` leftovers of crashed writers are not).
EPISODE_SUFFIXES = (".h5", ".hdf5")
#: The paper's LSTM window [steps].
PAPER_WINDOW = 64

_SERIES_UNITS = {
    "x_tool": "m,m,m,1,1,1,rad,1",
    "q": "rad",
    "dq": "rad/s",
    "tau": "N m",
    "wrench": "N,N,N,N m,N m,N m",
    "sim_time_s": "s",
    "wall_time_s": "s",
}
_SERIES_COLUMNS = {
    "x_tool": ("Px", "Py", "Pz", "Lx", "Ly", "Lz", "theta", "s"),
    "wrench": WRENCH_COMPONENTS,
}
_DEFAULT_PACKAGES = (
    "haptic-rcnn-teleop",
    "numpy",
    "mujoco",
    "pin",
    "opencv-python-headless",
    "h5py",
    "torch",
)


#: The comment line of a recorded episode's `scenario_toml` that holds its randomized draw as
#: JSON (`teleop record` writes it; docs/dataset.md).
DRAW_PREFIX = "# draw: "


def stored_draw(scenario_toml: str) -> dict[str, Any] | None:
    """The draw recorded in a scenario's `DRAW_PREFIX` line, None without one.

    Raises:
        ValueError: The line's JSON is damaged or not an object.
    """
    for line in scenario_toml.splitlines():
        if line.startswith(DRAW_PREFIX):
            draw = json.loads(line[len(DRAW_PREFIX) :])
            if not isinstance(draw, dict):
                raise ValueError("the draw line is not a JSON object")
            return draw
    return None


#: The tissue look of episodes recorded before `tissue.texture` existed (recipes v1-v3).
PRE_V4_TEXTURE = "blotch"


def tissue_texture(scenario_toml: str) -> str | None:
    """The `tissue.texture` an episode's frames were drawn with, from its stored scenario:
    `PRE_V4_TEXTURE` for a scenario written before the key existed (every recorded scenario
    has every default written out), None for one without a tissue table (or no scenario)."""
    try:
        tissue = tomllib.loads(scenario_toml).get("tissue")
    except tomllib.TOMLDecodeError:
        return None
    if not isinstance(tissue, dict):
        return None
    return str(tissue.get("texture", PRE_V4_TEXTURE))


def texture_mismatch(trained: Sequence[str], shown: Iterable[str | None]) -> str | None:
    """Why a video model that learned from frames of the tissue looks `trained` is not judged
    on its own terms when shown `shown`, or None (also when `trained` is unknown, empty)."""
    seen = sorted({t for t in shown if t is not None} - set(trained))
    if not trained or not seen:
        return None
    return (
        f"the model learned from frames with tissue.texture {', '.join(map(repr, trained))} "
        f"and is shown {', '.join(map(repr, seen))}: its estimates include that mismatch (record "
        "and train on that look, or set tissue.texture to the model's)"
    )


def software_versions(packages: Iterable[str] = _DEFAULT_PACKAGES) -> dict[str, str]:
    """Python and package versions, for the ``software_versions`` attribute."""
    out = {"python": platform.python_version()}
    for name in packages:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


@dataclass(frozen=True)
class EpisodeMeta:
    """What an episode file says about itself (its root attributes).

    Attributes:
        task: "push" or "pull" (TASKS).
        episode_id: Unique name of the episode within a dataset.
        seed: Seed of the randomized scenario that produced it.
        fps: Camera rate, one sample per camera frame [Hz].
        camera_names: Names of the cameras, in the order of ``frames/cam{i}``.
        scenario_toml: The resolved scenario, as TOML text.
        software_versions: Package -> version (see `software_versions`).
    """

    task: str
    episode_id: str
    seed: int
    fps: float
    camera_names: tuple[str, ...]
    scenario_toml: str = ""
    software_versions: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"task must be one of {TASKS}, got {self.task!r}")
        if not isinstance(self.episode_id, str) or not self.episode_id:
            raise ValueError(f"episode_id must be a non-empty string, got {self.episode_id!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer):
            raise ValueError(f"seed must be an integer, got {self.seed!r}")
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps must be > 0, got {self.fps!r}")
        names = tuple(self.camera_names)
        if not names or len(set(names)) != len(names) or not all(names):
            raise ValueError(f"camera_names must be unique non-empty names, got {names!r}")


class EpisodeInfo(NamedTuple):
    """An episode file's metadata and length, read without loading any array."""

    path: Path
    meta: EpisodeMeta
    n_samples: int
    frame_shapes: tuple[tuple[int, int, int], ...] = ()  # (H, W, 3) per camera


def temporary_path(path: str | os.PathLike[str]) -> Path:
    """Where `EpisodeWriter` writes the episode `path` until it is complete (``<path>.tmp``)."""
    p = Path(path)
    return p.with_name(p.name + ".tmp")


class EpisodeWriter:
    """Writes one episode, atomically.

    Samples go to ``<path>.tmp``; `close()` (or leaving the ``with`` block normally) writes
    the time series and attributes and renames the file to `path`. Leaving the block with
    an exception, or `abort()`, deletes the temporary file: no partial episode remains.

    Args:
        path: Final file name (``.h5``).
        meta: The episode's metadata.
        compression: Frame compression, "lzf" (fast) or "gzip".
        compression_level: gzip level 0..9 (ignored for lzf).
        overwrite: Replace an existing `path`; otherwise FileExistsError.
    """

    def __init__(
        self,
        path: PathLike,
        meta: EpisodeMeta,
        compression: str = "lzf",
        compression_level: int = 4,
        overwrite: bool = False,
    ) -> None:
        if compression not in ("lzf", "gzip"):
            raise ValueError(f"compression must be 'lzf' or 'gzip', got {compression!r}")
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise FileExistsError(f"{self.path} exists (pass overwrite=True to replace it)")
        self.meta = meta
        self._compression = compression
        self._level = compression_level if compression == "gzip" else None
        self._tmp = temporary_path(self.path)
        try:
            self._file: h5py.File | None = h5py.File(self._tmp, "w")
        except BaseException:  # Ctrl-C or SIGTERM as it opens: no .tmp is left either
            self._tmp.unlink(missing_ok=True)
            raise
        self._frames: list[Any] = []  # h5py datasets, one per camera
        self._frame_shapes: list[tuple[int, ...]] = []
        self._series: dict[str, list[FloatArray]] = {k: [] for k in _SERIES_UNITS}
        self._n = 0

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    @property
    def n_samples(self) -> int:
        """Samples appended so far."""
        return self._n

    def append(
        self,
        frames: Sequence[ImageArray],
        x_tool: npt.ArrayLike,
        q: npt.ArrayLike,
        dq: npt.ArrayLike,
        tau: npt.ArrayLike,
        wrench: npt.ArrayLike,
        sim_time_s: float,
        wall_time_s: float,
    ) -> None:
        """Append one sample.

        Args:
            frames: One uint8 (H, W, 3) RGB image per camera, in `meta.camera_names` order.
            x_tool: Tool vector [P (m), Lambda, theta (rad), s], (8,).
            q: Joint positions [rad], (nq,).
            dq: Joint velocities [rad/s], (nv,).
            tau: Applied joint torques [N m], (nv,).
            wrench: True wrench [N, N m] in the sensor frame, (6,).
            sim_time_s: Simulated time [s], non-decreasing.
            wall_time_s: Measured wall-clock time [s].
        """
        if self._file is None:
            raise ValueError(f"{self.path}: writer is closed")
        n_cam = len(self.meta.camera_names)
        if len(frames) != n_cam:
            raise ValueError(
                f"expected {n_cam} frames ({self.meta.camera_names}), got {len(frames)}"
            )
        imgs = [np.asarray(f) for f in frames]
        for i, img in enumerate(imgs):
            if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
                raise ValueError(
                    f"frame of camera {i} must be uint8 (H, W, 3), got {img.dtype} {img.shape}"
                )
            if self._frame_shapes and img.shape != self._frame_shapes[i]:
                raise ValueError(
                    f"frame of camera {i} is {img.shape}, earlier {self._frame_shapes[i]}"
                )
        series = {
            "x_tool": _vector(x_tool, "x_tool", TOOL_DIM),
            "q": _vector(q, "q"),
            "dq": _vector(dq, "dq"),
            "tau": _vector(tau, "tau"),
            "wrench": _vector(wrench, "wrench", len(WRENCH_COMPONENTS)),
            "sim_time_s": _vector([sim_time_s], "sim_time_s", 1),
            "wall_time_s": _vector([wall_time_s], "wall_time_s", 1),
        }
        if series["dq"].shape != series["tau"].shape:
            raise ValueError(f"dq {series['dq'].shape} and tau {series['tau'].shape} differ")
        if self._n:
            for name, v in series.items():
                if v.shape != self._series[name][0].shape:
                    raise ValueError(
                        f"{name} has shape {v.shape}, earlier {self._series[name][0].shape}"
                    )
            if series["sim_time_s"][0] < self._series["sim_time_s"][-1][0]:
                raise ValueError(
                    f"sim_time_s went back from {self._series['sim_time_s'][-1][0]} "
                    f"to {series['sim_time_s'][0]}"
                )
        else:
            self._create_frame_datasets(imgs)
        for ds, img in zip(self._frames, imgs, strict=True):
            if ds.shape[0] <= self._n:
                ds.resize(ds.shape[0] + 64, axis=0)  # grow in blocks; trimmed at close
            ds[self._n] = img
        for name, v in series.items():
            self._series[name].append(v)
        self._n += 1

    def append_observation(self, obs: Observation) -> None:
        """Append an estimator `Observation` (its true wrench is the logged wrench)."""
        self.append(
            obs.frames,
            obs.x_tool,
            obs.q,
            obs.dq,
            obs.tau,
            obs.true_wrench,
            obs.sim_time_s,
            obs.wall_time_s,
        )

    def _create_frame_datasets(self, imgs: list[ImageArray]) -> None:
        assert self._file is not None
        group = self._file.create_group("frames")
        for i, (name, img) in enumerate(zip(self.meta.camera_names, imgs, strict=True)):
            ds = group.create_dataset(
                f"cam{i}",
                shape=(0, *img.shape),
                maxshape=(None, *img.shape),
                dtype=np.uint8,
                chunks=(1, *img.shape),
                compression=self._compression,
                compression_opts=self._level,
            )
            ds.attrs["name"] = name
            self._frames.append(ds)
            self._frame_shapes.append(img.shape)

    def close(self) -> None:
        """Finish the file and move it to `path`. An episode needs at least one sample."""
        f = self._file
        if f is None:
            return
        if self._n == 0:
            self.abort()
            raise ValueError(f"{self.path}: no samples appended; nothing written")
        try:
            for ds in self._frames:
                ds.resize(self._n, axis=0)
            for name, values in self._series.items():
                arr = np.stack(values)
                if name.endswith("_s"):
                    arr = arr[:, 0]
                ds = f.create_dataset(name, data=arr)
                ds.attrs["units"] = _SERIES_UNITS[name]
                if name in _SERIES_COLUMNS:
                    ds.attrs["columns"] = list(_SERIES_COLUMNS[name])
            m = self.meta
            f.attrs["schema"] = SCHEMA
            f.attrs["schema_version"] = SCHEMA_VERSION
            f.attrs["task"] = m.task
            f.attrs["episode_id"] = m.episode_id
            f.attrs["seed"] = int(m.seed)
            f.attrs["fps"] = float(m.fps)
            f.attrs["camera_names"] = list(m.camera_names)
            f.attrs["scenario_toml"] = m.scenario_toml
            f.attrs["software_versions"] = json.dumps(dict(m.software_versions), sort_keys=True)
            f.attrs["n_samples"] = self._n
            f.close()
            self._file = None
            fd = os.open(self._tmp, os.O_RDONLY)
            try:
                os.fsync(fd)  # the data is on disk before the name says it is complete
            finally:
                os.close(fd)
            os.replace(self._tmp, self.path)
        except BaseException:
            self.abort()
            raise

    def abort(self) -> None:
        """Drop the episode: close and delete the temporary file."""
        if self._file is not None:
            with contextlib.suppress(Exception):
                self._file.close()
            self._file = None
        with contextlib.suppress(FileNotFoundError):
            self._tmp.unlink()


def _vector(value: npt.ArrayLike, name: str, size: int | None = None) -> FloatArray:
    v = np.asarray(value, np.float64)
    if v.ndim != 1 or (size is not None and v.shape[0] != size):
        want = f"({size},)" if size is not None else "1-D"
        raise ValueError(f"{name} must be {want}, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} contains NaN or inf: {v}")
    return v


# -- reading --------------------------------------------------------------------------------


def _text(attrs: Any, key: str, path: Path) -> str:
    if key not in attrs:
        raise DatasetError(f"{path}: attribute {key!r} is missing")
    v = attrs[key]
    if isinstance(v, bytes):
        return v.decode()
    if not isinstance(v, str):
        raise DatasetError(f"{path}: attribute {key!r} must be text, got {type(v).__name__}")
    return v


def _open(path: Path) -> h5py.File:
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"{path}: not a readable HDF5 file ({e})") from None


def _check(f: h5py.File, path: Path) -> EpisodeInfo:
    """Validate the file's schema, attributes and shapes; DatasetError names what is wrong."""
    schema = f.attrs.get("schema")
    if isinstance(schema, bytes):
        schema = schema.decode()
    if schema != SCHEMA:
        raise DatasetError(
            f"{path}: not an episode file of this project (schema {schema!r}, expected {SCHEMA!r})"
        )
    ver = f.attrs.get("schema_version")
    if ver != SCHEMA_VERSION:
        raise DatasetError(
            f"{path}: episode schema version {ver!r} is not supported (this code reads "
            f"{SCHEMA_VERSION})"
        )
    try:
        names = tuple(
            n.decode() if isinstance(n, bytes) else str(n) for n in f.attrs["camera_names"]
        )
        versions = json.loads(_text(f.attrs, "software_versions", path))
        meta = EpisodeMeta(
            task=_text(f.attrs, "task", path),
            episode_id=_text(f.attrs, "episode_id", path),
            seed=int(f.attrs["seed"]),
            fps=float(f.attrs["fps"]),
            camera_names=names,
            scenario_toml=_text(f.attrs, "scenario_toml", path),
            software_versions=versions,
        )
        n = int(f.attrs["n_samples"])
    except KeyError as e:
        raise DatasetError(f"{path}: attribute {e} is missing") from None
    except (ValueError, TypeError) as e:  # JSONDecodeError is a ValueError
        raise DatasetError(f"{path}: malformed attributes ({e})") from None
    if n < 1:  # the writer refuses to close an episode without samples
        raise DatasetError(f"{path}: n_samples is {n}: an episode has at least one sample")
    expected: dict[str, tuple[int | None, ...]] = {
        "x_tool": (n, TOOL_DIM),
        "q": (n, None),
        "dq": (n, None),
        "tau": (n, None),
        "wrench": (n, len(WRENCH_COMPONENTS)),
        "sim_time_s": (n,),
        "wall_time_s": (n,),
    }
    expected.update({f"frames/cam{i}": (n, None, None, 3) for i in range(len(names))})
    for key, shape in expected.items():
        ds = f.get(key)
        if not isinstance(ds, h5py.Dataset):
            raise DatasetError(f"{path}: dataset {key!r} is missing")
        if len(ds.shape) != len(shape) or any(
            s is not None and d != s for d, s in zip(ds.shape, shape, strict=True)
        ):
            raise DatasetError(f"{path}: dataset {key!r} has shape {ds.shape}, expected {shape}")
    if f["dq"].shape != f["tau"].shape:
        raise DatasetError(f"{path}: dq {f['dq'].shape} and tau {f['tau'].shape} differ")
    for i in range(len(names)):
        if f[f"frames/cam{i}"].dtype != np.uint8:
            raise DatasetError(f"{path}: frames/cam{i} is {f[f'frames/cam{i}'].dtype}, not uint8")
    shapes = tuple(
        (int(h), int(w), int(c))
        for h, w, c in (f[f"frames/cam{i}"].shape[1:] for i in range(len(names)))
    )
    return EpisodeInfo(path, meta, n, shapes)


def episode_info(path: PathLike) -> EpisodeInfo:
    """Validate an episode file and return its metadata and length (no arrays are loaded)."""
    p = Path(path)
    with _open(p) as f:
        try:
            return _check(f, p)
        except DatasetError:
            raise
        except Exception as e:  # a damaged file can fail anywhere inside h5py
            raise DatasetError(f"{p}: damaged episode file ({type(e).__name__}: {e})") from None


@dataclass(frozen=True)
class Episode:
    """One episode: time series in memory, frames read from the file on demand.

    Attributes:
        path: The file.
        meta: Its metadata.
        x_tool: Tool vectors, (N, 8).
        q: Joint positions [rad], (N, nq).
        dq: Joint velocities [rad/s], (N, nv).
        tau: Applied joint torques [N m], (N, nv).
        wrench: True wrench [N, N m] in the sensor frame, (N, 6).
        sim_time_s: Simulated time [s], (N,).
        wall_time_s: Measured wall-clock time [s], (N,).
        frame_shapes: (H, W, 3) per camera.
    """

    path: Path
    meta: EpisodeMeta
    x_tool: FloatArray
    q: FloatArray
    dq: FloatArray
    tau: FloatArray
    wrench: FloatArray
    sim_time_s: FloatArray
    wall_time_s: FloatArray
    frame_shapes: tuple[tuple[int, int, int], ...]

    @property
    def n_samples(self) -> int:
        """Number of samples N."""
        return int(self.sim_time_s.shape[0])

    def camera_index(self, camera: int | str) -> int:
        """Index of a camera given by index or name."""
        names = self.meta.camera_names
        if isinstance(camera, str):
            if camera not in names:
                raise KeyError(f"{self.path}: no camera {camera!r} (cameras: {names})")
            return names.index(camera)
        if not 0 <= camera < len(names):
            raise KeyError(f"{self.path}: no camera {camera} (it has {len(names)})")
        return camera

    @contextlib.contextmanager
    def open_frames(self, camera: int | str = 0) -> Iterator[FrameReader]:
        """One camera's frames, (N, H, W, 3) uint8, for lazy indexing (`FrameReader`)."""
        i = self.camera_index(camera)
        with _open(self.path) as f:
            yield FrameReader(f[f"frames/cam{i}"], self.path, camera)

    def read_frames(
        self, camera: int | str = 0, start: int = 0, stop: int | None = None
    ) -> ImageArray:
        """Frames start..stop of one camera, uint8 (n, H, W, 3), loaded into memory."""
        with self.open_frames(camera) as ds:
            return np.asarray(ds[start:stop], np.uint8)


class FrameReader:
    """One camera's frames in an open episode file, (N, H, W, 3) uint8, read on indexing.

    A damaged chunk fails only when it is decompressed, deep inside a training or an
    evaluation; reading through this class turns h5py's error into a `DatasetError` naming
    the file and the camera, which every reader of frames (`Episode.open_frames`) gets.
    """

    def __init__(self, dataset: h5py.Dataset, path: Path, camera: int | str) -> None:
        self._ds = dataset
        self.path = path
        self.camera = camera

    @property
    def dataset(self) -> h5py.Dataset:
        """The h5py dataset, for its storage layout (chunks, compression); reading through
        it bypasses the check above."""
        return self._ds

    @property
    def shape(self) -> tuple[int, ...]:
        """(N, H, W, 3)."""
        return tuple(self._ds.shape)

    @property
    def dtype(self) -> np.dtype[Any]:
        """uint8."""
        return np.dtype(self._ds.dtype)

    def __len__(self) -> int:
        return int(self._ds.shape[0])

    def __getitem__(self, index: Any) -> ImageArray:
        try:
            return np.asarray(self._ds[index])
        except OSError as e:  # e.g. "filter returned failure during read"
            raise DatasetError(
                f"{self.path}: damaged frames of camera {self.camera} ({e})"
            ) from None


def read_episode(path: PathLike) -> Episode:
    """Read an episode file's time series and metadata (frames stay on disk).

    Raises:
        DatasetError: The file is not readable HDF5, is of another schema or version, or its
            datasets are missing, inconsistent or not finite; the message names the file.
    """
    p = Path(path)
    with _open(p) as f:
        try:
            info = _check(f, p)
            arrays = {k: np.asarray(f[k][()], np.float64) for k in _SERIES_UNITS}
            bad = [k for k, a in arrays.items() if not np.all(np.isfinite(a))]
            if bad:  # appends refuse them: a file that has them was altered
                raise DatasetError(f"{p}: {', '.join(bad)} contain NaN or inf")
        except DatasetError:
            raise
        except Exception as e:
            raise DatasetError(f"{p}: damaged episode file ({type(e).__name__}: {e})") from None
    return Episode(
        path=p,
        meta=info.meta,
        x_tool=arrays["x_tool"],
        q=arrays["q"],
        dq=arrays["dq"],
        tau=arrays["tau"],
        wrench=arrays["wrench"],
        sim_time_s=arrays["sim_time_s"],
        wall_time_s=arrays["wall_time_s"],
        frame_shapes=info.frame_shapes,
    )


def list_episodes(directory: PathLike, task: str | None = None) -> list[Path]:
    """Episode files of a directory (``*.h5``, ``*.hdf5``), sorted, each one validated.

    ``*.tmp`` files (writers that crashed or are still writing) and other files are ignored.

    Args:
        directory: Where to look (not recursive).
        task: Keep only episodes of this task.

    Raises:
        DatasetError: A matching file is corrupt or foreign (the message names it).
    """
    d = Path(directory)
    if not d.is_dir():
        raise DatasetError(f"{d}: not a directory")
    out = []
    for p in sorted(d.iterdir()):
        if p.suffix not in EPISODE_SUFFIXES or not p.is_file():
            continue
        info = episode_info(p)
        if task is None or info.meta.task == task:
            out.append(p)
    return out


# -- frame sizes ----------------------------------------------------------------------------


def frame_size(info: EpisodeInfo, camera: int) -> tuple[int, int]:
    """(width, height) [px] of camera `camera`'s frames, from the dataset's shape (no frame
    is read); width first, as ``teleop record --camera-size`` takes it.

    Raises:
        DatasetError: The episode has no camera `camera`.
    """
    if not 0 <= camera < len(info.frame_shapes):
        raise DatasetError(f"{info.path}: no camera {camera} (cameras {info.meta.camera_names})")
    h, w, _ = info.frame_shapes[camera]
    return (w, h)


def parse_frame_size(value: Any) -> tuple[int, int] | None:
    """A model file's ``meta.frame_size`` [width, height] [px] (None when absent or malformed:
    models from before it was recorded)."""
    if isinstance(value, list | tuple) and len(value) == 2:
        if all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value):
            return (value[0], value[1])
    return None


def common_frame_size(infos: Sequence[EpisodeInfo], camera: int) -> tuple[int, int]:
    """The (width, height) [px] camera `camera` has in every episode of `infos`.

    A model learns from frames of one size; a folder that mixes sizes (recordings of another
    ``--camera-size`` merged in) would fail deep inside training or be learned as one.

    Raises:
        DatasetError: No episodes, an episode without that camera, or two sizes (the message
            names a file of each).
    """
    if not infos:
        raise DatasetError("no episodes to take the frame size from")
    first: dict[tuple[int, int], EpisodeInfo] = {}
    count: dict[tuple[int, int], int] = {}
    for info in infos:
        size = frame_size(info, camera)
        first.setdefault(size, info)
        count[size] = count.get(size, 0) + 1
    if len(first) > 1:
        (a, ia), (b, ib) = list(first.items())[:2]
        counts = ", ".join(f"{n} at {w}x{h}" for (w, h), n in count.items())
        raise DatasetError(
            f"episodes of camera {camera} have frames of different sizes: {ia.path} is "
            f"{a[0]}x{a[1]} and {ib.path} is {b[0]}x{b[1]} (width x height; {counts}); a "
            "model learns one size: keep each --camera-size in a folder of its own"
        )
    return next(iter(first))


def frame_size_mismatch(
    trained: Sequence[int] | None, shown: Iterable[tuple[int, int]]
) -> str | None:
    """Why a video model that learned from (width, height) [px] frames `trained` is not judged
    on its own terms when shown frames of the sizes `shown`, or None (also when `trained` is
    unknown: models trained before it was recorded).

    Not an error: the preprocessing resizes any frame to the model's input, so the estimates
    come, but the tissue and tool appear at another scale than the CNN learned.
    """
    if trained is None:
        return None
    t = (int(trained[0]), int(trained[1]))
    other = sorted({(int(w), int(h)) for w, h in shown} - {t})
    if not other:
        return None
    sizes = ", ".join(f"{w}x{h}" for w, h in other)
    return (
        f"the model learned from {t[0]}x{t[1]} frames and is shown {sizes} (width x height): "
        "its estimates include that mismatch (record with --camera-size "
        f"{t[0]}x{t[1]}, or train on this size)"
    )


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


# -- training windows -----------------------------------------------------------------------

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

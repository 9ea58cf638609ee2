"""The episode file format: one HDF5 file per episode, written atomically, read lazily.

The schema is written down in docs/dataset.md. In short, per file: ``frames/cam{i}`` uint8
(N, H, W, 3), chunked one frame per chunk and compressed; ``x_tool`` (N, 8), ``q`` (N, nq),
``dq`` and ``tau`` (N, nv), ``wrench`` (N, 6) true wrench in the sensor frame, ``sim_time_s``
and ``wall_time_s`` (N,); root attributes name the schema and version, the task, episode id,
seed, resolved scenario (TOML text), software versions (JSON text), fps and camera names.

- `EpisodeWriter` appends samples to ``<path>.tmp`` and renames it to `path` only when closed
  without error, so a crash never leaves a file that looks complete.
- `read_episode`, `list_episodes` refuse corrupt and foreign files with `DatasetError` naming
  the file; so does reading frames (`Episode.open_frames`) from a damaged chunk.
Splits live in `estimator.data.splits`, training windows in `estimator.data.sequence_dataset`,
what a stored scenario says in `estimator.data.stored_scenario`.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple

import h5py
import numpy as np
import numpy.typing as npt

from estimator.exceptions import DatasetError
from estimator.observation import TOOL_DIM, WRENCH_COMPONENTS, FloatArray, Observation
from robots.config import check_fields
from robots.config import field as config_field

ImageArray = npt.NDArray[np.uint8]
PathLike = str | os.PathLike[str]

SCHEMA = "haptic-rcnn-teleop/episode"
SCHEMA_VERSION = 1
#: Tasks of the paper's dataset.
TASKS = ("push", "pull")
#: File name endings `list_episodes` reads (``*.tmp`` leftovers of crashed writers are not).
EPISODE_SUFFIXES = (".h5", ".hdf5")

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

    task: str = config_field(choices=TASKS)
    episode_id: str = config_field()  # (required: config_field() keeps it so at run time)
    seed: int = config_field()
    fps: float = config_field(gt=0.0)
    camera_names: tuple[str, ...] = config_field()
    scenario_toml: str = ""
    software_versions: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_fields(self)  # types and the bounds declared on the fields
        if not self.episode_id:
            raise ValueError("episode_id: must be a non-empty string")
        names = tuple(self.camera_names)
        if not names or len(set(names)) != len(names) or not all(names):
            raise ValueError(f"camera_names: must be unique non-empty names, got {names!r}")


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

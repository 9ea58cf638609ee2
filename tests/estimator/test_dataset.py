"""Tests of the episode files: round trip, atomic writes, refusals, splits, training windows."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from estimator.data.episode_file import (
    SCHEMA,
    EpisodeMeta,
    EpisodeWriter,
    episode_info,
    list_episodes,
    read_episode,
    software_versions,
)
from estimator.data.sequence_dataset import SequenceDataset, load_episode_arrays
from estimator.data.splits import split_by_episode
from estimator.data.stored_scenario import PRE_V4_TEXTURE, tissue_texture
from estimator.exceptions import DatasetError
from estimator.model_info import texture_mismatch
from estimator.normalization import Normalizer
from estimator.observation import Observation
from estimator.preprocessing import PreprocessConfig

NV = 7
FRAME = (24, 32, 3)


def meta(episode_id: str = "ep0", task: str = "push", cameras: int = 2) -> EpisodeMeta:
    return EpisodeMeta(
        task=task,
        episode_id=episode_id,
        seed=42,
        fps=50.0,
        camera_names=tuple(f"cam_{i}" for i in range(cameras)),
        scenario_toml='[tissue]\nyoung_modulus_pa = 5e4\nname = "slab"\n',
        software_versions=software_versions(["numpy", "h5py"]),
    )


def sample(t: int, cameras: int = 2) -> dict[str, Any]:
    """Sample t; every value encodes t so the round trip checks order too."""
    frames = [np.full(FRAME, (t * 7 + c) % 256, np.uint8) for c in range(cameras)]
    frames[0][0, 0] = [t % 256, 1, 2]
    return dict(
        frames=frames,
        x_tool=np.array([t, 0.1, 0.2, 0.0, 0.0, 1.0, 0.0, 1.0]) * 1e-2,
        q=np.full(NV, 0.01 * t),
        dq=np.full(NV, 0.02 * t),
        tau=np.full(NV, 0.03 * t),
        wrench=np.array([0.0, 0.0, -0.1 * t, 0.0, 0.0, 0.0]),
        sim_time_s=0.02 * t,
        wall_time_s=1000.0 + 0.021 * t,
    )


def write_episode(path: Path, n: int = 10, **meta_kw: Any) -> Path:
    with EpisodeWriter(path, meta(**meta_kw)) as w:
        for t in range(n):
            w.append(**sample(t))
    return path


def test_round_trip(tmp_path: Path) -> None:
    """Everything appended comes back: series, frames (both cameras), metadata, units."""
    path = write_episode(tmp_path / "ep0.h5", n=12)
    ep = read_episode(path)
    assert ep.n_samples == 12 and ep.meta == meta()
    assert ep.frame_shapes == (FRAME, FRAME)
    for t in (0, 5, 11):
        s = sample(t)
        for key in ("x_tool", "q", "dq", "tau", "wrench"):
            np.testing.assert_array_equal(getattr(ep, key)[t], s[key])
        assert ep.sim_time_s[t] == s["sim_time_s"] and ep.wall_time_s[t] == s["wall_time_s"]
    for cam in (0, "cam_1"):
        frames = ep.read_frames(cam)
        c = ep.camera_index(cam)
        assert frames.shape == (12, *FRAME) and frames.dtype == np.uint8
        for t in range(12):
            np.testing.assert_array_equal(frames[t], sample(t)["frames"][c])
    with ep.open_frames(0) as ds:  # lazy access reads one frame
        np.testing.assert_array_equal(ds[3], sample(3)["frames"][0])
        assert ds.dataset.chunks == (1, *FRAME) and ds.dataset.compression == "lzf"
    with h5py.File(path) as f:
        assert f.attrs["schema"] == SCHEMA and f["wrench"].attrs["units"] == "N,N,N,N m,N m,N m"
        assert json.loads(f.attrs["software_versions"])["numpy"] == np.__version__


def test_append_observation_and_gzip(tmp_path: Path) -> None:
    """An estimator Observation is logged with its true wrench; gzip frames read back."""
    path = tmp_path / "obs.h5"
    with EpisodeWriter(path, meta(cameras=1), compression="gzip") as w:
        for t in range(3):
            s = sample(t, cameras=1)
            w.append_observation(
                Observation(
                    seq=t,
                    sim_time_s=s["sim_time_s"],
                    wall_time_s=s["wall_time_s"],
                    frames=s["frames"],
                    x_tool=s["x_tool"],
                    q=s["q"],
                    dq=s["dq"],
                    tau=s["tau"],
                    true_wrench=s["wrench"],
                )
            )
    ep = read_episode(path)
    np.testing.assert_array_equal(ep.wrench[2], sample(2)["wrench"])
    np.testing.assert_array_equal(ep.read_frames(0)[2], sample(2, 1)["frames"][0])


def test_exception_mid_write_leaves_no_file(tmp_path: Path) -> None:
    """An exception inside the writer deletes the temporary file; no episode appears."""
    path = tmp_path / "ep.h5"
    with pytest.raises(RuntimeError, match="simulated crash"):
        with EpisodeWriter(path, meta()) as w:
            for t in range(5):
                w.append(**sample(t))
            assert (tmp_path / "ep.h5.tmp").exists() and not path.exists()
            raise RuntimeError("simulated crash")
    assert list(tmp_path.iterdir()) == []


def test_a_stop_while_the_writer_opens_leaves_no_tmp(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ctrl-C (or a SIGTERM turned into SystemExit) that lands inside h5py's File after it
    created the .tmp, before the writer exists: the .tmp is deleted all the same."""
    real_file = h5py.File

    def interrupted(name: Any, mode: str) -> None:
        real_file(name, mode).close()  # the file now exists on disk
        raise KeyboardInterrupt

    monkeypatch.setattr(h5py, "File", interrupted)
    with pytest.raises(KeyboardInterrupt):
        EpisodeWriter(tmp_path / "ep.h5", meta())
    assert list(tmp_path.iterdir()) == []


def test_tmp_leftovers_are_ignored_and_existing_files_kept(tmp_path: Path) -> None:
    """A crashed writer's .tmp is not listed; an existing episode is not overwritten."""
    write_episode(tmp_path / "a.h5")
    (tmp_path / "b.h5.tmp").write_bytes(b"half an HDF5 file")
    (tmp_path / "notes.txt").write_text("not an episode")
    assert list_episodes(tmp_path) == [tmp_path / "a.h5"]
    with pytest.raises(FileExistsError):
        EpisodeWriter(tmp_path / "a.h5", meta())


def test_bad_samples_are_refused(tmp_path: Path) -> None:
    """Wrong frame count, dtype, shapes, NaN and time going back raise ValueError."""
    with EpisodeWriter(tmp_path / "x.h5", meta()) as w:
        w.append(**sample(1))
        bad = [
            sample(2) | {"frames": sample(2)["frames"][:1]},
            sample(2) | {"frames": [f.astype(np.float32) for f in sample(2)["frames"]]},
            sample(2) | {"frames": [np.zeros((8, 8, 3), np.uint8)] * 2},
            sample(2) | {"x_tool": np.zeros(4)},
            sample(2) | {"q": np.zeros(NV + 1)},
            sample(2) | {"wrench": np.full(6, np.nan)},
            sample(0),  # sim time goes back
        ]
        for s in bad:
            with pytest.raises(ValueError):
                w.append(**s)
        w.append(**sample(2))
    assert read_episode(tmp_path / "x.h5").n_samples == 2
    with pytest.raises(ValueError):
        EpisodeMeta(task="juggle", episode_id="e", seed=0, fps=50.0, camera_names=("c",))


def test_corrupt_file_is_refused_by_name(tmp_path: Path) -> None:
    """A truncated episode file raises DatasetError naming it, from read and list."""
    good = write_episode(tmp_path / "good.h5")
    data = good.read_bytes()
    bad = tmp_path / "truncated.h5"
    bad.write_bytes(data[: len(data) // 3])
    for call in (read_episode, episode_info):
        with pytest.raises(DatasetError, match="truncated.h5"):
            call(bad)
    with pytest.raises(DatasetError, match="truncated.h5"):
        list_episodes(tmp_path)
    garbage = tmp_path / "garbage.h5"
    garbage.write_bytes(b"\x00" * 100)
    with pytest.raises(DatasetError, match="garbage.h5"):
        read_episode(garbage)


def test_foreign_hdf5_is_refused_by_name(tmp_path: Path) -> None:
    """An HDF5 file of another schema, or ours with a dataset missing, is refused by name."""
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["x_tool"] = np.zeros((3, 8))
    with pytest.raises(DatasetError, match="foreign.h5.*schema"):
        read_episode(foreign)
    with pytest.raises(DatasetError, match="foreign.h5"):
        list_episodes(tmp_path)
    broken = write_episode(tmp_path / "broken.h5")
    with h5py.File(broken, "a") as f:
        del f["wrench"]
    with pytest.raises(DatasetError, match="broken.h5.*wrench"):
        read_episode(broken)


def damage_frames(path: Path, camera: int = 0) -> int:
    """Overwrite the compressed chunk of the middle frame of `camera` with garbage, as a bad
    disk block would; returns that frame's index. The file still opens and its header and
    time series read; only decompressing that chunk fails."""
    with h5py.File(path, "r") as f:
        ds = f[f"frames/cam{camera}"]
        assert ds.compression is not None  # the writer compresses: a filter reads each chunk
        index = ds.shape[0] // 2
        chunk = ds.id.get_chunk_info(index)  # one frame per chunk
    with path.open("r+b") as fh:
        fh.seek(chunk.byte_offset)
        fh.write(b"\xff" * chunk.size)
    return int(index)


def test_damaged_frames_are_refused_by_name(tmp_path: Path) -> None:
    """A damaged frame chunk raises DatasetError naming the file and camera from every way of
    reading frames (lazy indexing, slices, training arrays); the header still reads."""
    hurt = write_episode(tmp_path / "hurt.h5", n=12)
    bad = damage_frames(hurt)
    ep = read_episode(hurt)
    assert ep.n_samples == 12 and list_episodes(tmp_path) == [hurt]
    with ep.open_frames(0) as frames:
        assert len(frames) == 12 and frames.shape == (12, *FRAME)
        assert frames[0].shape == FRAME  # an intact chunk reads
        with pytest.raises(DatasetError, match=r"hurt\.h5: damaged frames of camera 0"):
            frames[bad]
    assert ep.read_frames(1).shape == (12, *FRAME)  # the other camera is intact
    with pytest.raises(DatasetError, match=r"hurt\.h5: damaged frames"):
        ep.read_frames(0)
    cfg = PreprocessConfig(out_size=16)
    for realtime in (False, True):
        with pytest.raises(DatasetError, match=r"hurt\.h5: damaged frames"):
            load_episode_arrays(hurt, camera=0, preprocess=cfg, realtime=realtime)


def make_dataset(root: Path, n_push: int = 6, n_pull: int = 4) -> list[Path]:
    paths = []
    for i in range(n_push + n_pull):
        task = "push" if i < n_push else "pull"
        paths.append(write_episode(root / f"ep{i:02d}.h5", n=3, episode_id=f"e{i}", task=task))
    return paths


def test_split_is_by_episode_stratified_and_deterministic(tmp_path: Path) -> None:
    """Train and test are disjoint whole files, both tasks in each, same for the same seed."""
    paths = make_dataset(tmp_path)
    split = split_by_episode(paths, test_fraction=0.25, seed=1)
    assert set(split.train).isdisjoint(split.test)
    assert set(split.train) | set(split.test) == set(paths)
    tasks = {p: read_episode(p).meta.task for p in paths}
    assert {tasks[p] for p in split.test} == {"push", "pull"}
    assert {tasks[p] for p in split.train} == {"push", "pull"}
    assert len(split.test) == 3  # round(0.25 * 6) + round(0.25 * 4)
    assert split_by_episode(paths, 0.25, seed=1) == split
    assert split_by_episode(list(reversed(paths)), 0.25, seed=1) == split


def test_explicit_split(tmp_path: Path) -> None:
    """Explicit test episodes by id or file name; an unknown name is an error."""
    paths = make_dataset(tmp_path, 3, 1)
    split = split_by_episode(paths, test=["e1", "ep03.h5"])
    assert split.test == (paths[1], paths[3]) and split.train == (paths[0], paths[2])
    with pytest.raises(ValueError, match="e99"):
        split_by_episode(paths, test=["e99"])


def test_explicit_split_takes_paths_in_any_form(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A test episode named by an absolute or a relative path matches its file whatever
    form the data folder was given in."""
    paths = make_dataset(tmp_path, 3, 1)
    monkeypatch.chdir(tmp_path)
    relative = [Path(p.name) for p in paths]
    for given in (str(paths[1]), f"./{paths[1].name}", paths[1].name):
        split = split_by_episode(relative, test=[given])
        assert split.test == (relative[1],), given


def test_two_files_of_one_episode_are_refused(tmp_path: Path) -> None:
    """A copy of an episode under another file name would sit in train and test at once:
    refused, naming both files."""
    paths = make_dataset(tmp_path, 3, 1)
    copy = tmp_path / "copy.h5"
    copy.write_bytes(paths[0].read_bytes())
    with pytest.raises(ValueError, match=r"copy\.h5 and .*ep00\.h5 are the same episode 'e0'"):
        split_by_episode([*paths, copy])


@pytest.mark.parametrize("edit", ["nan-wrench", "inf-tool", "no-samples"])
def test_altered_series_are_refused_on_read(tmp_path: Path, edit: str) -> None:
    """NaN or inf in a series, or an episode of no samples (all refused by the writer), are
    refused when the file is read, naming it."""
    path = make_dataset(tmp_path, 1, 0)[0]
    with h5py.File(path, "r+") as f:
        if edit == "nan-wrench":
            f["wrench"][0, 2] = np.nan
        elif edit == "inf-tool":
            f["x_tool"][1, 0] = np.inf
        else:
            f.attrs["n_samples"] = 0
    message = "n_samples is 0" if edit == "no-samples" else "contain NaN or inf"
    with pytest.raises(DatasetError, match=f"{path.name}: .*{message}"):
        read_episode(path)


def test_sequence_windows_stay_inside_episodes() -> None:
    """Windows are consecutive steps of one episode; short episodes give none."""
    eps = [
        {"t": np.arange(100, dtype=np.float32), "ep": np.zeros(100, np.float32)},
        {"t": np.arange(70, dtype=np.float32), "ep": np.ones(70, np.float32)},
        {"t": np.arange(30, dtype=np.float32), "ep": np.full(30, 2, np.float32)},
    ]
    ds = SequenceDataset.from_arrays(eps, window=64, stride=4)
    assert len(ds) == len(range(0, 37, 4)) + len(range(0, 7, 4))
    for i in range(len(ds)):
        w = ds[i]
        assert w["t"].shape == (64,)
        np.testing.assert_array_equal(np.diff(w["t"]), 1.0)
        assert len(set(w["ep"].tolist())) == 1
    seen = 0
    for batch in ds.iter_batches(5, episodes_in_memory=1, seed=3):
        assert batch["t"].shape[1:] == (64,)
        np.testing.assert_array_equal(np.diff(batch["t"], axis=1), 1.0)
        assert all(len(set(row.tolist())) == 1 for row in batch["ep"])
        seen += batch["t"].shape[0]
    assert seen == len(ds)


def test_sequence_dataset_from_files_normalizes_and_preprocesses(tmp_path: Path) -> None:
    """From files: normalized wrench in [-5, 5], physical copy kept, frames (T, 3, S, S)."""
    paths = [write_episode(tmp_path / f"e{i}.h5", n=20, episode_id=f"e{i}") for i in range(2)]
    eps = [read_episode(p) for p in paths]
    norm = Normalizer.fit([e.x_tool for e in eps], [e.wrench for e in eps])
    cfg = PreprocessConfig(k=2, out_size=16)
    ds = SequenceDataset.from_files(paths, norm, window=8, stride=4, camera=0, preprocess=cfg)
    assert len(ds) == 2 * len(range(0, 13, 4))
    w = ds[0]
    assert w["frames"].shape == (8, 3, 16, 16) and w["frames"].dtype == np.float32
    assert np.abs(w["wrench"]).max() <= 5.0 + 1e-5
    np.testing.assert_allclose(norm.denormalize_wrench(w["wrench"]), w["wrench_phys"], atol=1e-5)
    rt = load_episode_arrays(paths[0], norm, camera="cam_1", preprocess=cfg, realtime=True)
    assert rt["frames"].shape == (20, 3, 16, 16)


def test_tissue_texture_is_read_from_the_stored_scenario() -> None:
    """The look an episode was drawn with: the stored `tissue.texture`; "blotch" for a
    scenario written before the key existed (recipes v1-v3 write every other default); None
    without a tissue table or with no (or damaged) scenario."""
    assert tissue_texture('[tissue]\ntexture = "grid"\nfriction = 0.6\n') == "grid"
    assert tissue_texture('[tissue]\ntexture = "blotch"\n') == "blotch"
    assert tissue_texture("[tissue]\nfriction = 0.6\n") == PRE_V4_TEXTURE == "blotch"
    assert tissue_texture('seed = 0\n[arm]\nname = "panda"\n') is None
    assert tissue_texture("") is None
    assert tissue_texture("[tissue\nfriction =") is None


def test_texture_mismatch_names_both_looks_and_only_then() -> None:
    note = texture_mismatch(["grid"], ["blotch", None])
    assert note is not None and "'grid'" in note and "'blotch'" in note
    assert texture_mismatch(["grid"], ["grid", None]) is None
    assert texture_mismatch(["blotch", "grid"], ["blotch"]) is None
    assert texture_mismatch([], ["blotch"]) is None  # the model does not say: no claim

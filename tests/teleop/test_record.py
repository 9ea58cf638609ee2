"""teleop record: randomization, labels, determinism across workers, atomic and resumable output."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
import tomllib
import weakref
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from estimator.data.episode_file import list_episodes, read_episode
from teleop.randomization import EpisodeDraw, draw_episode, outside_bands
from teleop.record_errors import RecordError
from teleop.recording import (
    RecordRequest,
    parse_size,
    plan_episodes,
    record_dataset,
    record_episode,
)
from teleop.scenario import Range, load_scenario
from teleop.worker_pool import LOCK_NAME, lock_out_dir

ROOT = Path(__file__).resolve().parents[2]
RECORD_SCENARIOS = [
    ROOT / "scenarios" / "record_push.toml",
    ROOT / "scenarios" / "record_pull.toml",
]

# A scenario that records in about a second: 0.3 s of a press, tissue of 4 x 4 vertices,
# two 32 x 24 cameras.
TINY = """
name = "{name}"
duration_s = 0.3
[record]
task = "{task}"
speed_scale = {{ lo = 1.0, hi = 1.0 }}  # every episode 0.3 s long
[tissue]
mesh_spacing_m = 0.01  # a coarse render mesh: the tiny cameras show no more
[scaling]
offset_m = [0.5, 0.0, 0.105]
[[cameras]]
name = "a"
width = 32
height = 24
[[cameras]]
name = "b"
pos_m = [0.6, 0.2, 0.25]
width = 32
height = 24
[[task]]
type = "{first}"
duration_s = 0.05
[[task]]
type = "approach"
target_m = [0.0, 0.0, -0.01]
duration_s = 0.1
[[task]]
type = "press"
depth_m = 0.02
duration_s = 0.15
"""


def tiny(tmp_path: Path) -> list[Path]:
    out = []
    for name, task, first in (("tiny_push", "push", "grasp"), ("tiny_pull", "pull", "release")):
        p = tmp_path / f"{name}.toml"
        p.write_text(TINY.format(name=name, task=task, first=first))
        out.append(p)
    return out


def arrays(path: Path) -> dict[str, np.ndarray]:
    ep = read_episode(path)
    return {
        "frames": ep.read_frames(0),
        "x_tool": ep.x_tool,
        "q": ep.q,
        "dq": ep.dq,
        "tau": ep.tau,
        "wrench": ep.wrench,
        "sim_time_s": ep.sim_time_s,
    }


def in_range(v: float, r: Range) -> bool:
    return r.lo <= v <= r.hi


def assert_same_draw_but(a: EpisodeDraw, b: EpisodeDraw, changed: set[str]) -> None:
    """Every field of the two draws but those in `changed` is equal (a paired draw)."""
    for name in EpisodeDraw.__dataclass_fields__:
        if name not in changed:
            assert getattr(a, name) == getattr(b, name), name


# --- planning (no simulation) ---------------------------------------------------------------


def test_plan_labels_ids_and_alternation() -> None:
    """Episodes alternate push/pull in the given order, ids are unique and carry seed and split."""
    train = plan_episodes(RecordRequest(RECORD_SCENARIOS, Path("d"), episodes=6, seed=3))
    test = plan_episodes(
        RecordRequest(RECORD_SCENARIOS, Path("d"), episodes=6, seed=3, test_set=True)
    )
    assert [p.task for p in train] == ["push", "pull"] * 3
    ids = [p.episode_id for p in train + test]
    assert len(set(ids)) == len(ids)
    assert train[1].episode_id == "pull_s3_e0001"
    assert test[0].episode_id == "test_push_s3_e0000"
    assert all(p.path == Path("d") / f"{p.episode_id}.h5" for p in train)


def test_training_draws_vary_within_the_ranges() -> None:
    """Every randomized parameter varies across episodes and stays inside its [record] range."""
    plans = plan_episodes(RecordRequest(RECORD_SCENARIOS, Path("d"), episodes=40))
    rec = load_scenario(RECORD_SCENARIOS[0]).record
    draws: list[EpisodeDraw] = [p.draw for p in plans]
    scalars = {
        "youngs_modulus_Pa": [d.youngs_modulus_Pa for d in draws],
        "thickness_m": [d.thickness_m for d in draws],
        "tissue_offset_m": [x for d in draws for x in d.tissue_offset_m],
        "tissue_yaw_rad": [d.tissue_yaw_rad for d in draws],
        "camera_jitter_m": [c.jitter_m for d in draws for c in d.cameras],
        "light_scale": [d.light_scale for d in draws],
        "depth_scale": [d.depth_scale for d in draws],
        "path_offset_m": [x for d in draws for x in d.path_offset_m],
        "speed_scale": [d.speed_scale for d in draws],
        "drag_yaw_rad": [d.drag_yaw_rad for d in draws],
        "tissue_height_m": [d.tissue_height_m for d in draws],
    }
    for name, values in scalars.items():
        r = getattr(rec, name)
        assert all(in_range(v, r) for v in values), name
        assert np.std(values) > 0.15 * (r.hi - r.lo), name  # spread, not one value
    views = [d.cameras[0].view for d in draws]
    assert all(len(d.cameras) == 1 for d in draws) and set(views) == {0, 1, 2, 3}
    # the stored scenario holds the drawn values (the file says what produced it)
    scn = tomllib.loads(plans[0].scenario_toml)
    nominal = load_scenario(RECORD_SCENARIOS[0])
    d = draws[0]
    assert scn["tissue"]["youngs_modulus_Pa"] == pytest.approx(d.youngs_modulus_Pa)
    assert scn["tissue"]["pos_m"][0] == pytest.approx(
        nominal.tissue.pos_m[0] + d.tissue_offset_m[0]
    )
    assert scn["tissue"]["pos_m"][2] == pytest.approx(nominal.tissue.pos_m[2] + d.tissue_height_m)
    cam = scn["cameras"][0]
    nominal_cam = nominal.cameras[d.cameras[0].view]
    assert cam["name"] == nominal_cam.name
    shift = np.subtract(cam["pos_m"], nominal_cam.pos_m)
    assert np.linalg.norm(shift) == pytest.approx(d.cameras[0].jitter_m)
    assert scn["estimator"]["name"] == "zero" and scn["clock"]["kind"] == "lockstep"


def test_a_stop_before_the_writer_block_is_entered_leaves_no_tmp(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A worker's SIGTERM (SystemExit) between the writer creating its .tmp and its `with`
    block being entered (a recorder killed the moment its workers started) is past the
    writer's own clean-up: record_episode deletes the .tmp itself."""
    from estimator.data.episode_file import EpisodeWriter

    plan = plan_episodes(RecordRequest(RECORD_SCENARIOS[:1], tmp_path, episodes=1))[0]

    def stopped(self: EpisodeWriter) -> EpisodeWriter:
        assert self._tmp.exists()
        raise SystemExit(128 + signal.SIGTERM)

    monkeypatch.setattr(EpisodeWriter, "__enter__", stopped)
    with pytest.raises(SystemExit):
        record_episode(plan)
    assert list(tmp_path.iterdir()) == []


def test_task_randomization() -> None:
    """Durations shrink by the speed scale, presses and pulls scale by depth, except the
    descent before a grasp; approach targets shift by the path offset (master = slave / k_p)."""
    nominal = load_scenario(RECORD_SCENARIOS[1]).task  # pull: release, approach, press, grasp..
    plan = plan_episodes(RecordRequest(RECORD_SCENARIOS[1:], Path("d"), episodes=1))[0]
    task = tomllib.loads(plan.scenario_toml)["task"]
    d = plan.draw
    for a, b in zip(nominal, task, strict=True):
        assert b["duration_s"] == pytest.approx(a["duration_s"] / d.speed_scale)
    assert task[2]["type"] == "press" and task[2]["depth_m"] == nominal[2]["depth_m"]
    assert task[4]["distance_m"] == pytest.approx(nominal[4]["distance_m"] * d.depth_scale)
    shift = np.subtract(task[1]["target_m"], nominal[1]["target_m"])
    np.testing.assert_allclose(shift, [d.path_offset_m[0] / 0.5, d.path_offset_m[1] / 0.5, 0.0])
    # the sideways pull turns by the drawn yaw about the vertical; the lift stays vertical
    side = [i for i, p in enumerate(nominal) if p["type"] == "pull" and "direction" in p]
    assert side, "record_pull.toml has a sideways pull"
    c, s_ = np.cos(d.drag_yaw_rad), np.sin(d.drag_yaw_rad)
    for i in side:
        x, y, z = nominal[i]["direction"]
        np.testing.assert_allclose(task[i]["direction"], [c * x - s_ * y, s_ * x + c * y, z])
    assert "direction" not in task[4]  # the lift keeps the default, straight up


def test_test_set_draws_outside_the_ranges() -> None:
    """Test-set tissue and camera values lie in the outer bands, at least 0.1 w beyond the range;
    lights and the tool path stay inside."""
    rec = load_scenario(RECORD_SCENARIOS[0]).record
    draws = [
        draw_episode(rec, 4, seed=1, index=i, test_set=True, all_views=True) for i in range(40)
    ]
    outside = {
        "youngs_modulus_Pa": [d.youngs_modulus_Pa for d in draws],
        "thickness_m": [d.thickness_m for d in draws],
        "tissue_offset_m": [x for d in draws for x in d.tissue_offset_m],
        "tissue_yaw_rad": [d.tissue_yaw_rad for d in draws],
        "camera_jitter_m": [c.jitter_m for d in draws for c in d.cameras],
        "tissue_height_m": [d.tissue_height_m for d in draws],
    }
    for name, values in outside.items():
        r = getattr(rec, name)
        w = r.hi - r.lo
        assert all(v <= r.lo - 0.1 * w or v >= r.hi + 0.1 * w for v in values), name
        assert all(r.lo - 0.5 * w <= v <= r.hi + 0.5 * w for v in values), name
    assert min(outside["youngs_modulus_Pa"]) < rec.youngs_modulus_Pa.lo  # both ends are used
    assert max(outside["youngs_modulus_Pa"]) > rec.youngs_modulus_Pa.hi
    assert min(outside["camera_jitter_m"]) >= rec.camera_jitter_m.hi  # no negative distance
    assert all(in_range(d.light_scale, rec.light_scale) for d in draws)
    assert all(in_range(d.depth_scale, rec.depth_scale) for d in draws)
    assert all(len(d.cameras) == 4 for d in draws)  # all_views: one draw per camera
    assert outside_bands(Range(0.0, 0.02), floor=0.0) == [(pytest.approx(0.022), 0.03)]


def test_inside_keys_come_back_in_range_and_leave_the_rest_paired() -> None:
    """--inside: the named keys lie in their training ranges; every other value, and the
    header of the plain test set, is exactly what the test set of the same seed draws."""
    rec = load_scenario(RECORD_SCENARIOS[0]).record
    keys = ("youngs_modulus_Pa", "thickness_m")
    for i in range(20):
        plain = draw_episode(rec, 4, seed=1, index=i, test_set=True, all_views=False)
        paired = draw_episode(rec, 4, 1, i, test_set=True, all_views=False, inside=keys)
        assert in_range(paired.youngs_modulus_Pa, rec.youngs_modulus_Pa)
        assert in_range(paired.thickness_m, rec.thickness_m)
        assert not in_range(plain.youngs_modulus_Pa, rec.youngs_modulus_Pa)
        assert paired.inside == tuple(sorted(keys)) and plain.inside == ()
        assert_same_draw_but(paired, plain, {"youngs_modulus_Pa", "thickness_m", "inside"})
    plans = plan_episodes(
        RecordRequest(RECORD_SCENARIOS, Path("x"), episodes=2, seed=1, test_set=True)
    )
    assert '"inside"' not in plans[0].scenario_toml  # sets recorded before --inside still match
    inside_plans = plan_episodes(
        RecordRequest(RECORD_SCENARIOS, Path("x"), episodes=2, seed=1, test_set=True, inside=keys)
    )
    assert "youngs_modulus_Pa inside" in inside_plans[0].scenario_toml.splitlines()[0]
    with pytest.raises(RecordError, match="choose from"):
        draw_episode(rec, 4, 1, 0, test_set=True, all_views=False, inside=("light_scale",))
    with pytest.raises(RecordError, match="--test-set"):
        draw_episode(rec, 4, 1, 0, test_set=False, all_views=False, inside=keys)


def test_wider_push_depth_range_keeps_every_other_draw() -> None:
    """Deeper training presses (`--set record_push:record.depth_scale.hi=1.6`, the probe of
    docs/training.md): a push episode then draws the same tissue, view, path and seed and a
    depth scale at the same place in the wider range; pull episodes are untouched, so the two
    training sets are paired episode by episode."""
    narrow = plan_episodes(RecordRequest(RECORD_SCENARIOS, Path("d"), episodes=12))
    wide = plan_episodes(
        RecordRequest(
            RECORD_SCENARIOS,
            Path("d"),
            episodes=12,
            overrides=["record_push:record.depth_scale.hi=1.6"],
        )
    )
    r = load_scenario(RECORD_SCENARIOS[0]).record.depth_scale
    for a, b in zip(narrow, wide, strict=True):
        assert a.episode_id == b.episode_id
        if a.task == "pull":
            assert a.scenario_toml == b.scenario_toml
            continue
        assert_same_draw_but(a.draw, b.draw, {"depth_scale"})
        u = (a.draw.depth_scale - r.lo) / (r.hi - r.lo)
        assert (b.draw.depth_scale - r.lo) / (1.6 - r.lo) == pytest.approx(u)
        assert b.draw.depth_scale >= a.draw.depth_scale
    assert max(p.draw.depth_scale for p in wide) > r.hi  # the wider range is used
    # the test set keeps the scenario's range: its depths lie inside the wider training range
    test = plan_episodes(
        RecordRequest(RECORD_SCENARIOS, Path("t"), episodes=12, seed=1, test_set=True)
    )
    assert all(r.lo <= p.draw.depth_scale <= r.hi for p in test)
    # a plain KEY=VALUE applies to every scenario; an unknown STEM is refused, named
    both = plan_episodes(
        RecordRequest(
            RECORD_SCENARIOS, Path("d"), episodes=2, overrides=["record.depth_scale.hi=1.6"]
        )
    )
    assert both[1].scenario_toml != narrow[1].scenario_toml
    with pytest.raises(RecordError, match="record_pus"):
        plan_episodes(
            RecordRequest(RECORD_SCENARIOS, Path("d"), episodes=2, overrides=["record_pus:seed=1"])
        )


def test_bad_requests_are_refused(tmp_path: Path) -> None:
    """A scenario that is neither push nor pull, bad counts and camera sizes raise RecordError."""
    p = tmp_path / "palpate_me.toml"
    p.write_text('[[task]]\ntype = "hold"\nduration_s = 0.1\n')
    with pytest.raises(RecordError, match="record.task"):
        plan_episodes(RecordRequest([p], tmp_path, episodes=1))
    with pytest.raises(RecordError, match="--episodes"):
        plan_episodes(RecordRequest(RECORD_SCENARIOS, tmp_path, episodes=0))
    assert parse_size("160x120") == (160, 120)
    for bad in ("160", "x120", "8x8", "axb"):
        with pytest.raises(RecordError):
            parse_size(bad)


def test_a_scenario_without_record_ranges_is_refused(tmp_path: Path) -> None:
    """A push or pull scenario with no [record] table is refused naming the file and the
    table (its episodes would all come from RecordConfig's defaults), a negative seed too."""
    push = ROOT / "scenarios" / "push.toml"
    with pytest.raises(RecordError, match=r"push.toml: no \[record\] table"):
        plan_episodes(RecordRequest([RECORD_SCENARIOS[0], push], tmp_path, episodes=1))
    with pytest.raises(RecordError, match="--seed must be >= 0"):
        plan_episodes(RecordRequest(RECORD_SCENARIOS, tmp_path, episodes=1, seed=-1))
    assert list(tmp_path.iterdir()) == []


# --- recording ------------------------------------------------------------------------------


def test_same_seed_same_data_with_one_or_two_workers(tmp_path: Path) -> None:
    """Episode i's arrays depend on (seed, i) only: 1 worker and 2 spawned workers agree."""
    scns = tiny(tmp_path)
    one = record_dataset(RecordRequest(scns, tmp_path / "w1", episodes=2, progress=False))
    two = record_dataset(
        RecordRequest(scns, tmp_path / "w2", episodes=2, workers=2, progress=False)
    )
    assert len(one.recorded) == len(two.recorded) == 2
    files1, files2 = list_episodes(tmp_path / "w1"), list_episodes(tmp_path / "w2")
    assert [f.name for f in files1] == [f.name for f in files2]
    for f1, f2 in zip(files1, files2, strict=True):
        a1, a2 = arrays(f1), arrays(f2)
        assert a1["frames"].shape[0] == 15  # 0.3 s at 50 fps
        for k in a1:
            np.testing.assert_array_equal(a1[k], a2[k], err_msg=f"{f1.name} {k}")
        assert read_episode(f1).meta == read_episode(f2).meta
    tasks = [read_episode(f).meta.task for f in files1]
    assert tasks == ["pull", "push"]
    assert all(read_episode(f).meta.camera_names[0] in ("a", "b") for f in files1)


def test_exception_mid_episode_leaves_only_whole_episodes_and_resume_finishes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An error inside episode 1 leaves episode 0 complete and no file of episode 1 (no .h5,
    no .tmp); the next run skips episode 0 and records the rest."""
    from estimator.data.episode_file import EpisodeWriter

    scns, out = tiny(tmp_path), tmp_path / "d"
    real_append = EpisodeWriter.append_observation

    def failing(self: EpisodeWriter, obs: object) -> None:
        if self.meta.episode_id.endswith("e0001") and self.n_samples == 5:
            raise RuntimeError("simulated crash")
        real_append(self, obs)  # type: ignore[arg-type]

    monkeypatch.setattr(EpisodeWriter, "append_observation", failing)
    with pytest.raises(RuntimeError, match="simulated crash"):
        record_dataset(RecordRequest(scns, out, episodes=3, progress=False))
    assert sorted(p.name for p in out.iterdir()) == ["push_s0_e0000.h5"]
    monkeypatch.setattr(EpisodeWriter, "append_observation", real_append)
    done = record_dataset(RecordRequest(scns, out, episodes=3, progress=False))
    assert done.skipped == ("push_s0_e0000",)
    assert [r.episode_id for r in done.recorded] == ["pull_s0_e0001", "push_s0_e0002"]
    assert len(list_episodes(out)) == 3
    # same directory, other settings: refused rather than mixed or overwritten
    with pytest.raises(RecordError, match="other settings"):
        plan = RecordRequest(scns, out, episodes=1, camera_size=(48, 32), progress=False)
        record_dataset(plan)


def test_episodes_recorded_before_slave_limits_existed_are_still_skipped(tmp_path: Path) -> None:
    """An episode whose stored scenario lacks the [slave_limits] table (recorded before it
    existed, at the default that changes nothing) is the same episode: skipped, not refused;
    one stored with the limits switched off was recorded otherwise: refused."""
    import h5py

    scns, out = tiny(tmp_path), tmp_path / "d"
    record_dataset(RecordRequest(scns, out, episodes=1, progress=False))
    path = out / "push_s0_e0000.h5"
    stored = read_episode(path).meta.scenario_toml
    table = "[slave_limits]\nenabled = true\n\n"
    assert table in stored
    with h5py.File(path, "r+") as f:
        f.attrs["scenario_toml"] = stored.replace(table, "")
    done = record_dataset(RecordRequest(scns, out, episodes=1, progress=False))
    assert done.skipped == ("push_s0_e0000",) and done.recorded == ()
    with h5py.File(path, "r+") as f:
        f.attrs["scenario_toml"] = stored.replace(table, "[slave_limits]\nenabled = false\n\n")
    with pytest.raises(RecordError, match="other settings"):
        record_dataset(RecordRequest(scns, out, episodes=1, progress=False))


def test_recording_beside_episodes_of_another_frame_size_is_refused(tmp_path: Path) -> None:
    """Another seed at another --camera-size into the same --out: refused before anything is
    recorded, naming the file and both sizes (training would refuse the mixed folder); the
    same size is only noted (see the next test)."""
    scns, out = tiny(tmp_path), tmp_path / "d"
    record_dataset(RecordRequest(scns, out, episodes=1, progress=False))
    req = RecordRequest(scns, out, episodes=1, seed=1, camera_size=(48, 32), progress=False)
    with pytest.raises(RecordError) as exc:
        record_dataset(req)
    msg = str(exc.value)
    assert "push_s0_e0000.h5 has frames of 32x24" in msg and "makes 48x32" in msg
    assert sorted(p.name for p in out.iterdir() if p.suffix == ".h5") == ["push_s0_e0000.h5"]


def test_mixing_all_views_with_single_view_episodes_is_refused_for_that_reason(
    tmp_path: Path,
) -> None:
    scns, out = tiny(tmp_path), tmp_path / "d"
    record_dataset(RecordRequest(scns, out, episodes=1, progress=False))
    req = RecordRequest(scns, out, episodes=1, seed=1, all_views=True, progress=False)
    with pytest.raises(RecordError) as exc:
        record_dataset(req)
    msg = str(exc.value)
    assert "records 1 camera(s) (32x24) and this recording 2 (32x24, 32x24)" in msg
    assert "--all-views" in msg


def test_unreadable_files_are_named_apart_and_directories_ignored(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A damaged .h5 beside the recording is kept and named with its reason (training would
    refuse the folder); a directory called *.h5 is no episode."""
    scns, out = tiny(tmp_path), tmp_path / "d"
    out.mkdir()
    (out / "junk.h5").write_bytes(b"not hdf5")
    (out / "dir.h5").mkdir()
    capsys.readouterr()
    done = record_dataset(RecordRequest(scns, out, episodes=1, progress=False))
    assert [r.episode_id for r in done.recorded] == ["push_s0_e0000"]
    err = capsys.readouterr().err
    assert "holds 1 file(s) that are not readable episodes" in err and "junk.h5" in err
    assert "does not plan" not in err and "dir.h5" not in err


def test_scenarios_of_two_camera_sizes_are_refused_unless_one_is_given(tmp_path: Path) -> None:
    scns, out = tiny(tmp_path), tmp_path / "d"
    wide = ["tiny_pull:cameras.0.width=40"]
    with pytest.raises(RecordError, match=r"different sizes .*32x24.*40x24.*--camera-size"):
        plan_episodes(RecordRequest(scns, out, episodes=2, overrides=wide, progress=False))
    req = RecordRequest(scns, out, episodes=2, overrides=wide, camera_size=(32, 24))
    assert {p.frame_sizes for p in plan_episodes(req)} == {((32, 24),)}


def test_a_rerun_removes_stale_tmp_files_and_notes_episodes_it_does_not_plan(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A .tmp left beside a complete episode is removed on the next run, and episode files of
    another recording in the folder are kept and named on stderr."""
    scns, out = tiny(tmp_path), tmp_path / "d"
    record_dataset(RecordRequest(scns, out, episodes=1, progress=False))
    (out / "push_s0_e0000.h5.tmp").write_bytes(b"left by a killed run")
    (out / "push_s7_e0000.h5").write_bytes((out / "push_s0_e0000.h5").read_bytes())
    capsys.readouterr()
    done = record_dataset(RecordRequest(scns, out, episodes=1, progress=False))
    assert done.skipped == ("push_s0_e0000",)
    assert sorted(p.name for p in out.iterdir()) == ["push_s0_e0000.h5", "push_s7_e0000.h5"]
    err = capsys.readouterr().err
    assert "also holds 1 episode file(s) this recording does not plan (push_s7_e0000.h5)" in err


KILL_SCRIPT = """
import os, signal, sys
from estimator.data.episode_file import EpisodeWriter
from teleop.cli import main
real = EpisodeWriter.append_observation
def append(self, obs):
    if self.meta.episode_id.endswith("e0001") and self.n_samples == 5:
        os.kill(os.getpid(), getattr(signal, sys.argv[1]))  # dies inside episode 1
    real(self, obs)
EpisodeWriter.append_observation = append
sys.exit(main(sys.argv[2:]))
"""


def test_sigkilled_recorder_leaves_only_whole_episodes(tmp_path: Path) -> None:
    """`teleop record` killed (-9) inside episode 1: episode 0 is complete, episode 1 only a
    .tmp that list_episodes ignores; the lock file it leaves stops no one: the next run
    deletes the .tmp, completes the set, and `estimator inspect` reads the result."""
    scns, out = tiny(tmp_path), tmp_path / "d"
    args = [*map(str, scns), "--episodes", "2", "--out", str(out), "--quiet"]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(KILL_SCRIPT), "SIGKILL", "record", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert sorted(p.name for p in out.iterdir()) == [
        LOCK_NAME,
        "pull_s0_e0001.h5.tmp",
        "push_s0_e0000.h5",
    ]
    assert [p.name for p in list_episodes(out)] == ["push_s0_e0000.h5"]

    from estimator.cli import main as estimator_main
    from teleop.cli import main as teleop_main

    assert teleop_main(["record", *args]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["pull_s0_e0001.h5", "push_s0_e0000.h5"]
    assert estimator_main(["inspect", str(out), "--out", str(tmp_path / "inspect")]) == 0
    assert (tmp_path / "inspect" / "stats.json").is_file()


def _record_under_sigterm_handler(scns: list[Path], out: Path) -> object:
    """Record two episodes with the recorder's SIGTERM handler installed (as the CLI does);
    returns the exit code of the SystemExit it must end with."""
    from teleop.worker_pool import exit_on_sigterm

    previous = signal.getsignal(signal.SIGTERM)
    exit_on_sigterm()
    try:
        with pytest.raises(SystemExit) as exc:
            record_dataset(RecordRequest(scns, out, episodes=2, progress=False))
    finally:
        signal.signal(signal.SIGTERM, previous)
    return exc.value.code


def test_sigterm_unwinds_the_episode_being_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With exit_on_sigterm (the CLI and every worker install it), SIGTERM inside an episode
    exits with 143 and deletes that episode's .tmp: `kill` and Pool.terminate leave no debris."""
    from estimator.data.episode_file import EpisodeWriter

    scns, out = tiny(tmp_path), tmp_path / "d"
    real_append = EpisodeWriter.append_observation

    def append(self: EpisodeWriter, obs: object) -> None:
        if self.meta.episode_id.endswith("e0001") and self.n_samples == 5:
            os.kill(os.getpid(), signal.SIGTERM)
        real_append(self, obs)  # type: ignore[arg-type]

    monkeypatch.setattr(EpisodeWriter, "append_observation", append)
    code = _record_under_sigterm_handler(scns, out)
    assert code == 128 + signal.SIGTERM
    assert sorted(p.name for p in out.iterdir()) == ["push_s0_e0000.h5"]


def test_sigterm_dropped_inside_a_weakref_callback_still_stops_the_episode(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SIGTERM landing in a weakref callback, where Python drops the handler's SystemExit
    ("Exception ignored"), still ends the recording with 143 at the next observation and
    leaves no file of that episode (the audit's hang: the episode ran on and was renamed).
    The callback runs on the loop's (main) thread, where signal handlers run: as the tick
    hands frame 5 of the second episode to the camera thread."""
    from teleop.camera_pipeline import CameraPipeline

    scns, out = tiny(tmp_path), tmp_path / "d"
    real_submit = CameraPipeline.submit
    seen_frame_5 = []

    class Referent:
        pass

    def in_callback(_ref: object) -> None:
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(1000):  # the handler runs here, inside the callback
            pass

    def submit(self: CameraPipeline, job: object) -> bool:
        if getattr(job, "seq", None) == 5:
            seen_frame_5.append(True)
            if len(seen_frame_5) == 2:  # the second episode
                ref = weakref.ref(Referent(), in_callback)  # noqa: F841  (it dies now)
        return real_submit(self, job)  # type: ignore[arg-type]

    dropped: list[object] = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: dropped.append(u.exc_value))
    monkeypatch.setattr(CameraPipeline, "submit", submit)
    code = _record_under_sigterm_handler(scns, out)
    assert [type(e) for e in dropped] == [SystemExit]  # the first one was swallowed
    assert code == 128 + signal.SIGTERM
    assert sorted(p.name for p in out.iterdir()) == ["push_s0_e0000.h5"]


def test_a_second_recorder_into_the_same_out_is_refused_naming_the_first(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """While a recorder holds --out, `teleop record` into it exits 2 naming the holder's pid
    and writes nothing; a lock file whose holders are gone (left by kill -9) stops no one."""
    from teleop import recording
    from teleop.cli import main as teleop_main

    scns, out = tiny(tmp_path), tmp_path / "d"
    out.mkdir()
    monkeypatch.setattr(recording, "LOCK_WAIT_S", 0.0)
    args = ["record", *map(str, scns), "--episodes", "1", "--out", str(out), "--quiet"]
    with lock_out_dir(out, wait_s=0.0):
        assert teleop_main(args) == 2
    err = capsys.readouterr().err
    assert f"another teleop record appears to be writing into {out} (pid {os.getpid()} " in err
    assert list(out.iterdir()) == []  # the holder removed its lock file on leaving
    (out / LOCK_NAME).write_text("999999999 teleop record\n")  # stale: no one holds it
    with lock_out_dir(out, wait_s=0.0) as path:
        assert path.read_text() == f"{os.getpid()} teleop record\n"


# --- stopping a multi-worker recorder from outside (real `teleop record` processes) ---------

# Loaded by every interpreter of a recorder started with PYTHONPATH pointing at it: with
# RECORD_FAULT set, each worker's episode misbehaves at its third sample.
FAULTS = """
import os
fault = os.environ.get("RECORD_FAULT")
if fault:
    import time, weakref
    from pathlib import Path
    from estimator.data.episode_file import EpisodeWriter
    real = EpisodeWriter.append_observation

    class Referent:
        pass

    def spin(_ref):  # a weakref callback: Python drops an exception raised in here
        Path(os.environ["RECORD_FAULT_MARKS"], str(os.getpid())).touch()
        t = time.monotonic()
        while time.monotonic() - t < 30.0:
            pass

    def append(self, obs):
        if self.n_samples == 2:
            if fault == "die":
                os._exit(3)
            ref = weakref.ref(Referent(), spin)  # "swallow": spin until a signal comes
        real(self, obs)

    EpisodeWriter.append_observation = append
"""


def group_pids(pgid: int) -> set[int]:
    """The live (not zombie) processes of process group `pgid`, from /proc."""
    pids = set()
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            pids.add(int(d.name))
    return pids


def wait_until(cond: Callable[[], object], timeout_s: float, what: str) -> None:
    """Poll `cond` until it holds; fail naming `what` after `timeout_s` [s]."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"still waiting after {timeout_s} s for {what}")
        time.sleep(0.05)


@contextmanager
def recorder(
    tmp_path: Path, out: Path, fault: str = "", duration_s: float = 2.0
) -> Iterator[tuple[subprocess.Popen[bytes], Path, Path]]:
    """`teleop record` of 2 tiny episodes on 2 workers, in a session of its own (as a shell
    starts it); yields the process, its stderr file and the fault marks folder. Whatever is
    left of its process group is killed on leaving."""
    inject, marks = tmp_path / "inject", tmp_path / "marks"
    inject.mkdir(exist_ok=True)
    marks.mkdir(exist_ok=True)
    (inject / "sitecustomize.py").write_text(FAULTS)
    env = dict(
        os.environ,
        PYTHONPATH=f"{inject}{os.pathsep}{ROOT}",
        RECORD_FAULT=fault,
        RECORD_FAULT_MARKS=str(marks),
    )
    scns = tiny(tmp_path)
    args = [*map(str, scns), "--episodes", "2", "--workers", "2", "--out", str(out)]
    stderr = tmp_path / f"stderr_{out.name}.txt"
    with stderr.open("wb") as err:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "teleop.cli",
                "record",
                *args,
                "--set",
                f"duration_s={duration_s}",
            ],
            cwd=ROOT,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=err,
            start_new_session=True,
        )
    try:
        yield proc, stderr, marks
    finally:
        for pid in group_pids(proc.pid):
            os.kill(pid, signal.SIGKILL)
        proc.wait(10)


def both_mid_episode(out: Path) -> bool:
    return len(list(out.glob("*.h5.tmp"))) == 2


@pytest.mark.parametrize("fault", ["", "swallow"])
def test_ctrl_c_stops_every_worker_and_exits_130(tmp_path: Path, fault: str) -> None:
    """SIGINT to the process group (Ctrl-C) while both workers record: exit 130 within
    seconds, every process of the group gone, no episode under its final name and no .tmp;
    also when both workers sit in a weakref callback that drops their SIGTERM ("swallow")."""
    out = tmp_path / "d"
    with recorder(tmp_path, out, fault) as (proc, stderr, marks):
        wait_until(
            lambda: "0/2" in stderr.read_text(errors="replace"), 45, "the first progress line"
        )
        if fault:
            wait_until(lambda: len(list(marks.iterdir())) == 2, 45, "both workers to spin")
        else:
            wait_until(lambda: both_mid_episode(out), 45, "both workers to start writing")
        assert len(group_pids(proc.pid)) >= 3  # the recorder and its two workers
        os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(20) == 130, stderr.read_text(errors="replace")
        wait_until(lambda: not group_pids(proc.pid), 10, "the workers to exit")
    assert "interrupted" in stderr.read_text(errors="replace")
    assert sorted(p.name for p in out.iterdir()) == []


def test_sigkilled_recorder_takes_its_workers_along_and_a_rerun_completes(
    tmp_path: Path,
) -> None:
    """`kill -9` of a recorder while both workers record: the workers notice, unwind and
    exit without renaming their episodes into place; the same command rerun at once records
    both episodes and exits 0."""
    out = tmp_path / "d"
    with recorder(tmp_path, out) as (proc, stderr, _):
        wait_until(lambda: both_mid_episode(out), 45, "both workers to start writing")
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        wait_until(lambda: not group_pids(proc.pid), 15, "the orphaned workers to exit")
        assert not list(out.glob("*.h5")), stderr.read_text(errors="replace")
        assert not list(out.glob("*.tmp"))  # they unwound (SIGTERM) rather than died
    with recorder(tmp_path, out) as (rerun, stderr, _):
        assert rerun.wait(60) == 0, stderr.read_text(errors="replace")
    assert [p.name for p in list_episodes(out)] == ["pull_s0_e0001.h5", "push_s0_e0000.h5"]
    assert not (out / LOCK_NAME).exists()


def test_a_worker_that_dies_stops_the_recorder_naming_it(tmp_path: Path) -> None:
    """A worker that dies without a word (os._exit in its episode) makes `teleop record`
    exit 1 at once with an error naming the worker's pid, episode and exit code, instead
    of waiting for its episode forever; the other worker is stopped too."""
    out = tmp_path / "d"
    with recorder(tmp_path, out, fault="die") as (proc, stderr, _):
        rc = proc.wait(60)
        wait_until(lambda: not group_pids(proc.pid), 10, "the other worker to exit")
    err = stderr.read_text(errors="replace")
    assert rc == 1, err
    assert "error: worker pid " in err and "died while recording " in err, err
    assert "(exit code 3)" in err
    assert not list(out.glob("*.h5")) and not (out / LOCK_NAME).exists()

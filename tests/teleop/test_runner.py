"""`teleop run` end to end: the real command for a fraction of the push scenario into tmp_path."""

import json
import os
import re
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest

from teleop.cli import main
from teleop.report import build_report
from teleop.scenario import load_scenario
from teleop.session import RUN_OUTPUTS, clear_outputs, simulate

ROOT = Path(__file__).resolve().parents[2]
PUSH = ROOT / "scenarios" / "push.toml"
METRICS_DOC = ROOT / "docs" / "metrics.md"
# 2.2 s of push: grasp, approach and the start of the first press (contact from about 1.75 s)
SECONDS = 2.2
SHORT = ["--set", f"duration_s={SECONDS}"]
FPS = 50


def teleop_run(out: Path, *extra: str) -> dict:
    """Run `teleop run` on push in-process (unless told otherwise); return report.json."""
    code = main(["run", str(PUSH), "--quiet", "--out", str(out), *SHORT, *extra])
    assert code == 0
    return json.loads((out / "report.json").read_text())


def get(report: dict, dotted: str):
    node = report
    for part in dotted.split("."):
        assert isinstance(node, dict) and part in node, f"report.json has no {dotted}"
        node = node[part]
    return node


def documented_keys() -> list[str]:
    """Every key in a table row of docs/metrics.md (first column, back-quoted)."""
    keys = []
    for line in METRICS_DOC.read_text().splitlines():
        if line.startswith("| `"):
            keys += re.findall(r"`([A-Za-z_.0-9]+)`", line.split("|")[1])
    return keys


#: Documented keys an in-process run has no value for (the zenoh test checks them).
ZENOH_ONLY_KEYS = {"estimator.run_id", "estimator.first_pid", "estimator.security"}
#: Keys of runs on a service started elsewhere (--estimator-endpoint) only.
ENDPOINT_ONLY_KEYS = {"estimator.requested", "estimator.hosted"}


def report_keys(report: dict, prefix: str = "") -> list[str]:
    """Every leaf of report.json as a dotted key (lists and empty tables are leaves)."""
    keys = []
    for k, v in report.items():
        key = f"{prefix}{k}"
        keys += report_keys(v, f"{key}.") if isinstance(v, dict) and v else [key]
    return keys


def undocumented(report: dict) -> list[str]:
    """The keys of `report` that docs/metrics.md documents neither themselves nor through a
    table above them (`timing.sections` covers `timing.sections.physics.count`)."""
    documented = set(documented_keys())

    def covered(key: str) -> bool:
        parts = key.split(".")
        return any(".".join(parts[:i]) in documented for i in range(1, len(parts) + 1))

    return [k for k in report_keys(report) if not covered(k)]


def numbers_except_timing(report: dict) -> dict:
    """The report without what depends on the wall clock or the process."""
    r = json.loads(json.dumps(report))
    r.pop("timing")
    r["link"] = {k: v for k, v in r["link"].items() if not k.endswith("_ms")}
    for k in ("pid", "endpoint", "run_id"):
        r["estimator"].pop(k, None)
    return r


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("push") / "out"
    teleop_run(out, "--in-process", "--video", "--seed", "3")
    return out


@pytest.fixture(scope="module")
def report(run_dir) -> dict:
    return json.loads((run_dir / "report.json").read_text())


def test_docs_list_the_issue_keys():
    """docs/metrics.md documents the keys the issue asks report.json to carry."""
    keys = set(documented_keys())
    for k in (
        "scenario",
        "estimator.name",
        "estimator.process",
        "estimator.pid",
        "estimator.endpoint",
        "clock",
        "seed",
        "duration_s",
        "estimation.rmse",
        "estimation.pcc",
        "ground_truth.peak_force_N",
        "timing.deadline_misses",
    ):
        assert k in keys
    for prefix in ("transparency.", "stability.", "safety.", "timing.", "faults."):
        assert any(k.startswith(prefix) for k in keys)


def test_report_has_every_documented_key(report):
    """Every key of docs/metrics.md is in report.json, with the documented shape, and every
    key of report.json is documented."""
    keys = documented_keys()
    assert len(keys) > 30
    for k in keys:
        if k not in ZENOH_ONLY_KEYS | ENDPOINT_ONLY_KEYS:
            get(report, k)
    assert undocumented(report) == []
    assert report["scenario"] == "push" and report["clock"] == "lockstep"
    assert report["seed"] == 3 and report["estimator"]["name"] == "oracle"
    assert report["duration_s"] == pytest.approx(SECONDS)
    for k in ("estimation.rmse", "estimation.pcc"):
        values = get(report, k)
        assert len(values) == 6 and all(isinstance(v, float) for v in values)
    e = report["estimator"]
    assert e["process"] == "in-process" and e["pid"] == os.getpid() and e["endpoint"] == ""


def test_report_numbers_make_sense_for_oracle(report):
    """Oracle: exact estimates, a faithful display, a passive run, no faults, real contact."""
    assert max(report["estimation"]["rmse"]) < 1e-9
    assert report["estimation"]["answered_fraction"] == 1.0
    assert report["transparency"]["force_nrmse"] < 0.2
    assert report["transparency"]["force_pcc"] > 0.95
    assert report["stability"]["passive"] is True
    assert report["ground_truth"]["peak_force_N"] > 0.5  # the press did reach the tissue
    assert report["safety"]["max_display_force_N"] <= report["safety"]["force_limit_N"]
    assert report["faults"]["estimator_outages"] == 0
    assert report["faults"]["rejected_messages"] == 0
    t = report["timing"]
    assert t["tick_p50_ms"] > 0 and t["tick_p99_ms"] >= t["tick_p50_ms"]
    assert t["realtime_factor"] > 0 and t["deadline_misses"] == 0  # lockstep never misses
    for section in ("physics", "control", "ruckig", "master", "camera", "estimator"):
        assert t["sections"][section]["count"] > 0


def test_outputs_exist_and_decode(run_dir):
    """scenario.toml, forces/positions/energy PNGs are written and readable."""
    for name in ("forces.png", "positions.png", "energy.png"):
        img = imageio.imread(run_dir / name)
        assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 600
        assert img[..., :3].std() > 10  # not a blank canvas
    assert (run_dir / "scenario.toml").is_file()


def test_run_outputs_name_every_file_a_run_writes(run_dir):
    """RUN_OUTPUTS, the names a run clears before writing, are exactly what a --video run
    writes."""
    assert sorted(p.name for p in run_dir.iterdir()) == sorted(RUN_OUTPUTS)


def test_a_reused_out_keeps_no_stale_output_and_no_foreign_file_is_touched(tmp_path):
    """A run without --video into the folder of a run with one leaves no old video.mp4; a
    file of another name stays as it was."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "video.mp4").write_text("an earlier run's video")
    (out / "report.json").write_text("{}")
    (out / "notes.txt").write_text("mine")
    argv = ["run", str(PUSH), "--quiet", "--in-process", "--out", str(out)]
    assert main([*argv, "--set", "duration_s=0.1"]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted({*RUN_OUTPUTS, "notes.txt"} - {"video.mp4"})
    assert (out / "notes.txt").read_text() == "mine"
    assert json.loads((out / "report.json").read_text())["duration_s"] == pytest.approx(0.1)


def test_clear_outputs_removes_only_run_output_files(tmp_path):
    """clear_outputs removes the RUN_OUTPUTS files and nothing else: not other files, not a
    folder that happens to carry an output's name."""
    for name in (*RUN_OUTPUTS, "notes.txt", "forces.png.bak"):
        (tmp_path / name).write_text("x")
    (tmp_path / "video.mp4").unlink()
    (tmp_path / "video.mp4").mkdir()
    removed = clear_outputs(tmp_path)
    assert sorted(p.name for p in removed) == sorted(set(RUN_OUTPUTS) - {"video.mp4"})
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "forces.png.bak",
        "notes.txt",
        "video.mp4",
    ]


def test_resolved_scenario_round_trips(run_dir):
    """The written scenario.toml carries the command line and reloads to the same scenario."""
    written = load_scenario(run_dir / "scenario.toml")
    assert written.duration_s == SECONDS and written.seed == 3
    assert written.estimator.name == "oracle"
    again_text = written.to_toml()
    assert again_text == (run_dir / "scenario.toml").read_text()
    expected = load_scenario(PUSH, [f"duration_s={SECONDS}", "seed=3"])
    assert written.to_toml() == expected.to_toml()


def test_video_is_decodable_with_one_frame_per_observation(run_dir, report):
    """--video writes an mp4 at the camera rate with one frame per camera observation."""
    path = run_dir / "video.mp4"
    reader = imageio.get_reader(path)
    try:
        frames = [f for f in reader]
        meta = reader.get_meta_data()
    finally:
        reader.close()
    assert len(frames) == round(SECONDS * FPS)
    assert meta["fps"] == pytest.approx(FPS)
    assert frames[0].ndim == 3 and frames[0].shape[2] == 3
    assert frames[-1].std() > 5  # the scene, not a black frame


def test_lockstep_same_seed_gives_identical_numbers(report):
    """Lockstep is deterministic: the same seed reproduces every number but the timings."""
    scn = load_scenario(PUSH, [f"duration_s={SECONDS}", "seed=3"])
    log, info = simulate(scn, in_process=True)  # the same run again, without writing files
    again = build_report(scn, log, estimator_info=info, clock="lockstep", seed=3)
    assert numbers_except_timing(again) == numbers_except_timing(report)


def test_realtime_clock_paces_and_reports_deadlines(tmp_path):
    """--clock realtime runs no faster than the wall clock and reports its deadline misses."""
    out = tmp_path / "rt"
    code = main(
        [
            "run",
            str(PUSH),
            "--quiet",
            "--out",
            str(out),
            "--in-process",
            "--clock",
            "realtime",
            "--set",
            "duration_s=0.6",
        ]
    )
    assert code == 0
    r = json.loads((out / "report.json").read_text())
    t = r["timing"]
    assert r["clock"] == "realtime"
    assert isinstance(t["deadline_misses"], int) and 0 <= t["deadline_misses"] <= 600
    assert 0.0 < t["realtime_factor"] <= 1.02
    assert np.isfinite(t["estimate_latency_p50_ms"])
    assert r["estimation"]["answered_fraction"] > 0.9


def test_default_runs_the_estimator_in_a_zenoh_child(tmp_path):
    """Without --in-process the estimator runs in its own process over zenoh on loopback."""
    r = teleop_run(tmp_path / "zenoh", "--set", "duration_s=1.2")
    e = r["estimator"]
    assert e["process"] == "zenoh"
    assert isinstance(e["pid"], int) and e["pid"] != os.getpid()
    assert e["endpoint"].startswith("tcp/127.0.0.1:")
    assert isinstance(e["run_id"], str) and e["run_id"]
    for k in set(documented_keys()) - ENDPOINT_ONLY_KEYS:  # every documented key, no other
        get(r, k)
    assert undocumented(r) == []
    assert r["estimation"]["answered_fraction"] == 1.0
    assert max(r["estimation"]["rmse"]) < 1e-6  # oracle across the wire (float32 payloads)
    assert r["faults"]["estimator_outages"] == 0
    with pytest.raises(ProcessLookupError):  # the child is stopped and reaped
        os.kill(e["pid"], 0)

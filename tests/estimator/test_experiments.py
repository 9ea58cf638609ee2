"""`estimator experiments --quick`: the report, its figures, and the shared stage 1."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image
from safetensors.numpy import load_file

from estimator.cli import main
from estimator.data.episode_file import read_episode
from estimator.experiments import CASES, CELLS, runner
from estimator.experiments.predictions import smoothed_velocity, tool_noise
from estimator.experiments.report import FIGURES, SECTIONS
from estimator.experiments.runner import ExperimentOptions, Study, relative_error_pct
from estimator.resources import paper_tables as shipped_paper_tables
from estimator.training.options import TrainOptions
from estimator.training.trainer import train

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest: one torch thread


class QuickRun:
    """The outputs of one quick run."""

    def __init__(self, out: Path, work: Path) -> None:
        self.out = out
        self.work = work
        self.report = (out / "report.md").read_text()
        self.results: dict[str, Any] = json.loads((out / "results.json").read_text())
        tables = shipped_paper_tables()
        assert tables is not None, "docs/paper_tables.json is part of the repository"
        self.paper: dict[str, Any] = json.loads(tables.read_text())


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> QuickRun:
    """One `estimator experiments --quick` run (synthetic episodes written by the command)."""
    root = tmp_path_factory.mktemp("experiments")
    out, work = root / "report", root / "work"
    rc = main(["experiments", "--quick", "--out", str(out), "--work", str(work), "--threads", "1"])
    assert rc == 0
    return QuickRun(out, work)


def _paper(v: float) -> str:
    return f"({v:.4f})"


def test_report_has_every_section(quick: QuickRun) -> None:
    """Every experiment of the brief has its section, in order, and the run says it is quick."""
    positions = {title: quick.report.find(f"## {title}") for title in SECTIONS}
    assert all(p >= 0 for p in positions.values()), positions
    assert list(positions.values()) == sorted(positions.values())
    assert "QUICK RUN" in quick.report and "REDUCED" in quick.report
    # every model's departures from the paper sit in the setup, beside its budget
    setup = quick.report[quick.report.find("### Departures from the paper") :]
    assert setup and "| armax | - | Hannan-Rissanen least squares" in setup
    assert "| I-A | quick | `model.hidden` 16 (64);" in setup


def test_table4_cells_hold_ours_beside_the_papers(quick: QuickRun) -> None:
    """Table 4: for every case, task and statistic, "ours (paper)" with both numbers exact."""
    t4 = quick.paper["table4_metric_statistics"]
    for case, loss in CASES:
        key = f"{case}-{loss}"
        for task in ("push", "pull"):
            ours = [v for v in quick.results["metrics"][key]["test"][task]["pcc"] if v is not None]
            cell = f"{max(ours):.4f} {_paper(t4['pcc'][task][key][0])}"
            assert cell in quick.report, cell
            for stat in range(3):
                assert _paper(t4["rmse"][task][key][stat]) in quick.report


def test_tables_5_to_7_print_every_paper_number(quick: QuickRun) -> None:
    """Tables 5, 6 and 7: each of the paper's numbers appears next to one of ours."""
    p = quick.paper
    numbers = [*p["table5_case_IIIA_rmse_physical_units"]["push"]]
    numbers += p["table5_case_IIIA_rmse_physical_units"]["pull"]
    for task in ("push", "pull"):
        for metric in ("pcc", "rmse"):
            numbers += p["table6_offline_vs_realtime"][task][metric]["offline"]
            numbers += p["table6_offline_vs_realtime"][task][metric]["realtime"]
        numbers += p["table7_rcnn_vs_armax_pcc"][task]["RCNN_IIIA"]
        numbers += p["table7_rcnn_vs_armax_pcc"][task]["ARMAX"]
    missing = [v for v in numbers if _paper(v) not in quick.report]
    assert not missing
    rel = p["table6_offline_vs_realtime"]["push"]["rmse"]["rel_error_pct"]
    assert all(f"({v:.2f})" in quick.report for v in rel)


def test_figures_decode_and_are_linked(quick: QuickRun) -> None:
    """Every PNG of the report exists, decodes to a real image and is linked from report.md."""
    for name in FIGURES.values():
        with Image.open(quick.out / name) as img:
            img.load()
            assert img.format == "PNG" and img.width > 400 and img.height > 300
        assert f"]({name})" in quick.report


def test_stage_one_is_trained_once_and_shared(quick: QuickRun) -> None:
    """Cases II and III and the other cells carry the very CNN weights of III-A's stage 1."""
    models = quick.results["models"]
    first = Path(models["III-A"]["path"])
    reference = load_file(first.with_name(first.name + ".safetensors"))
    backbone = {k: v for k, v in reference.items() if k.startswith("backbone.")}
    assert backbone
    shared = [f"{c}-{lo}" for c, lo in CASES if c != "I" and (c, lo) != ("III", "A")]
    shared += [f"III-A {cell}" for cell in CELLS[1:]]
    for key in shared:
        assert models[key]["cnn_reused_from"] == str(first), key
        path = Path(models[key]["path"])
        tensors = load_file(path.with_name(path.name + ".safetensors"))
        assert all(np.array_equal(tensors[k], v) for k, v in backbone.items()), key
        assert not (Path(f"{path}.run") / "cnn.safetensors").exists(), f"{key} trained a CNN"
    assert models["III-A gru"]["plan"]["model"]["cell"] == "gru"


def test_the_cell_comparison_gives_both_lstms_the_presets_peepholes(quick: QuickRun) -> None:
    """The LSTM-CIFG and vanilla LSTM arms share the preset's peephole choice (the quick
    preset's: off), the GRU has none, and section 6 says so."""
    models = quick.results["models"]
    arms = {k: models[k]["plan"]["model"]["peephole"] for k in ("III-A", "III-A lstm", "III-A gru")}
    assert arms == {"III-A": False, "III-A lstm": False, "III-A gru": False}
    cells = quick.report[quick.report.find("## 6. ") :]
    assert "Peepholes off in both the LSTM-CIFG and the vanilla LSTM (the `quick` preset's" in cells
    assert "the GRU has none" in cells


def test_zero_noise_reproduces_the_clean_scores(quick: QuickRun) -> None:
    """The noise sweep at sigma = 0 gives exactly the clean test metrics of the same models."""
    noise = quick.results["noise"]
    assert noise["sigmas"][0] == 0.0
    for key in ("III-A", "I-A", "armax"):
        for task in ("push", "pull"):
            clean = quick.results["metrics"][key]["test"][task]
            assert noise["models"][key][0][task]["pcc"] == clean["pcc"]


def test_tool_noise_is_seeded_per_episode_and_sigma() -> None:
    """The same (seed, episode, sigma) draws the same noise; another episode draws other."""
    a = tool_noise(50, 0.2, seed=0, episode_index=3)
    assert np.array_equal(a, tool_noise(50, 0.2, seed=0, episode_index=3))
    assert not np.array_equal(a, tool_noise(50, 0.2, seed=0, episode_index=4))
    assert a.shape == (50, 8) and 0.15 < a[:, [0, 1, 2, 7]].std() < 0.25
    # the paper's tool data [P, s] only: the shaft axis and roll stay clean
    assert not a[:, 3:7].any() and a[:, [0, 1, 2, 7]].all()
    assert not tool_noise(10, 0.0, 0, 0).any()


def test_smoothed_velocity_follows_a_ramp_and_damps_noise_as_its_formula_says() -> None:
    """A ramp's smoothed derivative settles on gain x slope (0 at the first step); on white
    noise its std is alpha sigma sqrt(2 / (2 - alpha)), against sqrt(2) sigma unsmoothed."""
    t = np.arange(200, dtype=float)
    ramp = np.column_stack([0.01 * t, -0.02 * t, np.zeros(200)])
    v = smoothed_velocity(ramp, 20.0, 0.25)
    assert np.all(v[0] == 0.0)
    assert v[-1] == pytest.approx([0.2, -0.4, 0.0], abs=1e-5)
    rng = np.random.default_rng(0)
    noise = rng.normal(0.0, 0.1, size=(40_000, 3))
    std = smoothed_velocity(noise, 1.0, 0.25).std()
    assert std == pytest.approx(0.25 * 0.1 * np.sqrt(2.0 / 1.75), rel=0.03)
    assert smoothed_velocity(noise, 1.0, 1.0).std() == pytest.approx(0.1 * np.sqrt(2.0), rel=0.03)
    with pytest.raises(ValueError, match="alpha"):
        smoothed_velocity(noise, 1.0, 0.0)


def test_noise_sweep_has_the_smoothed_variant_for_models_with_velocity_inputs(
    quick: QuickRun,
) -> None:
    noise = quick.results["noise"]
    assert noise["columns"] == [0, 1, 2, 7] and noise["velocity_smoothing"] == 0.25
    has_velocity = {
        k
        for k in ("III-A", "I-A")
        if quick.results["models"][k]["plan"]["model"].get("tool_velocity_gain")
    }
    assert set(noise["smoothed"]) == has_velocity and "armax" not in noise["smoothed"]
    for key in has_velocity:
        assert len(noise["smoothed"][key]) == len(noise["sigmas"])


def test_relative_error_is_positive_when_real_time_is_worse() -> None:
    """Table 6's convention: a lower PCC or a higher RMSE in real time is a positive error."""
    assert relative_error_pct([0.5], [0.4], higher_is_better=True) == pytest.approx([20.0])
    assert relative_error_pct([0.5], [0.6], higher_is_better=False) == pytest.approx([20.0])
    assert relative_error_pct([0.0, None], [0.3, 0.1], higher_is_better=True) == [None, None]


def test_reusing_a_cnn_refuses_a_split_that_leaks(quick: QuickRun, tmp_path: Path) -> None:
    """A CNN whose training episodes this run would hold out is refused, naming the fix."""
    model = quick.results["models"]["III-A"]
    train_ids = json.loads(Path(model["path"] + ".json").read_text())["meta"]["data"]["train"]
    data = Path(quick.results["data"]["train"]["dir"])
    opts = TrainOptions(
        data_dir=data,
        out=tmp_path / "leak",
        case="II",
        preset="quick",
        preprocessing="realtime",
        reuse_cnn=Path(model["path"]),
        test_episodes=(train_ids[0],),
        progress=False,
    )
    with pytest.raises(ValueError, match="were training episodes of its CNN"):
        train(opts)
    with pytest.raises(ValueError, match="learnt from realtime frames"):
        train(dataclasses.replace(opts, test_episodes=None, preprocessing="offline"))


def test_full_run_needs_data(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """Without --quick, --data is required: exit code 2 and a message saying so."""
    assert main(["experiments", "--out", str(tmp_path)]) == 2
    assert "--data is required" in capsys.readouterr().err


def test_test_data_without_both_tasks_is_refused_before_training(
    quick: QuickRun, tmp_path: Path
) -> None:
    """A --test-data folder with no episodes, or with pushes only, is refused when the study
    is set up, before any model is trained (the report scores both tasks)."""
    data = Path(quick.results["data"]["train"]["dir"])
    (tmp_path / "empty").mkdir()
    (tmp_path / "push").mkdir()
    for path in data.glob("*.h5"):
        if read_episode(path).meta.task == "push":
            (tmp_path / "push" / path.name).symlink_to(path)
    for folder, has in (("empty", "none"), ("push", "push")):
        opts = ExperimentOptions(
            out_dir=tmp_path / "out",
            work_dir=tmp_path / "work",
            data_dir=data,
            test_dir=tmp_path / folder,
        )
        with pytest.raises(ValueError, match=f"needs push and pull episodes.*it has {has}$"):
            Study(opts, log=lambda line: None)
    assert not (tmp_path / "work").exists()


@pytest.mark.parametrize("form", ["stem", ".json", ".safetensors"])
def test_reuse_cnn_takes_every_path_form_of_train(
    quick: QuickRun, tmp_path: Path, form: str
) -> None:
    """--reuse-cnn accepts the model's stem or either of its files, as `train --reuse-cnn`
    does: the study reuses (and scores as "shipped") the same stem whichever is given."""
    stem = Path(quick.results["models"]["III-A"]["path"])
    given = stem if form == "stem" else stem.with_name(stem.name + form)
    data = Path(quick.results["data"]["train"]["dir"])
    opts = ExperimentOptions(
        out_dir=tmp_path / "out", work_dir=tmp_path / "work", data_dir=data, reuse_cnn=given
    )
    study = Study(opts, log=lambda line: None)
    assert study.cnn_from == stem
    assert study.models["shipped"].path == stem and study.models["shipped"].meta["label"]


def test_bad_arguments_are_refused_before_any_work(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    no_cuda: None,
) -> None:
    """An --out or --work that is a file exits 2 naming it, a negative seed, an unusable
    device or zero threads exit 2 naming the option: before any episode is written or read."""

    def not_reached(*args: object, **kw: object) -> None:
        raise AssertionError("the study started before the arguments were checked")

    monkeypatch.setattr(runner, "Study", not_reached)
    afile = tmp_path / "afile"
    afile.write_text("keep")
    ok = ["--out", str(tmp_path / "o"), "--work", str(tmp_path / "w")]
    for flag in ("--out", "--work"):
        argv = ["experiments", "--quick", *ok, flag, str(afile)]
        assert main(argv) == 2
        assert f"{flag} {afile}: exists and is not a folder" in capsys.readouterr().err
    for words, message in (
        ("--seed -1", "argument --seed: must be >= 0, got -1"),
        ("--device cuda", "argument --device: 'cuda': CUDA is not available in this torch build"),
        ("--threads 0", "argument --threads: must be >= 1, got 0"),
    ):
        with pytest.raises(SystemExit) as stop:
            main(["experiments", "--quick", *ok, *words.split()])
        assert stop.value.code == 2 and message in capsys.readouterr().err
    assert afile.read_text() == "keep" and not (tmp_path / "w").exists()

"""Tests of the paper's metrics (PCC, RMSE, MRE) and of `estimator evaluate`."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from estimator.cli import main
from estimator.estimators.rcnn import load_rcnn
from estimator.evaluation import evaluate as evaluation
from estimator.evaluation.evaluate import select_episodes
from estimator.experiments.synthetic import write_synthetic_episodes
from estimator.model_info import describe_model
from estimator.signal_metrics import json_floats, mre, pcc, rmse, signal_metrics, summary
from estimator.training.options import TrainOptions
from estimator.training.trainer import train
from tests.estimator.test_dataset import damage_frames

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest: one torch thread

# ------------------------------------------------------------------------------ metrics


def cli(words: str, **options: object) -> int:
    """`estimator WORDS --key value ...` in process; option names take - for _."""
    args = words.split()
    for key, value in options.items():
        args += [f"--{key.replace('_', '-')}", str(value)]
    return main(args)


def test_pcc_of_perfect_inverted_and_constant_signals() -> None:
    """PCC is 1 for a scaled copy, -1 for an inverted one, 0 for a constant estimate of a
    varying target and NaN for a constant target (docs/metrics.md's rule)."""
    y = np.sin(np.linspace(0, 6, 50))[:, None] * np.array([1.0, 2.0, 3.0, 0.0])
    y_hat = np.column_stack([3 * y[:, 0] + 1, -y[:, 1], np.zeros(50), y[:, 0]])
    r = pcc(y, y_hat)
    assert r[0] == pytest.approx(1.0) and r[1] == pytest.approx(-1.0)
    assert r[2] == 0.0 and math.isnan(r[3])


def test_rmse_and_mre_by_hand() -> None:
    """RMSE per component and the paper's MRE (eq. 11, delta = 1e-3) on worked numbers."""
    y = np.array([[0.0, 0.0], [1.0, 2.0]])
    y_hat = np.array([[3.0, -1.0], [1.0, 0.0]])
    # errors (3, -1), (0, -2): RMSE = (sqrt(9/2), sqrt(5/2)); MRE = mean(4, 2) / 1e-3 = 3000
    assert np.allclose(rmse(y, y_hat), [math.sqrt(4.5), math.sqrt(2.5)])
    assert mre(y, y_hat) == pytest.approx(3000.0)
    assert mre(y, y_hat, delta=1.0) == pytest.approx(3.0)
    m = signal_metrics(y, y_hat)
    assert m.n_samples == 2 and m.mre == pytest.approx(3000.0)


def test_metrics_refuse_mismatched_shapes_and_write_json_nulls() -> None:
    """Shapes must agree; NaN becomes null so metrics files are valid JSON."""
    with pytest.raises(ValueError, match="shape"):
        rmse(np.zeros((3, 6)), np.zeros((4, 6)))
    assert json_floats([1.0, math.nan, math.inf]) == [1.0, None, None]
    s = summary(np.zeros((5, 6)), np.zeros((5, 6)))
    assert s["pcc"] == [None] * 6 and s["pcc_mean"] is None and s["rmse_normalized_mean"] == 0.0
    json.dumps(s, allow_nan=False)


def test_episode_mean_pcc_ignores_the_amplitude_of_each_episode() -> None:
    """Two episodes whose force is the estimate times 1 and times 5 (a stiffer tissue): the
    pooled PCC falls below 1, each episode's PCC and their mean stay 1; a component whose
    truth is constant in one episode is averaged over the other episode only, one whose
    estimate alone is constant counts with PCC 0 (signal_metrics' rule)."""
    from estimator.evaluation.evaluate import EpisodePrediction, group_metrics

    t = np.linspace(0.0, 4.0, 200)
    shape = np.column_stack([np.sin(t), np.cos(t), -np.abs(np.sin(2 * t))] + [np.sin(3 * t)] * 3)
    preds = []
    for k, gain in enumerate((1.0, 5.0)):
        target, est = gain * shape, shape.copy()
        if k == 1:
            target[:, 5] = 0.3  # constant truth: no PCC for Tz in this episode
            est[:, 4] = 0.0  # constant estimate of a varying Ty: PCC 0 in this episode
        preds.append(EpisodePrediction(f"e{k}", "push", t, target, est, target, est))
    m = group_metrics(preds)
    assert m["pcc"][2] < 0.95  # pooled: the amplitude mismatch between episodes counts
    assert m["pcc_episode_mean"][:4] == pytest.approx([1.0] * 4)
    assert m["pcc_episode_mean"][4] == pytest.approx(0.5)  # (1 + 0) / 2
    assert m["pcc_episode_mean"][5] == pytest.approx(1.0)  # from episode e0 alone
    json.dumps(m, allow_nan=False)


# ------------------------------------------------------------------------------ evaluate


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("eval")
    data = root / "data"
    write_synthetic_episodes(data, n_episodes=4, n_samples=100)
    out = root / "model" / "rcnn"
    assert train(TrainOptions(data_dir=data, out=out, preset="quick", progress=False)).completed
    return data, out


def test_evaluate_writes_metrics_for_push_pull_and_all(
    setup: tuple[Path, Path], tmp_path: Path
) -> None:
    """metrics.json has PCC, RMSE [N, N m], RMSE (+/-5) and MRE per group, plus readable PNGs."""
    data, model = setup
    tables = tmp_path / "tables.json"
    tables.write_text(
        json.dumps(
            {
                "table7_rcnn_vs_armax_pcc": {
                    "push": {"RCNN_IIIA": [0.5] * 6},
                    "pull": {"RCNN_IIIA": [0.6] * 6},
                }
            }
        )
    )
    out = tmp_path / "eval"
    rc = cli("evaluate --no-progress", model=model, data=data, out=out, paper_tables=tables)
    assert rc == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["mode"] == "realtime" and doc["preprocessing"].startswith("realtime")
    scale = np.asarray(load_rcnn(model).scaling.wrench_scale)
    for group in ("push", "pull", "all"):
        m = doc[group]
        assert all(len(m[k]) == 6 for k in ("pcc", "rmse", "rmse_normalized"))
        # RMSE on the +/-5 scale is the physical RMSE times each component's scale.
        assert np.allclose(m["rmse_normalized"], np.asarray(m["rmse"]) * scale)
        assert m["mre"] > 0
    assert doc["all"]["n_samples"] == doc["push"]["n_samples"] + doc["pull"]["n_samples"]
    held = json.loads(model.with_suffix(".json").read_text())["meta"]["data"]["heldout"]
    assert doc["episodes"]["ids"] == held  # auto: the held-out episodes only
    assert doc["paper"]["table7_pcc"]["push"] == [0.5] * 6
    assert len(doc["plots"]) == 5
    for name in doc["plots"]:
        assert (out / name).stat().st_size > 20_000  # a drawn figure, not an empty canvas


def test_evaluate_offline(
    setup: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--offline uses the whole-sequence preprocessing and says so in metrics.json; a model
    evaluated on other space-time frames than it learned from (this one learned from offline
    frames, the default of `estimator train`) gets a note saying so, in metrics.json and on
    stderr, and one evaluated on its own frames none."""
    data, model = setup
    out = tmp_path / "offline"
    rc = cli("evaluate --offline --no-progress --no-plots", model=model, data=data, out=out)
    assert rc == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["mode"] == "offline" and doc["preprocessing"].startswith("offline")
    assert doc["all"]["n_episodes"] == 2 and len(doc["all"]["pcc"]) == 6
    assert doc["preprocessing_mismatch"] is None and "note:" not in capsys.readouterr().err
    out = tmp_path / "realtime"
    assert cli("evaluate --no-progress --no-plots", model=model, data=data, out=out) == 0
    note = json.loads((out / "metrics.json").read_text())["preprocessing_mismatch"]
    assert "learned from offline" in note and "--offline" in note
    assert note in capsys.readouterr().err


def test_episode_selection(setup: tuple[Path, Path]) -> None:
    """auto and test pick the model's held-out episodes, all every file of the directory."""
    data, model = setup
    info = describe_model(model)
    assert info.estimator == "rcnn" and len(info.heldout) == 2
    for selection in ("auto", "test"):
        paths, _ = select_episodes(data, info, selection)
        assert sorted(p.stem for p in paths) == sorted(info.heldout)
    paths, reason = select_episodes(data, info, "all")
    assert len(paths) == 4 and "all" in reason


def test_evaluate_reports_a_bad_model(
    setup: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A missing model, or a file that is not one, ends with exit code 2 and a message naming
    the file; nothing is written."""
    data, _ = setup
    rc = cli("evaluate", model=tmp_path / "none", data=data, out=tmp_path / "o")
    err = capsys.readouterr().err
    assert rc == 2 and f"{tmp_path / 'none'}: no model file" in err
    assert err.count(str(tmp_path / "none.json")) == 1  # one candidate, named once
    notes = tmp_path / "notes.txt"
    notes.write_text("not a model")
    rc = cli("evaluate", model=notes, data=data, out=tmp_path / "o")
    err = capsys.readouterr().err
    assert rc == 2 and f"{notes}: not a model file" in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("mode", ["--realtime", "--offline"])
def test_evaluate_refuses_damaged_frames_by_name(
    setup: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str], mode: str
) -> None:
    """Damaged frames in an episode end `evaluate` (streamed or offline) with exit 2 and a
    message naming the file; nothing is written."""
    data, model = setup
    hurt = tmp_path / "data"
    shutil.copytree(data, hurt)
    for path in hurt.glob("*.h5"):
        damage_frames(path)
    out = tmp_path / "eval"
    rc = cli(f"evaluate {mode} --no-progress --no-plots", model=model, data=hurt, out=out)
    err = capsys.readouterr().err
    assert rc == 2 and f"{hurt}/" in err and ".h5: damaged frames of camera 0" in err
    assert not out.exists()


def test_evaluate_checks_out_device_and_threads_before_scoring(
    setup: tuple[Path, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    no_cuda: None,
) -> None:
    """An --out that is (or lies inside) a file exits 2 naming it, a device this torch build
    cannot run on or fewer than one thread exit 2 naming the option: all before any episode
    is scored."""
    data, model = setup

    def not_reached(*args: object, **kw: object) -> None:
        raise AssertionError("an episode was scored before the arguments were checked")

    monkeypatch.setattr(evaluation, "predict_streaming", not_reached)
    monkeypatch.setattr(evaluation, "predict_offline", not_reached)
    afile = tmp_path / "afile"
    afile.write_text("keep")
    for out, reason in ((afile, "exists and is not a folder"), (afile / "sub", "is a file")):
        for mode in ("--realtime", "--offline"):
            rc = cli(f"evaluate {mode} --no-progress", model=model, data=data, out=out)
            err = capsys.readouterr().err
            assert rc == 2 and f"--out {out}: " in err and reason in err
    assert afile.read_text() == "keep"
    base = ["evaluate", "--model", str(model), "--data", str(data), "--out", str(tmp_path / "o")]
    for words, message in (
        ("--device cuda", "argument --device: 'cuda': CUDA is not available in this torch build"),
        ("--device bogus", "argument --device: 'bogus': not a torch device"),
        ("--threads 0", "argument --threads: must be >= 1, got 0"),
    ):
        with pytest.raises(SystemExit) as stop:
            main([*base, *words.split()])
        assert stop.value.code == 2 and message in capsys.readouterr().err
    with pytest.raises(ValueError, match="device 'cuda': CUDA is not available"):
        evaluation.evaluate(model, data, tmp_path / "o", device="cuda")
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------------------ bootstrap


def _episodes(rng: np.random.Generator, gains: list[float], noise: float) -> list[tuple]:
    """(target, estimate) pairs: a shared shape times a per-episode gain, plus noise."""
    out = []
    for k, g in enumerate(gains):
        t = np.linspace(0.0, 3.0, 60 + 7 * k)
        y = g * np.column_stack([np.sin(t + j) for j in range(6)]) + k
        out.append((y, y + noise * rng.normal(size=y.shape)))
    return out


def test_pooled_pcc_from_moments_equals_pcc_of_the_concatenated_samples() -> None:
    """Moments combine exactly: pooled PCC of episodes counted w times each equals the PCC of
    the samples repeated that often; the BCa interval holds the point estimate and is
    seeded."""
    from estimator.evaluation.bootstrap import episode_moments, pcc_interval, pooled_pcc

    rng = np.random.default_rng(1)
    eps = _episodes(rng, [1.0, 3.0, 0.5, 2.0, 1.5], noise=0.5)
    moments = [episode_moments(y, h) for y, h in eps]
    both = [np.concatenate([e[i] for e in eps]) for i in (0, 1)]
    np.testing.assert_allclose(pooled_pcc(moments), pcc(*both), atol=1e-12)
    w = np.array([2, 0, 1, 0, 2])
    rep = [
        np.concatenate([e[i] for e, k in zip(eps, w, strict=True) for _ in range(k)])
        for i in (0, 1)
    ]
    np.testing.assert_allclose(pooled_pcc(moments, w), pcc(*rep), atol=1e-12)
    np.testing.assert_allclose(pooled_pcc(moments, np.stack([w, w]))[1], pcc(*rep), atol=1e-12)
    ci = pcc_interval(moments, resamples=500, seed=3)
    point = pooled_pcc(moments)
    assert ci.shape == (6, 2) and np.all(ci[:, 0] < point) and np.all(point < ci[:, 1])
    np.testing.assert_array_equal(ci, pcc_interval(moments, resamples=500, seed=3))


def test_paired_difference_of_an_estimator_with_itself_and_with_a_worse_one() -> None:
    """A against itself: difference 0, interval [0, 0], never ahead; against a noisier copy:
    ahead in every resample; other episodes are refused."""
    from estimator.evaluation.bootstrap import episode_moments, paired_difference

    rng = np.random.default_rng(2)
    eps = _episodes(rng, [1.0, 2.0, 1.0, 3.0, 1.0, 2.0], noise=0.1)
    a = [episode_moments(y, h) for y, h in eps]
    same = paired_difference(a, a, resamples=300)
    assert np.all(same.difference == 0) and np.all(same.interval == 0)
    assert np.all(same.share_a_better == 0)
    worse = [episode_moments(y, h + 2.0 * rng.normal(size=h.shape)) for y, h in eps]
    r = paired_difference(a, worse, resamples=300)
    assert np.all(r.difference > 0) and np.all(r.interval[:, 0] > 0)
    assert np.all(r.share_a_better == 1.0) and r.episodes == 6 and r.resamples == 300
    with pytest.raises(ValueError, match="not the same"):
        paired_difference(a, worse[::-1], resamples=10)
    with pytest.raises(ValueError, match="not the same"):
        paired_difference(a, worse[:-1], resamples=10)


def test_compare_two_evaluations_on_the_command_line(
    setup: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """evaluate stores episode moments and a pcc_ci95 per group; compare of a model with
    itself prints a zero difference and a JSON line; a foreign or other-episode file is
    refused with exit code 2 and its name."""
    data, model = setup
    for name in ("a", "b"):
        assert (
            cli("evaluate --no-progress --no-plots", model=model, data=data, out=tmp_path / name)
            == 0
        )
    doc = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert len(doc["all"]["pcc_ci95"]) == 6 and "moments" in doc["per_episode"][0]
    capsys.readouterr()
    assert cli(f"compare {tmp_path / 'a'} {tmp_path / 'b' / 'metrics.json'}", resamples=200) == 0
    out = capsys.readouterr().out
    res = json.loads(out.strip().splitlines()[-1])
    assert res["all"]["difference"][2] == 0.0 and res["resamples"] == 200
    assert "A ahead" in out
    bad = tmp_path / "bad.json"
    bad.write_text('{"per_episode": []}')
    assert cli(f"compare {tmp_path / 'a'} {bad}") == 2
    assert "bad.json" in capsys.readouterr().err
    other = json.loads((tmp_path / "b" / "metrics.json").read_text())
    other["per_episode"] = other["per_episode"][:1]
    (tmp_path / "c.json").write_text(json.dumps(other))
    assert cli(f"compare {tmp_path / 'a'} {tmp_path / 'c.json'}") == 2
    assert "other episodes" in capsys.readouterr().err


def test_compare_gives_no_interval_for_a_group_of_too_few_episodes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A group of fewer than MIN_EPISODES episodes gets n/a for the interval and the share
    (null in the JSON) and a note saying why; a larger group gets both."""
    from estimator.evaluation.bootstrap import MIN_EPISODES, episode_moments

    rng = np.random.default_rng(3)
    eps = _episodes(rng, [1.0, 2.0, 1.0, 3.0, 2.0], noise=0.1)
    tasks = ["push", "push", "push", "push", "pull"]  # 4 push episodes, 1 pull
    assert tasks.count("pull") < MIN_EPISODES <= tasks.count("push")
    for name, extra in (("a", 0.0), ("b", 1.0)):
        rows = [
            {
                "episode_id": f"e{k}",
                "task": task,
                "moments": episode_moments(y, h + extra * rng.normal(size=h.shape)).to_dict(),
            }
            for k, ((y, h), task) in enumerate(zip(eps, tasks, strict=True))
        ]
        (tmp_path / f"{name}.json").write_text(json.dumps({"per_episode": rows}))
    capsys.readouterr()
    assert cli(f"compare {tmp_path / 'a.json'} {tmp_path / 'b.json'}", resamples=200) == 0
    out = capsys.readouterr().out
    res = json.loads(out.strip().splitlines()[-1])
    assert len(res["push"]["interval95"]) == 6 and len(res["push"]["share_a_better"]) == 6
    assert res["pull"]["interval95"] is None and res["pull"]["share_a_better"] is None
    assert "too few for an episode bootstrap" in res["pull"]["note"] and "note" not in res["push"]
    pull = out.split("pull (1 episodes)")[1].split("all (")[0]
    assert "%" not in pull and pull.count("n/a") == 12 and "note: 1 episode(s)" in pull
    assert len(res["pull"]["difference"]) == 6  # the point difference is still given


def test_pcc_interval_is_null_below_the_bootstrap_minimum() -> None:
    """A group of fewer than bootstrap.MIN_EPISODES episodes has nothing to resample: its
    pcc_ci95 is null (as compare's interval), not a zero-width interval that claims
    certainty; from the minimum on, the interval holds the pooled PCC."""
    from estimator.evaluation.bootstrap import MIN_EPISODES
    from estimator.evaluation.evaluate import EpisodePrediction, group_metrics

    rng = np.random.default_rng(0)

    def episode(k: int) -> EpisodePrediction:
        y = rng.normal(size=(50, 6)) * (1 + k)
        yh = y + rng.normal(scale=0.5, size=y.shape)
        return EpisodePrediction(f"e{k}", "push", np.arange(50) * 0.02, y, yh, y / 5, yh / 5)

    few = group_metrics([episode(k) for k in range(MIN_EPISODES - 1)])
    assert few["pcc_ci95"] == [[None, None]] * 6
    enough = group_metrics([episode(k) for k in range(MIN_EPISODES + 3)])
    for (lo, hi), r in zip(enough["pcc_ci95"], enough["pcc"], strict=True):
        assert lo is not None and hi is not None and lo <= r <= hi


def test_evaluate_refuses_bad_paper_tables_before_scoring(
    setup: tuple[Path, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A --paper-tables file that is missing, not JSON or not an object of tables exits 2
    naming it, before any episode is scored; nothing is written."""
    data, model = setup

    def not_reached(*args: object, **kw: object) -> None:
        raise AssertionError("an episode was scored before the tables were read")

    monkeypatch.setattr(evaluation, "predict_streaming", not_reached)
    (tmp_path / "list.json").write_text("[1]")
    (tmp_path / "empty.json").write_text("")
    for name, reason in (
        ("none.json", "paper tables not found"),
        ("list.json", "expected a JSON object"),
        ("empty.json", "not a readable JSON file"),
    ):
        tables = tmp_path / name
        rc = cli(
            "evaluate --no-progress",
            model=model,
            data=data,
            out=tmp_path / "o",
            paper_tables=tables,
        )
        assert rc == 2 and f"{tables}: {reason}" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_non_finite_estimates_leave_standard_json(
    setup: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An estimator that returns NaN gives a metrics.json a strict JSON parser reads: every
    undefined number, per episode too, is null."""
    data, model = setup
    real = evaluation.predict_streaming

    def nan_estimates(*args: object, **kw: object) -> np.ndarray:
        out = real(*args, **kw)  # type: ignore[arg-type]
        out[len(out) // 2] = np.nan
        return out

    monkeypatch.setattr(evaluation, "predict_streaming", nan_estimates)
    out = tmp_path / "eval"
    assert cli("evaluate --no-progress --no-plots", model=model, data=data, out=out) == 0
    text = (out / "metrics.json").read_text()

    def refuse(token: str) -> None:
        raise ValueError(f"non-standard JSON token {token}")

    doc = json.loads(text, parse_constant=refuse)
    assert doc["per_episode"][0]["mre"] is None and doc["push"]["mre"] is None


def test_an_interrupted_evaluation_leaves_no_earlier_metrics_beside_its_plots(
    setup: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An evaluation stopped while it writes its plots leaves no metrics.json (an earlier
    run's would describe another model than the plots beside it)."""
    data, model = setup
    out = tmp_path / "eval"
    out.mkdir()
    (out / "metrics.json").write_text('{"estimator": "armax"}')

    def stopped(*args: object, **kw: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluation, "_plots", stopped)
    with pytest.raises(KeyboardInterrupt):
        evaluation.evaluate(model, data, out, progress=False)
    assert not (out / "metrics.json").exists()

"""Tests of the ARMAX baseline: identification, simulation, JSON files, estimator, CLI."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from estimator.cli import main
from estimator.data.episode_file import read_episode
from estimator.estimators.armax import (
    ArmaxEstimator,
    ArmaxModel,
    ArmaxOrders,
    ArmaxSimulator,
    _stabilize,
)
from estimator.estimators.rcnn import SignalScaling
from estimator.evaluation.evaluate import observations
from estimator.exceptions import ModelFileError
from estimator.registry import create
from tests.estimator.test_training import write_synthetic_episodes

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest: one torch thread

A_TRUE = np.array([-1.2, 0.5])  # poles 0.6 +/- 0.37j: stable
C_TRUE = np.array([0.4, 0.1])
D_TRUE = 0.3


def cli(words: str, **options: object) -> int:
    """`estimator WORDS --key value ...` in process; option names take - for _."""
    args = words.split()
    for key, value in options.items():
        args += [f"--{key.replace('_', '-')}", str(value)]
    return main(args)


def _armax_data(rng: np.random.Generator, b: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """One episode of y = ARMAX(A_TRUE, b, C_TRUE) driven by white inputs, copied to 6 outputs."""
    u = rng.normal(0.0, 1.0, (n, 8))
    e = rng.normal(0.0, 0.1, n)
    y = np.zeros(n)
    for t in range(n):
        acc = D_TRUE + e[t]
        for i in range(2):
            if t - 1 - i >= 0:
                acc += -A_TRUE[i] * y[t - 1 - i] + C_TRUE[i] * e[t - 1 - i]
            if t - i >= 0:
                acc += b[:, i] @ u[t - i]
        y[t] = acc
    return u, np.repeat(y[:, None], 6, axis=1)


@pytest.fixture(scope="module")
def known() -> tuple[ArmaxModel, np.ndarray, np.random.Generator]:
    rng = np.random.default_rng(0)
    b = rng.normal(0.0, 1.0, (8, 2))
    eps = [_armax_data(rng, b, 800) for _ in range(3)]
    model = ArmaxModel.fit([u for u, _ in eps], [y for _, y in eps], SignalScaling.from_mapping({}))
    return model, b, rng


def test_fit_recovers_known_coefficients(known: tuple[ArmaxModel, np.ndarray, object]) -> None:
    """Hannan-Rissanen recovers A, B and d of a simulated ARMAX(2, 2, 2) system."""
    model, b, _ = known
    assert np.allclose(model.a[0], A_TRUE, atol=0.02)
    assert np.allclose(model.b[0], b, atol=0.03)
    assert abs(model.d[0] - D_TRUE) < 0.03
    assert abs(model.c[0][0] - C_TRUE[0]) < 0.15  # the innovations are only estimated
    assert not any(model.stabilized)


def test_simulation_follows_a_fresh_record(known: tuple[ArmaxModel, np.ndarray, object]) -> None:
    """Simulated from inputs alone, the fitted model tracks new data of the same system."""
    model, b, rng = known
    assert isinstance(rng, np.random.Generator)
    u, y = _armax_data(rng, b, 300)
    y_hat = model.simulate(u)
    assert np.corrcoef(y_hat[50:, 0], y[50:, 0])[0, 1] > 0.99


def test_stepping_equals_batch_simulation(known: tuple[ArmaxModel, np.ndarray, object]) -> None:
    """The streaming simulator gives the batch simulation, and reset() restarts it."""
    model, _, _ = known
    u = np.random.default_rng(1).normal(size=(50, 8))
    sim = ArmaxSimulator(model)
    stepped = np.stack([sim.step(x) for x in u])
    assert np.allclose(stepped, model.simulate(u), atol=1e-12)
    sim.reset()
    assert np.allclose(sim.step(u[0]), stepped[0])


def test_unstable_roots_are_pulled_inside() -> None:
    """An A(q) with a root outside the unit circle is made stable; a stable one is kept."""
    a, moved = _stabilize(np.array([-2.5, 1.0]), 0.99)  # roots 2 and 0.5
    assert moved and np.all(np.abs(np.roots(np.concatenate([[1.0], a]))) <= 0.99 + 1e-9)
    same, moved = _stabilize(A_TRUE, 0.99)
    assert not moved and np.array_equal(same, A_TRUE)


def test_json_round_trip(known: tuple[ArmaxModel, np.ndarray, object], tmp_path: Path) -> None:
    """A saved model is plain JSON and loads back with identical coefficients."""
    model, _, _ = known
    path = model.save(tmp_path / "armax", meta={"note": "test"})
    assert path == tmp_path / "armax.json"
    doc = json.loads(path.read_text())
    assert doc["format"] == "haptic-rcnn-teleop/armax" and doc["meta"] == {"note": "test"}
    back = ArmaxModel.load(tmp_path / "armax")
    for name in ("a", "b", "c", "d"):
        assert np.array_equal(getattr(back, name), getattr(model, name))
    assert back.orders == model.orders


def test_orders_parse_and_validate() -> None:
    """ "na,nb,nc[,nk]" parses; negative or malformed orders are refused."""
    assert ArmaxOrders.parse("3,1,0,2") == ArmaxOrders(na=3, nb=1, nc=0, nk=2)
    for text in ("2,2", "a,b,c", "2,0,2", "-1,2,2"):
        with pytest.raises(ValueError, match="armax"):
            ArmaxOrders.parse(text)


def test_missing_or_foreign_model_is_a_model_file_error(tmp_path: Path) -> None:
    """`armax` without a model, with a missing file or with another format raises."""
    with pytest.raises(ModelFileError, match="model=PATH"):
        create("armax")
    with pytest.raises(ModelFileError, match="not found"):
        create("armax", model=str(tmp_path / "none"))
    (tmp_path / "x.json").write_text(json.dumps({"format": "haptic-rcnn-teleop/model"}))
    with pytest.raises(ModelFileError, match="format"):
        create("armax", model=str(tmp_path / "x.json"))


def test_train_and_evaluate_armax_from_the_cli(tmp_path: Path) -> None:
    """`estimator train --case armax` fits on the training split; the estimator streams it."""
    data = tmp_path / "data"
    write_synthetic_episodes(data, n_episodes=4, n_samples=100, size_px=32)
    out = tmp_path / "armax"
    assert cli("train --case armax", data=data, out=out) == 0
    doc = json.loads((tmp_path / "armax.json").read_text())
    held = doc["meta"]["data"]["heldout"]
    assert held and set(held).isdisjoint(doc["meta"]["data"]["train"])
    assert len(doc["meta"]["heldout_metrics"]["pcc"]) == 6
    est = create("armax", model=str(out))
    assert isinstance(est, ArmaxEstimator)
    ep = read_episode(data / f"{held[0]}.h5")
    est.reset()
    w = np.stack([est.update(o) for o in observations(ep, use_video=False)])
    u = est.scaling.normalize_tool(ep.x_tool)
    assert np.allclose(est.scaling.normalize_wrench(w), est.model.simulate(u), atol=1e-9)
    rc = cli("evaluate --no-progress --no-plots", model=out, data=data, out=tmp_path / "eval")
    assert rc == 0
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert metrics["estimator"] == "armax" and metrics["preprocessing"].startswith("none")
    assert metrics["episodes"]["ids"] == held


@pytest.mark.parametrize(
    "edit,message",
    [
        (lambda d: d["normalization"].update(tool_scale=[1.0]), "tool_scale: needs 8 values"),
        (lambda d: d["normalization"]["wrench_scale"].__setitem__(2, 0.0), "scale of 0"),
        (lambda d: d["normalization"]["wrench_offset"].__setitem__(0, float("nan")), "NaN"),
        (lambda d: d["normalization"].pop("tool_offset"), "tool_offset: missing"),
        (lambda d: d.pop("normalization"), "normalization: missing"),
        (lambda d: d.update(stabilized="yes"), "stabilized: needs a list of 6"),
        (lambda d: d.update(stabilized=[1, 0, 0, 0, 0, 0]), "stabilized: needs true or false"),
        (lambda d: d.update(model_type="rcnn"), "model_type 'rcnn' in an ARMAX file"),
    ],
    ids="short-scale zero-scale nan-offset no-offset no-normalization stabilized-str "
    "stabilized-int model-type".split(),
)
def test_a_model_file_with_bad_normalization_or_fields_is_refused(
    known: tuple[ArmaxModel, np.ndarray, object], tmp_path: Path, edit: Any, message: str
) -> None:
    """Normalization of the wrong length, not finite, a zero scale or missing, and malformed
    `stabilized` or `model_type`, are refused when the file loads, naming the key (they
    used to run, silently wrong)."""
    model, _, _ = known
    doc = model.to_dict()
    edit(doc)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ModelFileError, match=message):
        ArmaxModel.load(path)


def test_order_search_finds_the_systems_orders(
    known: tuple[ArmaxModel, np.ndarray, object],
) -> None:
    """AIC of the simulation error over a grid picks na = nb = 2 for data of an ARMAX(2, 2, 2)
    system: smaller orders fit worse, larger ones no better for more parameters; the rows come
    best first."""
    from estimator.training.armax_fit import aic, select_orders

    _, b, _ = known
    rng = np.random.default_rng(5)
    eps = [_armax_data(rng, b, 600) for _ in range(3)]
    grid = tuple(ArmaxOrders(na, nb, 2, 0) for na in (1, 2, 3) for nb in (1, 2, 3))
    chosen, rows = select_orders(
        [u for u, _ in eps], [y for _, y in eps], SignalScaling.from_mapping({}), grid
    )
    assert (chosen.na, chosen.nb) == (2, 2)
    assert rows[0]["orders"] == [2, 2, 2, 0] and len(rows) == 9
    assert [r["aic"] for r in rows] == sorted(r["aic"] for r in rows)
    # the criterion by hand: 100 samples of unit error on six components, k = 1 + 8 + 0 + 1
    e = np.ones((100, 6))
    assert aic(e, ArmaxOrders(1, 1, 0, 0)) == pytest.approx(6 * (100 * np.log(1.0) + 2 * 10))

"""Fitting the paper's ARMAX baseline on tool data (`estimator train --case armax`)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from estimator.estimators.armax import ArmaxModel, ArmaxOrders
from estimator.estimators.rcnn import SignalScaling
from estimator.model_info import checkpoint_files
from estimator.observation import TOOL_DIM
from estimator.signal_metrics import summary
from estimator.training.options import TrainOptions, check_train_options
from estimator.training.trainer import prepare_data

#: The orders an order search tries (`select_orders`): na, nb and nc of 1-3, 1-3 and 0-2,
#: no input delay (the force answers the tool at once): 27 models.
ORDER_GRID: tuple[ArmaxOrders, ...] = tuple(
    ArmaxOrders(na=na, nb=nb, nc=nc, nk=0)
    for na in (1, 2, 3)
    for nb in (1, 2, 3)
    for nc in (0, 1, 2)
)


def aic(errors: npt.NDArray[np.float64], orders: ArmaxOrders) -> float:
    """Akaike's criterion of a model's simulation errors (N, 6) on the normalized scale, summed
    over the six components: N ln(mean e_j^2) + 2 k, k = na + 8 nb + nc + 1 parameters each."""
    n = errors.shape[0]
    k = orders.na + TOOL_DIM * orders.nb + orders.nc + 1
    mse = np.mean(errors**2, axis=0)
    return float(np.sum(n * np.log(np.maximum(mse, 1e-300)) + 2 * k))


def select_orders(
    inputs: list[npt.NDArray[np.float64]],
    outputs: list[npt.NDArray[np.float64]],
    scaling: SignalScaling,
    grid: tuple[ArmaxOrders, ...] = ORDER_GRID,
) -> tuple[ArmaxOrders, list[dict[str, Any]]]:
    """The orders of `grid` with the least `aic` of the simulation-mode error (how the model
    runs: from its own past outputs) on the training episodes, and every candidate's row
    (orders, AIC, mean squared error), best first."""
    if not grid:
        raise ValueError("armax: an empty order grid")
    rows: list[dict[str, Any]] = []
    best: tuple[float, ArmaxOrders] | None = None
    for o in grid:
        model = ArmaxModel.fit(inputs, outputs, scaling, o)
        e = np.concatenate([y - model.simulate(u) for u, y in zip(inputs, outputs, strict=True)])
        score = aic(e, o)
        mse = float(np.mean(e**2))
        rows.append({"orders": [o.na, o.nb, o.nc, o.nk], "aic": score, "mse": mse})
        if best is None or score < best[0]:
            best = (score, o)
    rows.sort(key=lambda r: float(r["aic"]))
    assert best is not None
    return best[1], rows


def train_armax(opts: TrainOptions, orders: ArmaxOrders | None = None) -> Path:
    """Fit the ARMAX baseline (§4.4) on the training episodes; write ``<out>.json``.

    The split and normalizer are made as for the RCNN (same seed, same held-out episodes), and
    the model's held-out metrics (simulation mode, normalized scale) go into its meta. Without
    `orders` they are chosen by `select_orders` on the training episodes (AIC over
    `ORDER_GRID`), and the search goes into the meta.

    With `opts.overwrite` it replaces a model at `opts.out`; an RCNN's ``<out>.safetensors``
    there goes, so that no tensors are left beside a JSON they do not belong to.

    Returns:
        The JSON file written.

    Raises:
        ValueError: Bad options (`check_train_options`), a model at `opts.out` without
            `opts.overwrite`, or too little data.
        DatasetError: A corrupt episode file.
    """
    check_train_options(dataclasses.replace(opts, case="armax"))
    prep = prepare_data(opts, video=False)
    s = prep.scaling

    def signals(p: Path) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        e = prep.episodes[p]
        return s.normalize_tool(e.x_tool), s.normalize_wrench(e.wrench)

    train_sig = [signals(p) for p in prep.train]
    us, ys = [u for u, _ in train_sig], [y for _, y in train_sig]
    search: dict[str, Any] | None = None
    if orders is None:
        o, rows = select_orders(us, ys, s)
        search = {
            "criterion": "AIC of the simulation-mode error on the training episodes",
            "grid": [r["orders"] for r in sorted(rows, key=lambda r: r["orders"])],
            "chosen": [o.na, o.nb, o.nc, o.nk],
            "best": rows[:5],
        }
    else:
        o = orders
    model = ArmaxModel.fit(us, ys, s, o)
    held_sig = [signals(p) for p in prep.heldout]
    y = np.concatenate([y for _, y in held_sig])
    y_hat = np.concatenate([model.simulate(u) for u, _ in held_sig])
    label = f"ARMAX(na={o.na}, nb={o.nb}, nc={o.nc}, nk={o.nk}) on normalized tool data"
    meta = {
        "label": label,
        "method": "Hannan-Rissanen least squares with a ridge of 1e-4 on the normal "
        "equations; simulation mode at run time",
        "order_search": search,
        "seed": opts.seed,
        "data": prep.describe(opts),
        "normalizer": prep.normalizer.to_dict(),
        "heldout_metrics": summary(y, y_hat),
    }
    files = checkpoint_files(opts.out)
    written = model.save(files.config, meta)
    files.tensors.unlink(missing_ok=True)  # an RCNN's tensors, orphaned by the new JSON
    return written

"""Fitting the paper's ARMAX baseline on tool data (`estimator train --case armax`)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import numpy.typing as npt

from estimator.estimators.armax import ArmaxModel, ArmaxOrders
from estimator.model_info import checkpoint_files
from estimator.signal_metrics import summary
from estimator.training.options import TrainOptions, check_train_options
from estimator.training.trainer import prepare_data


def train_armax(opts: TrainOptions, orders: ArmaxOrders | None = None) -> Path:
    """Fit the ARMAX baseline (§4.4) on the training episodes; write ``<out>.json``.

    The split and normalizer are made as for the RCNN (same seed, same held-out episodes), and
    the model's held-out metrics (simulation mode, normalized scale) go into its meta.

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
    o = orders or ArmaxOrders()
    s = prep.scaling

    def signals(p: Path) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        e = prep.episodes[p]
        return s.normalize_tool(e.x_tool), s.normalize_wrench(e.wrench)

    train_sig = [signals(p) for p in prep.train]
    model = ArmaxModel.fit([u for u, _ in train_sig], [y for _, y in train_sig], s, o)
    held_sig = [signals(p) for p in prep.heldout]
    y = np.concatenate([y for _, y in held_sig])
    y_hat = np.concatenate([model.simulate(u) for u, _ in held_sig])
    label = f"ARMAX(na={o.na}, nb={o.nb}, nc={o.nc}, nk={o.nk}) on normalized tool data"
    meta = {
        "label": label,
        "method": "Hannan-Rissanen least squares; simulation mode at run time",
        "seed": opts.seed,
        "data": prep.describe(opts),
        "normalizer": prep.normalizer.to_dict(),
        "heldout_metrics": summary(y, y_hat),
    }
    files = checkpoint_files(opts.out)
    written = model.save(files.config, meta)
    files.tensors.unlink(missing_ok=True)  # an RCNN's tensors, orphaned by the new JSON
    return written

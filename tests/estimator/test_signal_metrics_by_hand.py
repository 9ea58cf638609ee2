"""The metrics against numbers worked out by hand on signals that are not trivial: a version
that forgot to centre the signals, or to pool, or to normalize, gives other numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimator.signal_metrics import nrmse, pcc, pooled_pcc, rmse, vector_rmse
from teleop.metrics import transparency_metrics

# y (the reference) and y_hat, 4 samples x 2 components. By hand:
#   centred y:     col 0 [-2, -1, 1, 2]      col 1 [-1, 0, 0, 1]
#   centred y_hat: col 0 [-2, -2, 1, 3]      col 1 [-0.75, 0.25, -0.75, 1.25]
#   sum dy^2 = 10 + 2 = 12, sum dyh^2 = 18 + 2.75 = 20.75, sum dy dyh = 13 + 2 = 15
#   error y_hat - y: [1, 1], [0, 1], [1, 0], [2, 1]; squared norms 2, 1, 1, 5 (mean 9/4)
#   |y|^2: 1, 5, 17, 29 (mean 13)
Y = np.array([[1.0, 0.0], [2.0, 1.0], [4.0, 1.0], [5.0, 2.0]])
Y_HAT = np.array([[2.0, 1.0], [2.0, 2.0], [5.0, 1.0], [7.0, 3.0]])


def test_pooled_and_per_component_pcc_by_hand() -> None:
    assert pooled_pcc(Y, Y_HAT) == pytest.approx(15.0 / math.sqrt(12.0 * 20.75), abs=1e-12)
    assert pooled_pcc(Y, Y_HAT) == pytest.approx(0.950586, abs=1e-6)
    # not centring (the mutation the issue names) would give 70 / sqrt(52 * 97) = 0.9856
    assert abs(pooled_pcc(Y, Y_HAT) - 70.0 / math.sqrt(52.0 * 97.0)) > 0.03
    # not pooling (the mean of the per-component PCCs) would give 0.9109
    per = pcc(Y, Y_HAT)
    assert per == pytest.approx([13.0 / math.sqrt(180.0), 2.0 / math.sqrt(5.5)], abs=1e-12)
    assert abs(pooled_pcc(Y, Y_HAT) - per.mean()) > 0.03
    # a shift and a positive scale of the estimate change nothing; a sign flip flips it
    assert pooled_pcc(Y, 3.0 * Y_HAT + 7.0) == pytest.approx(pooled_pcc(Y, Y_HAT), abs=1e-12)
    assert pooled_pcc(Y, -Y_HAT) == pytest.approx(-pooled_pcc(Y, Y_HAT), abs=1e-12)


def test_rmse_and_nrmse_by_hand() -> None:
    assert rmse(Y, Y_HAT) == pytest.approx([math.sqrt(6.0 / 4.0), math.sqrt(3.0 / 4.0)])
    assert vector_rmse(Y, Y_HAT) == pytest.approx(1.5, abs=1e-12)
    assert nrmse(Y, Y_HAT) == pytest.approx(1.5 / math.sqrt(13.0), abs=1e-12)
    # the reference is y: swapping the arguments normalizes by |y_hat| instead
    assert nrmse(Y_HAT, Y) == pytest.approx(1.5 / math.sqrt(np.mean(np.sum(Y_HAT**2, 1))))


def test_report_transparency_uses_the_same_numbers() -> None:
    """report.json's force_pcc / force_nrmse / force_rmse_N: the ideal force is the reference."""
    ideal = np.column_stack([Y, np.zeros(4)])  # a third, silent component adds nothing
    shown = np.column_stack([Y_HAT, np.zeros(4)])
    tr = transparency_metrics(shown, ideal, 0.001)
    assert tr.force_pcc == pytest.approx(0.950586, abs=1e-6)
    assert tr.force_nrmse == pytest.approx(1.5 / math.sqrt(13.0), abs=1e-12)
    assert tr.force_rmse_N == pytest.approx(1.5, abs=1e-12)

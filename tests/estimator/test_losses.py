"""Tests of the paper's RMSE + GDL loss against values worked out by hand."""

from __future__ import annotations

import math

import pytest
import torch

from estimator.training.losses import (
    CNN_STAGE,
    LOSS_A,
    LOSS_B,
    LossConfig,
    cnn_stage_loss,
    gdl_term,
    lstm_stage_loss,
    rmse_term,
)

# Three consecutive samples, N = 2 components. Errors Y - Yhat per sample:
# (3, -3), (1, 1), (0, 0)  ->  RMSE x_i = sqrt((9 + 9) / 2) = 3, sqrt((1 + 1) / 2) = 1, 0.
# |Y_i - Y_{i-1}|     = (2, 1), (0, 3)
# |Yhat_i - Yhat_{i-1}| = |(1, 0) - (-3, 3)| = (4, 3),  |(2, 4) - (1, 0)| = (1, 4)
# GDL x_i = |2 - 4| + |1 - 3| = 4,  |0 - 1| + |3 - 4| = 2.
TARGET = torch.tensor([[0.0, 0.0], [2.0, 1.0], [2.0, 4.0]])
PRED = torch.tensor([[-3.0, 3.0], [1.0, 0.0], [2.0, 4.0]])


def test_rmse_term_linear_by_hand() -> None:
    """rho(x) = x: L_RMSE = (3 + 1 + 0) / 3."""
    value = rmse_term(PRED, TARGET, LOSS_B).item()
    assert value == pytest.approx(4.0 / 3.0, abs=1e-6)


def test_gdl_term_linear_by_hand() -> None:
    """rho(x) = x: L_GDL = (4 + 2) / 2 over the two consecutive pairs."""
    assert gdl_term(PRED, TARGET, LOSS_A).item() == pytest.approx(3.0)


def test_lstm_loss_a_and_b_by_hand() -> None:
    """Loss A = 0.75 * 4/3 + 0.25 * 3 = 1.75; loss B = L_RMSE = 4/3."""
    assert lstm_stage_loss(PRED, TARGET, alpha=0.75).item() == pytest.approx(1.75, abs=1e-6)
    assert lstm_stage_loss(PRED, TARGET, alpha=1.0).item() == pytest.approx(4.0 / 3.0, abs=1e-6)


def test_cnn_stage_loss_by_hand() -> None:
    """rho(x) = ln(x^gamma + 0.01), gamma 2 on RMSE and 1 on GDL, alpha = 0.8."""
    rmse = (math.log(9 + 0.01) + math.log(1 + 0.01) + math.log(0 + 0.01)) / 3
    gdl = (math.log(4 + 0.01) + math.log(2 + 0.01)) / 2
    expected = 0.8 * rmse + 0.2 * gdl
    assert cnn_stage_loss(PRED, TARGET).item() == pytest.approx(expected, rel=1e-6)


def test_gdl_never_crosses_sequences() -> None:
    """In (B, T, N) batches differences run along T only: a perfect 2nd sequence adds 0."""
    pred = torch.stack([PRED, TARGET + 10.0])  # 2nd sequence: exact, but offset from the 1st
    target = torch.stack([TARGET, TARGET + 10.0])
    assert gdl_term(pred, target, LOSS_A).item() == pytest.approx((4 + 2 + 0 + 0) / 4)
    # RMSE: (3 + 1 + 0 + 0 + 0 + 0) / 6, up to the 1e-6 floor of each zero-error sample.
    assert rmse_term(pred, target, LOSS_B).item() == pytest.approx(4.0 / 6.0, abs=1e-5)


def test_presets_match_tables_2_and_3() -> None:
    """CNN stage alpha 0.8, eps 0.01, gammas 2/1 with log rho; LSTM A 0.75, B 1, linear rho."""
    assert (CNN_STAGE.alpha, CNN_STAGE.eps, CNN_STAGE.gamma_rmse, CNN_STAGE.gamma_gdl) == (
        0.8,
        0.01,
        2.0,
        1.0,
    )
    assert CNN_STAGE.log_rho and not LOSS_A.log_rho and not LOSS_B.log_rho
    assert (LOSS_A.alpha, LOSS_B.alpha) == (0.75, 1.0)


@pytest.mark.parametrize("stage", ["cnn", "lstm"])
def test_gradients_are_finite_at_a_perfect_prediction(stage: str) -> None:
    """Zero error gives finite gradients (no sqrt or log of zero)."""
    target = torch.randn(2, 5, 6)
    pred = target.clone().requires_grad_(True)
    loss = cnn_stage_loss(pred[0], target[0]) if stage == "cnn" else lstm_stage_loss(pred, target)
    loss.backward()
    assert pred.grad is not None and torch.isfinite(pred.grad).all()


def test_loss_decreases_towards_the_target() -> None:
    """Both stage losses are lower for a closer prediction."""
    target = torch.randn(8, 6)
    near, far = target + 0.1 * torch.randn(8, 6), target + torch.randn(8, 6)
    assert cnn_stage_loss(near, target) < cnn_stage_loss(far, target)
    assert lstm_stage_loss(near, target) < lstm_stage_loss(far, target)


def test_invalid_inputs_raise() -> None:
    """Shape mismatch, a single sample with a GDL term and alpha outside [0, 1] raise."""
    with pytest.raises(ValueError, match="differ"):
        lstm_stage_loss(torch.zeros(3, 6), torch.zeros(3, 5))
    with pytest.raises(ValueError, match="2 consecutive"):
        lstm_stage_loss(torch.zeros(1, 6), torch.zeros(1, 6), alpha=0.75)
    assert lstm_stage_loss(torch.zeros(1, 6), torch.ones(1, 6), alpha=1.0).item() == 1.0
    with pytest.raises(ValueError, match="alpha"):
        LossConfig(alpha=1.5)

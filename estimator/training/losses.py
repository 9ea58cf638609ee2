"""The paper's training loss: L = alpha L_RMSE + (1 - alpha) L_GDL (eqs. 4-6, 9, 10).

For sample i with N = 6 wrench components,

    L_RMSE = mean_i rho_r(x_i),  x_i = sqrt(1/N sum_j (Y_i^j - Yhat_i^j)^2)
    L_GDL  = mean_i rho_g(x_i),  x_i = sum_j | |Y_i^j - Y_{i-1}^j| - |Yhat_i^j - Yhat_{i-1}^j| |

The GDL compares first differences between consecutive samples, so the sample axis (dim -2)
must be time-ordered: consecutive frames in the CNN stage, the T steps of each sequence in the
LSTM stage (differences never cross sequences of a batch). The paper sums over the dataset;
here each term is a mean over samples, which only rescales the loss (and the learning rate) by
a constant and keeps it independent of the batch size.

CNN stage: rho(x) = ln(x^gamma + eps) with gamma = 2 on the RMSE term (a log of the mean
squared error), gamma = 1 on the GDL term, eps = 0.01, alpha = 0.8. LSTM stage: rho(x) = x,
with alpha = 0.75 (loss A) or 1 (loss B).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from robots.config import check_fields, field

#: Floor under the mean squared error before its square root (rho(x) = x only): keeps the
#: gradient finite for a perfect prediction, and shifts the loss by at most 1e-6.
_MSE_FLOOR = 1e-12


@dataclass(frozen=True)
class LossConfig:
    """Weights and robust function of the combined loss.

    Attributes:
        alpha: Weight of the RMSE term in [0, 1]; the GDL term gets 1 - alpha.
        log_rho: True for rho(x) = ln(x^gamma + eps) (CNN stage), False for rho(x) = x.
        gamma_rmse: gamma of rho on the RMSE term (log_rho only).
        gamma_gdl: gamma of rho on the GDL term (log_rho only).
        eps: epsilon of rho, keeps the log away from zero (log_rho only).
    """

    alpha: float = field(min=0.0, max=1.0)
    log_rho: bool = False
    gamma_rmse: float = field(2.0, gt=0.0)
    gamma_gdl: float = field(1.0, gt=0.0)
    eps: float = field(0.01, min=0.0)

    def __post_init__(self) -> None:
        check_fields(self)  # types and the bounds declared on the fields
        if self.log_rho and self.eps <= 0.0:
            raise ValueError(f"eps: must be > 0 with the log rho, got {self.eps}")


#: VGG16 fine-tuning (table 2).
CNN_STAGE = LossConfig(alpha=0.8, log_rho=True, gamma_rmse=2.0, gamma_gdl=1.0, eps=0.01)
#: LSTM stage, loss A: 0.75 L_RMSE + 0.25 L_GDL.
LOSS_A = LossConfig(alpha=0.75)
#: LSTM stage, loss B: L_RMSE only.
LOSS_B = LossConfig(alpha=1.0)


def _check_shapes(pred: Tensor, target: Tensor) -> None:
    if pred.shape != target.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)} differ")
    if pred.dim() < 2:
        raise ValueError(f"need (..., samples, components), got {tuple(pred.shape)}")


def rmse_term(pred: Tensor, target: Tensor, config: LossConfig) -> Tensor:
    """L_RMSE (eq. 5) as a mean over samples, from (..., M, N) predictions and targets."""
    _check_shapes(pred, target)
    mse = (target - pred).square().mean(dim=-1)  # x_i^2, (..., M)
    if config.log_rho:
        # x^gamma = (mse)^(gamma/2): no square root, so no infinite gradient at zero error.
        rho = torch.log(mse.pow(config.gamma_rmse / 2.0) + config.eps)
    else:
        rho = mse.clamp_min(_MSE_FLOOR).sqrt()
    return rho.mean()


def gdl_term(pred: Tensor, target: Tensor, config: LossConfig) -> Tensor:
    """L_GDL (eq. 6) as a mean over the M - 1 consecutive pairs, from (..., M, N) inputs."""
    _check_shapes(pred, target)
    if pred.shape[-2] < 2:
        raise ValueError(f"the GDL needs at least 2 consecutive samples, got {pred.shape[-2]}")
    grad_true = target.diff(dim=-2).abs()  # |Y_i - Y_{i-1}|, (..., M-1, N)
    grad_pred = pred.diff(dim=-2).abs()
    x = (grad_true - grad_pred).abs().sum(dim=-1)  # (..., M-1)
    rho = torch.log(x.pow(config.gamma_gdl) + config.eps) if config.log_rho else x
    return rho.mean()


def combined_loss(pred: Tensor, target: Tensor, config: LossConfig) -> Tensor:
    """L = alpha L_RMSE + (1 - alpha) L_GDL (eq. 4), a scalar, from (..., M, N) inputs."""
    loss = config.alpha * rmse_term(pred, target, config)
    if config.alpha < 1.0:  # loss B skips the GDL (and works with a single sample)
        loss = loss + (1.0 - config.alpha) * gdl_term(pred, target, config)
    return loss


def cnn_stage_loss(pred: Tensor, target: Tensor, config: LossConfig = CNN_STAGE) -> Tensor:
    """CNN-stage loss from (M, 6) wrenches of M time-consecutive frames."""
    return combined_loss(pred, target, config)


def lstm_stage_loss(pred: Tensor, target: Tensor, alpha: float = LOSS_A.alpha) -> Tensor:
    """LSTM-stage loss (rho(x) = x) from (B, T, 6) wrench sequences; alpha 0.75 = A, 1 = B."""
    return combined_loss(pred, target, LossConfig(alpha=alpha))

"""`RecurrentRegressor`: stacked recurrent cells (LSTM-CIFG by default) and a linear 6-D head.

`CIFGCell` is the paper's choice (Greff et al. 2016): an LSTM whose forget gate is coupled to
its input gate, f = 1 - i, which saves one gate of parameters and compute. The vanilla LSTM
(the paper's rejected alternative, with the same optional peepholes) keeps torch's cell's
weights; the GRU (the other one) is torch's and has no peepholes.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import torch
from torch import Tensor, nn

WRENCH_DIM = 6  # [Fx Fy Fz Tx Ty Tz]


class PaperRecurrentDefaults(NamedTuple):
    """Hyper-parameters of the paper's LSTM-CIFG for one input case (table 3).

    Attributes:
        hidden: Cells per layer.
        layers: Stacked layers.
        time_steps: Sequence length T used in training.
        dropout: Dropout at the output of each layer.
    """

    hidden: int
    layers: int
    time_steps: int
    dropout: float


#: Table 3 of the paper, per case: I tool only, II video only, III video + tool.
PAPER_TABLE3: dict[str, PaperRecurrentDefaults] = {
    "I": PaperRecurrentDefaults(hidden=64, layers=2, time_steps=64, dropout=0.75),
    "II": PaperRecurrentDefaults(hidden=256, layers=2, time_steps=64, dropout=0.25),
    "III": PaperRecurrentDefaults(hidden=256, layers=2, time_steps=64, dropout=0.25),
}


class RecurrentState(NamedTuple):
    """Recurrent state of every layer.

    Attributes:
        h: Hidden outputs, (layers, B, hidden).
        c: Cell states, (layers, B, hidden); all zeros and unused for GRU.
    """

    h: Tensor
    c: Tensor


class CIFGGates(NamedTuple):
    """Gate activations of one CIFG step, each (B, hidden).

    Attributes:
        i: Input gate, sigma(.).
        f: Forget gate, exactly 1 - i.
        z: Block input (candidate cell value), tanh(.).
        o: Output gate, sigma(.).
    """

    i: Tensor
    f: Tensor
    z: Tensor
    o: Tensor


class CIFGCell(nn.Module):
    """LSTM cell with coupled input-forget gate and optional peepholes.

    One step::

        i = sigma(W_i x + R_i h + p_i * c_prev + b_i)
        f = 1 - i
        z = tanh(W_z x + R_z h + b_z)
        c = f * c_prev + i * z
        o = sigma(W_o x + R_o h + p_o * c + b_o)
        h = o * tanh(c)

    Args:
        input_dim: Input features D.
        hidden: Cells H.
        peephole: Add the diagonal peephole weights p_i, p_o.
    """

    def __init__(self, input_dim: int, hidden: int, peephole: bool = False) -> None:
        super().__init__()
        self.input_dim = input_dim
        self.hidden = hidden
        self.input_proj = nn.Linear(input_dim, 3 * hidden)  # rows [i, z, o]
        self.recurrent_proj = nn.Linear(hidden, 3 * hidden, bias=False)
        self.peep_i: nn.Parameter | None = None
        self.peep_o: nn.Parameter | None = None
        if peephole:
            self.peep_i = nn.Parameter(torch.zeros(hidden))
            self.peep_o = nn.Parameter(torch.zeros(hidden))
        with torch.no_grad():
            # Input-gate bias -1 is the usual forget-gate bias +1 seen through f = 1 - i:
            # the cell starts by remembering (f ~ 0.73), which eases learning long dependencies.
            self.input_proj.bias[:hidden].fill_(-1.0)

    def step_with_gates(self, x: Tensor, h: Tensor, c: Tensor) -> tuple[Tensor, Tensor, CIFGGates]:
        """One step from x (B, D), h and c (B, H); returns new h, new c and the gates."""
        a_i, a_z, a_o = (self.input_proj(x) + self.recurrent_proj(h)).chunk(3, dim=-1)  # 3x (B, H)
        if self.peep_i is not None:
            a_i = a_i + self.peep_i * c
        i = torch.sigmoid(a_i)
        f = 1.0 - i
        z = torch.tanh(a_z)
        c_new = f * c + i * z
        if self.peep_o is not None:
            a_o = a_o + self.peep_o * c_new
        o = torch.sigmoid(a_o)
        h_new = o * torch.tanh(c_new)
        return h_new, c_new, CIFGGates(i=i, f=f, z=z, o=o)

    def forward(self, x: Tensor, h: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
        """One step from x (B, D), h and c (B, H); returns new h and c, (B, H) each."""
        h_new, c_new, _ = self.step_with_gates(x, h, c)
        return h_new, c_new


class LSTMCell(nn.Module):
    """Vanilla LSTM cell behind the `CIFGCell` step signature, with optional peepholes.

    Without peepholes it is torch's `nn.LSTMCell` (fused; its parameters ``cell.weight_ih``,
    ``cell.weight_hh``, ``cell.bias_ih``, ``cell.bias_hh``, as the models saved before the
    option hold). With them (Gers & Schmidhuber 2000; the vanilla LSTM of Greff et al. 2016,
    which the paper compared) the step is computed here from the same weights, gate rows
    [i, f, g, o] as torch's, plus the diagonal peephole weights ``peep_i``, ``peep_f``,
    ``peep_o`` (zero at the start, where it equals torch's cell)::

        i = sigma(W_i x + b_ii + R_i h + b_hi + p_i * c_prev)
        f = sigma(W_f x + b_if + R_f h + b_hf + p_f * c_prev)
        g = tanh(W_g x + b_ig + R_g h + b_hg)
        c = f * c_prev + i * g
        o = sigma(W_o x + b_io + R_o h + b_ho + p_o * c)
        h = o * tanh(c)

    Args:
        input_dim: Input features D.
        hidden: Cells H.
        peephole: Add the diagonal peephole weights p_i, p_f, p_o.
    """

    def __init__(self, input_dim: int, hidden: int, peephole: bool = False) -> None:
        super().__init__()
        self.cell = nn.LSTMCell(input_dim, hidden)
        self.peep_i: nn.Parameter | None = None
        self.peep_f: nn.Parameter | None = None
        self.peep_o: nn.Parameter | None = None
        if peephole:
            self.peep_i = nn.Parameter(torch.zeros(hidden))
            self.peep_f = nn.Parameter(torch.zeros(hidden))
            self.peep_o = nn.Parameter(torch.zeros(hidden))

    def forward(self, x: Tensor, h: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
        """One step from x (B, D), h and c (B, H); returns new h and c, (B, H) each."""
        if self.peep_i is None or self.peep_f is None or self.peep_o is None:
            h_new, c_new = self.cell(x, (h, c))
            return h_new, c_new
        cell = self.cell
        # (B, 4H), rows [i, f, g, o] as torch's
        gates = x @ cell.weight_ih.T + cell.bias_ih + h @ cell.weight_hh.T + cell.bias_hh
        a_i, a_f, a_g, a_o = gates.chunk(4, dim=-1)
        i = torch.sigmoid(a_i + self.peep_i * c)
        f = torch.sigmoid(a_f + self.peep_f * c)
        c_new = f * c + i * torch.tanh(a_g)
        o = torch.sigmoid(a_o + self.peep_o * c_new)
        return o * torch.tanh(c_new), c_new


class GRUCell(nn.Module):
    """GRU cell (torch's) behind the `CIFGCell` step signature; the cell state passes through."""

    def __init__(self, input_dim: int, hidden: int, peephole: bool = False) -> None:
        super().__init__()
        if peephole:
            raise ValueError(
                "the 'gru' cell has no peepholes (no cell state for them to read); use "
                "peephole=False, or cell='cifg' or 'lstm'"
            )
        self.cell = nn.GRUCell(input_dim, hidden)

    def forward(self, x: Tensor, h: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
        """One step from x (B, D) and h (B, H); returns new h and the untouched c."""
        return self.cell(x, h), c


#: Cell types by name; every factory takes (input_dim, hidden, peephole).
CELLS: dict[str, Callable[[int, int, bool], nn.Module]] = {
    "cifg": CIFGCell,
    "lstm": LSTMCell,
    "gru": GRUCell,
}


class RecurrentRegressor(nn.Module):
    """Stacked recurrent layers with dropout at each layer's output and a linear wrench head.

    With `readout_inputs` = m > 0 the head has a second, input-linear term (not in the
    paper): the last m input columns z_t (phi_tool) enter the output through a matrix the
    last layer's output sets, y_t = W h_t + b + G(h_t) z_t, G(h) = reshape(W_g h + b_g) of
    (6, m). The paper's head is bounded by |h| <= 1, so it cannot give forces beyond those it
    was trained on; this term grows linearly with the tool's travel where the state says the
    tool is in contact, i.e. it can read a press deeper than any in training as a stiffer
    spring. W_g and b_g start at zero, so training starts from the paper's model.

    Args:
        input_dim: Features per time step D (4 or 8 tool, 4096 video, 4100 both in the paper).
        hidden: Cells per layer (paper: 64 for case I, 256 for II and III).
        layers: Stacked layers (paper: 2).
        cell: "cifg" (paper), "lstm" or "gru".
        dropout: Dropout probability at the output of every layer (paper: 0.75 / 0.25).
        peephole: Diagonal peephole connections ("cifg" and "lstm"; the GRU has none).
        readout_inputs: m, the trailing input columns of the input-linear head term
            (0: the paper's linear head only).

    The network is causal: the output at t depends on inputs up to t only.
    """

    def __init__(
        self,
        input_dim: int,
        hidden: int,
        layers: int = 2,
        cell: str = "cifg",
        dropout: float = 0.0,
        peephole: bool = False,
        readout_inputs: int = 0,
    ) -> None:
        super().__init__()
        if not 0 <= readout_inputs <= input_dim:
            raise ValueError(f"readout_inputs must be in [0, {input_dim}], got {readout_inputs}")
        if cell not in CELLS:
            raise ValueError(f"unknown cell {cell!r}; choose one of {sorted(CELLS)}")
        if layers < 1:
            raise ValueError(f"layers must be >= 1, got {layers}")
        self.input_dim = input_dim
        self.hidden = hidden
        self.layers = layers
        self.cell_type = cell
        self.peephole = peephole
        factory = CELLS[cell]
        self.cells = nn.ModuleList(
            factory(input_dim if k == 0 else hidden, hidden, peephole) for k in range(layers)
        )
        self.drop = nn.Dropout(dropout)
        self.head = nn.Linear(hidden, WRENCH_DIM)
        self.readout_inputs = readout_inputs
        #: G(h) of the input-linear head term, (6 * m) outputs; None without it.
        self.readout_gain: nn.Linear | None = None
        if readout_inputs:
            self.readout_gain = nn.Linear(hidden, WRENCH_DIM * readout_inputs)
            nn.init.zeros_(self.readout_gain.weight)
            nn.init.zeros_(self.readout_gain.bias)

    def initial_state(
        self, batch: int, device: torch.device | None = None, dtype: torch.dtype | None = None
    ) -> RecurrentState:
        """All-zero state for `batch` sequences, on the head's device and dtype by default."""
        device = device or self.head.weight.device
        dtype = dtype or self.head.weight.dtype
        zeros = torch.zeros(self.layers, batch, self.hidden, device=device, dtype=dtype)
        return RecurrentState(h=zeros, c=zeros.clone())

    def step(
        self, x_t: Tensor, state: RecurrentState | None = None
    ) -> tuple[Tensor, RecurrentState]:
        """Advance one time step.

        Args:
            x_t: Inputs at this step, (B, D).
            state: State after the previous step; None starts from zeros.

        Returns:
            The wrench at this step (B, 6) and the new state.
        """
        if state is None:
            state = self.initial_state(x_t.shape[0], x_t.device, x_t.dtype)
        hs, cs = [], []
        layer_in = x_t
        for k, cell in enumerate(self.cells):
            h, c = cell(layer_in, state.h[k], state.c[k])  # (B, H) each
            hs.append(h)
            cs.append(c)
            layer_in = self.drop(h)
        y = self.head(layer_in)  # (B, 6)
        if self.readout_gain is not None:
            gain = self.readout_gain(layer_in).view(-1, WRENCH_DIM, self.readout_inputs)
            z = x_t[:, -self.readout_inputs :, None]  # (B, m, 1)
            y = y + torch.bmm(gain, z)[..., 0]
        return y, RecurrentState(h=torch.stack(hs), c=torch.stack(cs))

    def forward(self, x: Tensor, state: RecurrentState | None = None) -> Tensor:
        """Wrench at every step, (B, T, 6), from inputs (B, T, D)."""
        ys = []
        for t in range(x.shape[1]):
            y, state = self.step(x[:, t], state)
            ys.append(y)
        return torch.stack(ys, dim=1)  # (B, T, 6)

    def config_dict(self) -> dict[str, Any]:
        """Keyword arguments that rebuild this model (stored next to checkpoints)."""
        return {
            "input_dim": self.input_dim,
            "hidden": self.hidden,
            "layers": self.layers,
            "cell": self.cell_type,
            "dropout": self.drop.p,
            "peephole": self.peephole,
            "readout_inputs": self.readout_inputs,
        }

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> RecurrentRegressor:
        """Build from `config_dict()` output."""
        return cls(**config)

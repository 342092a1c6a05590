"""The LSTM encoder–decoder baseline (the paper's "prevailing LSTM model", after Deo & Trivedi 2018).

The encoder LSTM reads the window; its final hidden and cell states start the decoder LSTM, which
unrolls over the ``H`` future steps. The decoder's input at every step is the encoder's final
(top-layer) hidden state, the context, concatenated with a learned per-step embedding (no feedback
of its own outputs, so there is no exposure bias); a linear head maps each decoder state to the 4
target channels.
Same inputs, targets, loss and early stopping as the transformer.
"""

from __future__ import annotations

import torch
from torch import nn

from mpcmerge.prediction.config import LSTMConfig

__all__ = ["LSTMEncoderDecoder"]


class LSTMEncoderDecoder(nn.Module):
    """Window of input features ``(B, T, F)`` -> normalised future ``(B, H, 4)``.

    Parameters
    ----------
    cfg
        Size.
    n_features
        Input features per sample ``F``.
    horizon_steps
        Output steps ``H``.
    max_input_steps
        Unused (kept so that every model is built from the same dimensions).
    input_ratio
        Unused, as ``max_input_steps``.
    n_outputs
        Target channels per step.
    """

    teacher_forced = False

    def __init__(
        self,
        cfg: LSTMConfig,
        *,
        n_features: int,
        horizon_steps: int,
        max_input_steps: int,
        input_ratio: int = 1,
        n_outputs: int = 4,
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.horizon_steps = horizon_steps
        self.max_input_steps = max_input_steps
        drop = cfg.dropout if cfg.n_layers > 1 else 0.0
        self.encoder = nn.LSTM(n_features, cfg.hidden_size, cfg.n_layers, batch_first=True, dropout=drop)
        self.steps = nn.Parameter(0.1 * torch.randn(horizon_steps, cfg.step_embedding))
        self.decoder = nn.LSTM(
            cfg.hidden_size + cfg.step_embedding,
            cfg.hidden_size,
            cfg.n_layers,
            batch_first=True,
            dropout=drop,
        )
        self.head = nn.Linear(cfg.hidden_size, n_outputs)

    def forward(self, x: torch.Tensor, y: torch.Tensor | None = None) -> torch.Tensor:
        """Normalised prediction ``(B, H, 4)`` of inputs ``x`` ``(B, T, F)`` (``y`` is ignored)."""
        _, state = self.encoder(x)  # h, c: (layers, B, hidden)
        b = x.shape[0]
        context = state[0][-1].unsqueeze(1).expand(b, self.horizon_steps, -1)  # (B, H, hidden)
        dec_in = torch.cat([context, self.steps.expand(b, -1, -1)], dim=-1)  # (B, H, hidden + E)
        h, _ = self.decoder(dec_in, state)  # (B, H, hidden)
        out: torch.Tensor = self.head(h)  # (B, H, 4)
        return out

    @torch.no_grad()
    def generate(self, x: torch.Tensor, n_steps: int) -> torch.Tensor:
        """The first ``n_steps`` steps, ``(B, n_steps, 4)``."""
        if not 1 <= n_steps <= self.horizon_steps:
            raise ValueError(f"n_steps must be in [1, {self.horizon_steps}], got {n_steps}")
        return self.forward(x)[:, :n_steps]

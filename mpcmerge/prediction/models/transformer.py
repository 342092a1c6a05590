"""The trajectory transformer (paper §4.3.2): an encoder–decoder with sinusoidal positions.

One :class:`~mpcmerge.prediction.config.TransformerConfig`, one ``nn.Module``
(:class:`TrajectoryTransformer`); the training loop is in :mod:`mpcmerge.prediction.models.fit`.

* **Positions** (eqs. 6–7) lie on one time line in steps of ``step_s``: the anchor (the last
  observed sample) is position ``P0 = max_input_steps - 1``, input sample ``i`` of a window of
  ``T`` samples is ``P0 - (T - 1 - i)`` and future step ``k`` (1-based) is ``P0 + k``, so any
  window length shares one table.
* **Attention** (eqs. 10–12): :class:`MultiHeadAttention` projects to ``h`` heads, applies scaled
  dot-product attention per head and mixes the concatenated heads with ``W^O``.
* **Layers**: pre-norm encoder layers (self-attention, feed-forward) and decoder layers (masked
  self-attention, cross-attention to the encoder output, feed-forward).
* **Decoding** works on patches of ``patch_steps`` output steps (default 5 steps = 0.5 s), one
  decoder token per patch. ``"direct"``: one learned query per patch; the decoder maps all queries
  at once to the whole horizon. ``"rollout"``: the paper's one-step-ahead prediction fed back on
  itself (one "step" being a patch): decoder token ``j`` carries the (normalised) targets of patch
  ``j - 1`` (a learned start token for ``j = 0``, the anchor), a causal mask keeps it from
  seeing later tokens, and its output is patch ``j``. Training feeds the true patches (teacher
  forcing); :meth:`TrajectoryTransformer.generate` feeds back its own outputs.
  ``patch_steps=1`` gives the paper's literal one-sample-ahead rollout (slower).
* **Dropout** is applied to embeddings and sub-layer outputs, never inside attention: on CPU,
  attention dropout makes ``scaled_dot_product_attention`` about 8 times slower.

Inputs and outputs are normalised features (:mod:`mpcmerge.prediction.features`).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812 - the usual alias
from torch import nn

from mpcmerge.prediction.config import TransformerConfig

__all__ = ["MultiHeadAttention", "TrajectoryTransformer", "dropout_layer", "sinusoidal_encoding"]


def dropout_layer(p: float) -> nn.Module:
    """``nn.Dropout(p)``, or ``nn.Identity()`` for ``p = 0`` (nothing to call at inference; no weights)."""
    return nn.Dropout(p) if p > 0 else nn.Identity()


def sinusoidal_encoding(n_positions: int, d_model: int) -> torch.Tensor:
    """Eqs. 6–7: ``PE[pos, 2i] = sin(pos / 10000^(2i/d))``, ``PE[pos, 2i+1] = cos(…)``.

    Returns
    -------
    torch.Tensor
        Shape ``(n_positions, d_model)``.
    """
    pos = torch.arange(n_positions, dtype=torch.float32)[:, None]  # (P, 1)
    two_i = torch.arange(0, d_model, 2, dtype=torch.float32)  # (ceil(d/2),)
    angle = pos / torch.pow(10000.0, two_i / d_model)  # (P, ceil(d/2))
    pe = torch.zeros(n_positions, d_model)
    pe[:, 0::2] = torch.sin(angle)
    pe[:, 1::2] = torch.cos(angle[:, : d_model // 2])
    return pe


class MultiHeadAttention(nn.Module):
    """Eqs. 10–12: ``concat(head_1 … head_h) W^O`` with ``head_i = Attention(Q W_i^Q, K W_i^K, V W_i^V)``."""

    def __init__(self, d_model: int, n_heads: int) -> None:
        super().__init__()
        self.n_heads = n_heads
        self.w_q = nn.Linear(d_model, d_model)
        self.w_k = nn.Linear(d_model, d_model)
        self.w_v = nn.Linear(d_model, d_model)
        self.w_o = nn.Linear(d_model, d_model)

    def forward(self, x_q: torch.Tensor, x_kv: torch.Tensor, *, causal: bool = False) -> torch.Tensor:
        """Attend from ``x_q`` ``(B, Tq, C)`` to ``x_kv`` ``(B, Tk, C)``; ``causal`` masks later keys."""
        b, tq, c = x_q.shape
        tk = x_kv.shape[1]
        h, dk = self.n_heads, c // self.n_heads
        q = self.w_q(x_q).view(b, tq, h, dk).transpose(1, 2)  # (B, h, Tq, dk)
        k = self.w_k(x_kv).view(b, tk, h, dk).transpose(1, 2)  # (B, h, Tk, dk)
        v = self.w_v(x_kv).view(b, tk, h, dk).transpose(1, 2)  # (B, h, Tk, dk)
        # eq. 10: softmax(Q K^T / sqrt(d_k)) V, per head
        y = F.scaled_dot_product_attention(q, k, v, is_causal=causal)  # (B, h, Tq, dk)
        y = y.transpose(1, 2).contiguous().view(b, tq, c)  # (B, Tq, C): concatenated heads
        out: torch.Tensor = self.w_o(y)  # eq. 11
        return out


class _FeedForward(nn.Sequential):
    def __init__(self, d_model: int, d_ff: int, dropout: float) -> None:
        super().__init__(
            nn.Linear(d_model, d_ff), nn.GELU(), nn.Linear(d_ff, d_model), dropout_layer(dropout)
        )


class _EncoderLayer(nn.Module):
    def __init__(self, cfg: TransformerConfig) -> None:
        super().__init__()
        self.ln1 = nn.LayerNorm(cfg.d_model)
        self.attn = MultiHeadAttention(cfg.d_model, cfg.n_heads)
        self.ln2 = nn.LayerNorm(cfg.d_model)
        self.ff = _FeedForward(cfg.d_model, cfg.d_ff, cfg.dropout)
        self.drop = dropout_layer(cfg.dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, T, C) -> (B, T, C)
        h = self.ln1(x)
        x = x + self.drop(self.attn(h, h))
        out: torch.Tensor = x + self.ff(self.ln2(x))
        return out


class _DecoderLayer(nn.Module):
    def __init__(self, cfg: TransformerConfig) -> None:
        super().__init__()
        self.ln1 = nn.LayerNorm(cfg.d_model)
        self.self_attn = MultiHeadAttention(cfg.d_model, cfg.n_heads)
        self.ln2 = nn.LayerNorm(cfg.d_model)
        self.cross_attn = MultiHeadAttention(cfg.d_model, cfg.n_heads)
        self.ln3 = nn.LayerNorm(cfg.d_model)
        self.ff = _FeedForward(cfg.d_model, cfg.d_ff, cfg.dropout)
        self.drop = dropout_layer(cfg.dropout)

    def forward(self, x: torch.Tensor, memory: torch.Tensor, *, causal: bool) -> torch.Tensor:
        # x (B, L, C), memory (B, T, C) -> (B, L, C)
        h = self.ln1(x)
        x = x + self.drop(self.self_attn(h, h, causal=causal))
        x = x + self.drop(self.cross_attn(self.ln2(x), memory))
        out: torch.Tensor = x + self.ff(self.ln3(x))
        return out


class TrajectoryTransformer(nn.Module):
    """Encoder–decoder transformer from a window of input features to the normalised future.

    Parameters
    ----------
    cfg
        Size and decoding mode.
    n_features
        Input features per sample ``F``.
    horizon_steps
        Output steps ``H``.
    max_input_steps
        Longest window ``T_max`` (fixes the anchor's position).
    input_ratio
        Output steps per input step (positions are counted in output steps).
    n_outputs
        Target channels per step (4: ``s, d, vs, v``).
    """

    pe: torch.Tensor
    dec_pos: torch.Tensor

    def __init__(
        self,
        cfg: TransformerConfig,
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
        self.input_ratio = input_ratio
        self.n_outputs = n_outputs
        self.patch = cfg.patch_steps
        self.n_tokens = math.ceil(horizon_steps / cfg.patch_steps)  # decoder tokens Q
        self.p0 = (max_input_steps - 1) * input_ratio  # position of the anchor
        c = cfg.d_model
        self.embed = nn.Linear(n_features, c)
        n_pos = self.p0 + self.n_tokens * self.patch + 1
        self.register_buffer("pe", sinusoidal_encoding(n_pos, c), persistent=False)
        self.drop = dropout_layer(cfg.dropout)
        self.encoder = nn.ModuleList([_EncoderLayer(cfg) for _ in range(cfg.n_encoder_layers)])
        self.enc_norm = nn.LayerNorm(c)
        self.decoder = nn.ModuleList([_DecoderLayer(cfg) for _ in range(cfg.n_decoder_layers)])
        self.dec_norm = nn.LayerNorm(c)
        if cfg.decoding == "direct":
            self.queries = nn.Parameter(0.02 * torch.randn(self.n_tokens, c))
        else:
            self.start = nn.Parameter(0.02 * torch.randn(c))
            self.embed_y = nn.Linear(self.patch * n_outputs, c)
        self.head = nn.Linear(c, self.patch * n_outputs)
        # decoder token j sits at the time of the last value it knows: the anchor + j patches
        self.register_buffer("dec_pos", self.p0 + self.patch * torch.arange(self.n_tokens), persistent=False)

    @property
    def teacher_forced(self) -> bool:
        """Whether :meth:`forward` needs the true targets (rollout decoding, teacher forcing)."""
        return self.cfg.decoding == "rollout"

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Encoder output ``(B, T, C)`` of inputs ``x`` ``(B, T, F)`` (``T <= max_input_steps``)."""
        t = x.shape[1]
        pos = self.p0 - self.input_ratio * torch.arange(t - 1, -1, -1, device=x.device)  # (T,)
        h = self.drop(self.embed(x) + self.pe[pos])  # (B, T, C)
        for layer in self.encoder:
            h = layer(h)
        out: torch.Tensor = self.enc_norm(h)
        return out

    def _decode(self, tokens: torch.Tensor, memory: torch.Tensor, *, causal: bool) -> torch.Tensor:
        # tokens (B, L, C) -> patches (B, L, patch, 4)
        h = self.drop(tokens)
        for layer in self.decoder:
            h = layer(h, memory, causal=causal)
        out: torch.Tensor = self.head(self.dec_norm(h))  # (B, L, patch * 4)
        return out.view(tokens.shape[0], tokens.shape[1], self.patch, self.n_outputs)

    def _rollout_tokens(self, y_prev: torch.Tensor) -> torch.Tensor:
        # y_prev (B, L-1, patch, 4): the patches before token L-1 -> tokens (B, L, C)
        b, n = y_prev.shape[0], y_prev.shape[1] + 1
        start = self.start.expand(b, 1, -1)  # (B, 1, C)
        tok = torch.cat([start, self.embed_y(y_prev.flatten(2))], dim=1)  # (B, L, C)
        return tok + self.pe[self.dec_pos[:n]]

    def _patches(self, y: torch.Tensor) -> torch.Tensor:
        # y (B, H, 4) -> (B, Q, patch, 4), zero-padded to whole patches
        pad = self.n_tokens * self.patch - y.shape[1]
        if pad:
            y = torch.cat([y, y.new_zeros(y.shape[0], pad, y.shape[2])], dim=1)
        return y.view(y.shape[0], self.n_tokens, self.patch, y.shape[2])

    def forward(self, x: torch.Tensor, y: torch.Tensor | None = None) -> torch.Tensor:
        """Normalised prediction of all ``H`` steps, shape ``(B, H, 4)``.

        Parameters
        ----------
        x
            ``(B, T, F)`` normalised inputs.
        y
            Rollout decoding only: the normalised true targets ``(B, H, 4)`` (teacher forcing:
            the output of patch ``j`` sees the true patches ``0 … j-1`` only).
        """
        memory = self.encode(x)  # (B, T, C)
        b = x.shape[0]
        if self.cfg.decoding == "direct":
            q = (self.queries + self.pe[self.dec_pos + 1]).expand(b, -1, -1)  # (B, Q, C)
            out = self._decode(q, memory, causal=False)  # (B, Q, patch, 4)
        else:
            if y is None:
                raise ValueError("rollout decoding needs the true targets in training; use generate()")
            tokens = self._rollout_tokens(self._patches(y)[:, :-1])  # (B, Q, C)
            out = self._decode(tokens, memory, causal=True)  # (B, Q, patch, 4)
        return out.flatten(1, 2)[:, : self.horizon_steps]  # (B, H, 4)

    @torch.no_grad()
    def generate(self, x: torch.Tensor, n_steps: int) -> torch.Tensor:
        """Prediction of the first ``n_steps`` (``<= H``) steps without targets, ``(B, n_steps, 4)``.

        Rollout decoding feeds each predicted patch back as the next decoder input.
        """
        if not 1 <= n_steps <= self.horizon_steps:
            raise ValueError(f"n_steps must be in [1, {self.horizon_steps}], got {n_steps}")
        if self.cfg.decoding == "direct":
            return self.forward(x)[:, :n_steps]
        memory = self.encode(x)
        b = x.shape[0]
        outs = x.new_zeros(b, 0, self.patch, self.n_outputs)  # (B, k, patch, 4)
        for _ in range(math.ceil(n_steps / self.patch)):
            nxt = self._decode(self._rollout_tokens(outs), memory, causal=True)[:, -1:]  # (B, 1, patch, 4)
            outs = torch.cat([outs, nxt], dim=1)
        return outs.flatten(1, 2)[:, :n_steps]

"""The interaction-aware multimodal transformer: history and scene in; mean, modes, merge probability out.

* **Encoder tokens.** The window's samples (as the paper's transformer, sinusoidal positions on
  one time line, :mod:`~mpcmerge.prediction.models.transformer`) and four scene tokens from the
  context features (:mod:`mpcmerge.prediction.context`): the acceleration lane left, and the
  target-lane leader, target-lane follower and own-lane leader (``present, gap, dv`` each, one
  shared embedding plus a learned role embedding).
* **Decoder.** One learned query per patch of ``patch_steps`` output steps attends to the
  encoder; a linear head writes ``1 + K`` trajectories per patch: the mean (trained with the
  masked MSE) and ``K`` modes (winner-takes-all: only the mode nearest the truth in position is
  regressed).
* **Heads on the pooled encoder.** The mode logits (cross-entropy towards the winning mode) and
  the merge logits, one per time of the merge grid: whether the vehicle's centre has entered the
  target lane by then (binary cross-entropy).

Inputs and targets are normalised as the other learned predictors' (:mod:`..features`); the
context features are standardised with the training windows' statistics.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812 - the usual alias
from torch import nn

from mpcmerge.prediction.config import InteractionConfig, TransformerConfig
from mpcmerge.prediction.models.transformer import (
    _DecoderLayer,
    _EncoderLayer,
    dropout_layer,
    sinusoidal_encoding,
)

__all__ = ["ROLE_SLICES", "InteractionOutput", "InteractionTransformer", "interaction_loss"]

InteractionOutput = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]
"""``(mean (B, H, 4), modes (B, K, H, 4), mode_logits (B, K), merge_logits (B, J))``."""

ROLE_SLICES: tuple[tuple[int, int], ...] = ((1, 4), (4, 7), (7, 10))
"""Columns of the three neighbour roles in the context features (``present, gap, dv`` each)."""


class InteractionTransformer(nn.Module):
    """The network (see the module docstring).

    Parameters
    ----------
    cfg
        Size, modes and merge grid.
    n_features
        History features per sample ``F``.
    n_context
        Context features (10, :data:`~mpcmerge.prediction.context.CONTEXT_FEATURES`).
    horizon_steps
        Output steps ``H``.
    max_input_steps
        Longest window ``T_max``.
    input_ratio
        Output steps per input step.
    n_merge
        Times of the merge grid ``J``.
    """

    pe: torch.Tensor
    dec_pos: torch.Tensor

    def __init__(
        self,
        cfg: InteractionConfig,
        *,
        n_features: int,
        n_context: int,
        horizon_steps: int,
        max_input_steps: int,
        input_ratio: int = 1,
        n_merge: int = 1,
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.horizon_steps = horizon_steps
        self.n_modes = cfg.n_modes
        self.patch = cfg.patch_steps
        self.n_tokens = math.ceil(horizon_steps / cfg.patch_steps)
        self.input_ratio = input_ratio
        self.p0 = (max_input_steps - 1) * input_ratio
        c = cfg.d_model
        layer_cfg = TransformerConfig(
            d_model=c,
            n_heads=cfg.n_heads,
            d_ff=cfg.d_ff,
            dropout=cfg.dropout,
            n_encoder_layers=1,
            n_decoder_layers=1,
        )
        self.embed = nn.Linear(n_features, c)
        n_pos = self.p0 + self.n_tokens * self.patch + 1
        self.register_buffer("pe", sinusoidal_encoding(n_pos, c), persistent=False)
        self.embed_site = nn.Linear(1, c)
        self.embed_role = nn.Linear(3, c)
        self.roles = nn.Parameter(0.02 * torch.randn(1 + len(ROLE_SLICES), c))
        self.drop = dropout_layer(cfg.dropout)
        self.encoder = nn.ModuleList([_EncoderLayer(layer_cfg) for _ in range(cfg.n_encoder_layers)])
        self.enc_norm = nn.LayerNorm(c)
        self.decoder = nn.ModuleList([_DecoderLayer(layer_cfg) for _ in range(cfg.n_decoder_layers)])
        self.dec_norm = nn.LayerNorm(c)
        self.queries = nn.Parameter(0.02 * torch.randn(self.n_tokens, c))
        self.head = nn.Linear(c, (1 + self.n_modes) * self.patch * 4)
        self.mode_head = nn.Linear(2 * c, self.n_modes)
        self.merge_head = nn.Linear(2 * c, n_merge)
        self.register_buffer(
            "dec_pos", self.p0 + self.patch * torch.arange(self.n_tokens) + 1, persistent=False
        )
        if n_context != 1 + 3 * len(ROLE_SLICES):
            raise ValueError(f"InteractionTransformer: expected {1 + 3 * len(ROLE_SLICES)} context features")

    def forward(self, x: torch.Tensor, ctx: torch.Tensor) -> InteractionOutput:
        """Outputs of normalised history ``x`` ``(B, T, F)`` and normalised context ``ctx`` ``(B, 10)``."""
        b, t = x.shape[0], x.shape[1]
        pos = self.p0 - self.input_ratio * torch.arange(t - 1, -1, -1, device=x.device)
        hist = self.embed(x) + self.pe[pos]  # (B, T, C)
        site = self.embed_site(ctx[:, :1]) + self.roles[0]  # (B, C)
        roles = [self.embed_role(ctx[:, a:z]) + self.roles[1 + j] for j, (a, z) in enumerate(ROLE_SLICES)]
        h = self.drop(torch.cat([hist, torch.stack([site, *roles], dim=1)], dim=1))  # (B, T + 4, C)
        for layer in self.encoder:
            h = layer(h)
        memory = self.enc_norm(h)
        q = self.drop((self.queries + self.pe[self.dec_pos]).expand(b, -1, -1))
        for layer in self.decoder:
            q = layer(q, memory, causal=False)
        out = self.head(self.dec_norm(q))  # (B, Q, (1 + K) * patch * 4)
        out = out.view(b, self.n_tokens, 1 + self.n_modes, self.patch, 4).permute(0, 2, 1, 3, 4)
        out = out.reshape(b, 1 + self.n_modes, self.n_tokens * self.patch, 4)[:, :, : self.horizon_steps]
        pooled = torch.cat([memory[:, t - 1], memory.mean(dim=1)], dim=-1)  # anchor token and mean
        return out[:, 0], out[:, 1:], self.mode_head(pooled), self.merge_head(pooled)


def interaction_loss(
    out: InteractionOutput,
    y: torch.Tensor,
    mask: torch.Tensor,
    merge_y: torch.Tensor,
    merge_mask: torch.Tensor,
    cfg: InteractionConfig,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The training loss and its parts.

    Parameters
    ----------
    out
        :meth:`InteractionTransformer.forward`'s outputs.
    y, mask
        Normalised targets ``(B, H, 4)`` and valid steps ``(B, H)``.
    merge_y, merge_mask
        ``(B, J)`` merge labels (0/1) and where they are known.
    cfg
        The loss weights.

    Returns
    -------
    tuple
        ``(loss, {"mean", "wta", "cls", "merge"})``: the mean's masked MSE, the winning mode's
        masked MSE, the cross-entropy of the mode logits towards the winner (the mode with the
        smallest masked position error) and the merge BCE.
    """
    mean, modes, logits, merge_logits = out
    m = mask.unsqueeze(-1).to(y.dtype)  # (B, H, 1)
    denom = (m.sum(dim=(1, 2)) * 4).clamp_min(1.0)  # (B,)
    l_mean = (((mean - y) ** 2 * m).sum(dim=(1, 2)) / denom).mean()
    se = (modes - y.unsqueeze(1)) ** 2 * m.unsqueeze(1)  # (B, K, H, 4)
    pos_err = se[..., :2].sum(dim=(2, 3))  # (B, K): position error decides the winner
    best = pos_err.argmin(dim=1)  # (B,)
    l_wta = (se.sum(dim=(2, 3)).gather(1, best[:, None]).squeeze(1) / denom).mean()
    l_cls = F.cross_entropy(logits, best)
    mm = merge_mask.to(y.dtype)
    bce = F.binary_cross_entropy_with_logits(merge_logits, merge_y.to(y.dtype), reduction="none")
    l_merge = (bce * mm).sum() / mm.sum().clamp_min(1.0)
    loss = l_mean + cfg.mode_weight * l_wta + cfg.cls_weight * l_cls + cfg.merge_weight * l_merge
    parts = {
        k: float(v.detach())
        for k, v in (("mean", l_mean), ("wta", l_wta), ("cls", l_cls), ("merge", l_merge))
    }
    return loss, parts

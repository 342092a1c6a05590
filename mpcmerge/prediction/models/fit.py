"""The training loop shared by the transformer and the LSTM: masked MSE, AdamW, early stopping.

Each batch draws one input window length (from the window choices) and crops its windows to their
last samples of that length, so one model serves every window of the paper's Table 2. The
validation loss cycles through the window lengths batch by batch (the same order every epoch).
Only the training and validation windows are seen here; the test vehicles never are.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from mpcmerge.exceptions import ConfigError
from mpcmerge.prediction.config import InteractionConfig, TrainConfig

__all__ = ["SequenceModel", "TrainResult", "fit_interaction_model", "fit_model", "masked_mse", "thread_limit"]


class SequenceModel(Protocol):
    """What the loop needs of a model: ``forward(x, y)`` and ``teacher_forced``."""

    teacher_forced: bool

    def __call__(self, x: torch.Tensor, y: torch.Tensor | None = None) -> torch.Tensor:
        """Normalised prediction ``(B, H, 4)`` of inputs ``x`` (``y``: teacher-forced targets)."""
        ...


@dataclass(frozen=True)
class TrainResult:
    """Outcome of :func:`fit_model`."""

    best_epoch: int
    """Epoch (1-based) whose weights were kept."""
    best_val_loss: float
    """Its validation loss (normalised MSE)."""
    epochs_run: int
    """Epochs trained."""
    wall_s: float
    """Wall time [s]."""
    cpu_s: float
    """CPU time of this process [s] (the fairer number on a shared machine)."""
    n_parameters: int
    """Trainable parameters."""
    history: list[dict[str, float]] = field(default_factory=list)
    """Per epoch: ``epoch``, ``train_loss``, ``val_loss``, ``wall_s``."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return {
            "best_epoch": self.best_epoch,
            "best_val_loss": self.best_val_loss,
            "epochs_run": self.epochs_run,
            "wall_s": self.wall_s,
            "cpu_s": self.cpu_s,
            "n_parameters": self.n_parameters,
            "history": [dict(h) for h in self.history],
        }


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``(pred - target)²`` over the valid steps ``mask`` ``(B, H)`` and the channels."""
    m = mask.unsqueeze(-1).to(pred.dtype)  # (B, H, 1)
    se = ((pred - target) ** 2 * m).sum()
    return se / (m.sum() * pred.shape[-1]).clamp_min(1.0)


class thread_limit:  # noqa: N801 - used like a function
    """Context manager setting ``torch.set_num_threads(n)`` and restoring the previous value."""

    def __init__(self, n: int | None) -> None:
        self.n = n
        self.prev = torch.get_num_threads()

    def __enter__(self) -> None:
        if self.n is not None:
            torch.set_num_threads(self.n)

    def __exit__(self, *exc: object) -> None:
        torch.set_num_threads(self.prev)


def set_learning_rate(opt: torch.optim.Optimizer, cfg: TrainConfig, epoch: int) -> None:
    """The learning rate of an epoch (1-based): cosine decay to 5 % over ``max_epochs``, or constant."""
    if cfg.lr_schedule == "cosine":
        frac = (epoch - 1) / max(cfg.max_epochs - 1, 1)
        for group in opt.param_groups:
            group["lr"] = cfg.learning_rate * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * frac)))


def _batches(n: int, size: int, gen: torch.Generator | None) -> list[torch.Tensor]:
    order = torch.randperm(n, generator=gen) if gen is not None else torch.arange(n)
    return list(torch.split(order, size))


def fit_model(
    model: nn.Module,
    train: tuple[np.ndarray, np.ndarray, np.ndarray],
    val: tuple[np.ndarray, np.ndarray, np.ndarray],
    *,
    window_steps: Sequence[int],
    cfg: TrainConfig,
    seed: int,
    progress: Callable[[int, int, dict[str, float]], None] | None = None,
) -> TrainResult:
    """Train ``model`` in place with early stopping; it ends with its best validation weights.

    Parameters
    ----------
    model
        A :class:`~mpcmerge.prediction.models.transformer.TrajectoryTransformer` or
        :class:`~mpcmerge.prediction.models.lstm.LSTMEncoderDecoder` (freshly initialised).
    train, val
        ``(x, y, mask)``: normalised inputs ``(N, T, F)`` (the longest window), normalised
        targets ``(N, H, 4)`` and the valid-step mask ``(N, H)``.
    window_steps
        Input lengths to draw from (each ``<= T``).
    cfg
        Optimisation settings.
    seed
        Seed of the batch order, the window draws and dropout.
    progress
        Called after every epoch as ``progress(epoch, max_epochs, {"train_loss", "val_loss"})``.

    Returns
    -------
    TrainResult
        The kept epoch, the losses and the wall time.

    Raises
    ------
    ConfigError
        If there are no training or validation windows, or a window length exceeds ``T``.
    """
    x_tr, y_tr, m_tr = (torch.as_tensor(a) for a in train)
    x_va, y_va, m_va = (torch.as_tensor(a) for a in val)
    x_tr, y_tr, x_va, y_va = x_tr.float(), y_tr.float(), x_va.float(), y_va.float()
    if len(x_tr) == 0 or len(x_va) == 0:
        raise ConfigError(
            f"fit_model: need training and validation windows, got {len(x_tr)} and {len(x_va)}; "
            "use more data or shorter window_choices_s"
        )
    t_max = x_tr.shape[1]
    steps = [int(s) for s in window_steps]
    if not steps or max(steps) > t_max or min(steps) < 1:
        raise ConfigError(f"fit_model: window lengths {steps} must be in [1, {t_max}]")
    teacher = bool(getattr(model, "teacher_forced", False))
    t0, c0 = time.perf_counter(), time.process_time()
    with thread_limit(cfg.num_threads):
        torch.manual_seed(seed)
        gen = torch.Generator().manual_seed(seed)
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.learning_rate, weight_decay=cfg.weight_decay)
        n_params = sum(p.numel() for p in model.parameters() if p.requires_grad)
        best = (float("inf"), 0)
        best_state = copy.deepcopy(model.state_dict())
        history: list[dict[str, float]] = []
        val_batches = _batches(len(x_va), 4 * cfg.batch_size, None)
        epochs_run = 0
        for epoch in range(1, cfg.max_epochs + 1):
            epochs_run = epoch
            set_learning_rate(opt, cfg, epoch)
            model.train()
            pool = torch.arange(len(x_tr))
            if cfg.max_train_windows is not None and cfg.max_train_windows < len(x_tr):
                pool = torch.randperm(len(x_tr), generator=gen)[: cfg.max_train_windows]
            total, count = 0.0, 0
            for idx in _batches(len(pool), cfg.batch_size, gen):
                rows = pool[idx]
                n = steps[int(torch.randint(len(steps), (1,), generator=gen))]
                xb, yb, mb = x_tr[rows, t_max - n :], y_tr[rows], m_tr[rows]
                pred = model(xb, yb) if teacher else model(xb)
                loss = masked_mse(pred, yb, mb)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                opt.step()
                total += float(loss.detach()) * len(rows)
                count += len(rows)
            model.eval()
            v_se, v_n = 0.0, 0.0
            with torch.no_grad():
                for j, rows in enumerate(val_batches):
                    n = steps[j % len(steps)]
                    xb, yb, mb = x_va[rows, t_max - n :], y_va[rows], m_va[rows]
                    pred = model(xb, yb) if teacher else model(xb)
                    w = float(mb.sum()) * pred.shape[-1]
                    v_se += float(masked_mse(pred, yb, mb)) * w
                    v_n += w
            val_loss = v_se / max(v_n, 1.0)
            train_loss = total / max(count, 1)
            history.append(
                {
                    "epoch": float(epoch),
                    "train_loss": train_loss,
                    "val_loss": val_loss,
                    "wall_s": round(time.perf_counter() - t0, 2),
                }
            )
            if val_loss < best[0] * (1 - 1e-4):
                best = (val_loss, epoch)
                best_state = copy.deepcopy(model.state_dict())
            if progress is not None:
                progress(epoch, cfg.max_epochs, {"train_loss": train_loss, "val_loss": val_loss})
            if epoch - best[1] >= cfg.patience:
                break
        model.load_state_dict(best_state)
        model.eval()
    return TrainResult(
        best_epoch=best[1],
        best_val_loss=best[0],
        epochs_run=epochs_run,
        wall_s=round(time.perf_counter() - t0, 2),
        cpu_s=round(time.process_time() - c0, 2),
        n_parameters=n_params,
        history=history,
    )


def fit_interaction_model(
    model: nn.Module,
    tr: Sequence[torch.Tensor],
    va: Sequence[torch.Tensor],
    *,
    window_steps: Sequence[int],
    cfg: TrainConfig,
    loss_cfg: InteractionConfig,
    seed: int,
    progress: Callable[[int, int, dict[str, float]], None] | None = None,
) -> TrainResult:
    """The training loop of the interaction-aware transformer; it ends with its best validation weights.

    As :func:`fit_model` (AdamW, the cosine schedule, one input length drawn per batch, early
    stopping), with the loss of :func:`~mpcmerge.prediction.models.interaction.interaction_loss`.

    Parameters
    ----------
    model
        An :class:`~mpcmerge.prediction.models.interaction.InteractionTransformer`.
    tr, va
        ``(x, y, mask, context, merge_labels, merge_known)`` tensors of the training and
        validation windows (normalised inputs ``(N, T, F)``, targets ``(N, H, 4)``, mask
        ``(N, H)``, context ``(N, 10)``, merge labels and their known mask ``(N, J)``).
    window_steps
        Input lengths to draw from.
    cfg
        Optimisation settings.
    loss_cfg
        The loss weights.
    seed
        Seed of the batch order and the window draws.
    progress
        Per-epoch callback.

    Notes
    -----
    Early stopping watches the trajectories' validation loss (the mean's MSE plus the winning
    mode's): the mode and merge classifiers' validation losses are far noisier on few vehicles
    and would stop the trajectories early. Each epoch's record also holds every part.
    """
    from mpcmerge.prediction.models.interaction import interaction_loss

    if len(tr[0]) == 0 or len(va[0]) == 0:
        raise ConfigError("fit_interaction_model: need training and validation windows")
    steps = [int(s) for s in window_steps]
    t_max = tr[0].shape[1]
    mcfg, tcfg = loss_cfg, cfg
    t0, c0 = time.perf_counter(), time.process_time()
    history: list[dict[str, float]] = []
    with thread_limit(tcfg.num_threads):
        torch.manual_seed(seed)
        gen = torch.Generator().manual_seed(seed)
        opt = torch.optim.AdamW(model.parameters(), lr=tcfg.learning_rate, weight_decay=tcfg.weight_decay)
        best = (float("inf"), 0)
        best_state = copy.deepcopy(model.state_dict())
        epochs_run = 0
        for epoch in range(1, tcfg.max_epochs + 1):
            epochs_run = epoch
            set_learning_rate(opt, tcfg, epoch)
            model.train()
            pool = torch.arange(len(tr[0]))
            if tcfg.max_train_windows is not None and tcfg.max_train_windows < len(pool):
                pool = torch.randperm(len(pool), generator=gen)[: tcfg.max_train_windows]
            total, count = 0.0, 0
            for idx in torch.split(torch.randperm(len(pool), generator=gen), tcfg.batch_size):
                rows = pool[idx]
                n_in = steps[int(torch.randint(len(steps), (1,), generator=gen))]
                out = model(tr[0][rows, t_max - n_in :], tr[3][rows])
                loss, _ = interaction_loss(out, tr[1][rows], tr[2][rows], tr[4][rows], tr[5][rows], mcfg)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(model.parameters(), tcfg.grad_clip)
                opt.step()
                total += float(loss.detach()) * len(rows)
                count += len(rows)
            model.eval()
            v_sum, v_n = 0.0, 0
            parts_sum: dict[str, float] = {}
            with torch.no_grad():
                for j, rows in enumerate(torch.split(torch.arange(len(va[0])), 4 * tcfg.batch_size)):
                    n_in = steps[j % len(steps)]
                    out = model(va[0][rows, t_max - n_in :], va[3][rows])
                    loss, parts = interaction_loss(
                        out, va[1][rows], va[2][rows], va[4][rows], va[5][rows], mcfg
                    )
                    v_sum += float(loss) * len(rows)
                    v_n += len(rows)
                    for key, value in parts.items():
                        parts_sum[key] = parts_sum.get(key, 0.0) + value * len(rows)
            val_loss = (parts_sum["mean"] + mcfg.mode_weight * parts_sum["wta"]) / max(v_n, 1)
            rec = {
                "epoch": float(epoch),
                "train_loss": total / max(count, 1),
                "val_loss": val_loss,
                "val_total_loss": v_sum / max(v_n, 1),
                **{f"val_{k}": v / max(v_n, 1) for k, v in parts_sum.items()},
                "wall_s": round(time.perf_counter() - t0, 2),
            }
            history.append(rec)
            if val_loss < best[0] * (1 - 1e-4):
                best = (val_loss, epoch)
                best_state = copy.deepcopy(model.state_dict())
            if progress is not None:
                progress(epoch, tcfg.max_epochs, {"train_loss": rec["train_loss"], "val_loss": val_loss})
            if epoch - best[1] >= tcfg.patience:
                break
        model.load_state_dict(best_state)
        model.eval()
    return TrainResult(
        best_epoch=best[1],
        best_val_loss=best[0],
        epochs_run=epochs_run,
        wall_s=round(time.perf_counter() - t0, 2),
        cpu_s=round(time.process_time() - c0, 2),
        n_parameters=sum(p.numel() for p in model.parameters() if p.requires_grad),
        history=history,
    )

"""Configuration of the learned predictors and of their training (no torch import here)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpcmerge.exceptions import ConfigError
from mpcmerge.prediction.features import INPUT_FEATURES, check_features
from mpcmerge.prediction.windows import WindowConfig

__all__ = [
    "DECODING_MODES",
    "DEFAULT_FEATURES",
    "InteractionConfig",
    "LSTMConfig",
    "PipelineConfig",
    "TrainConfig",
    "TransformerConfig",
]

DECODING_MODES: tuple[str, str] = ("direct", "rollout")
"""``direct``: all horizon steps decoded at once from learned queries; ``rollout``: the paper's
one-step-ahead prediction fed back as the next decoder input (autoregressive)."""

DEFAULT_FEATURES: tuple[str, ...] = ("ds", "dd", "vs", "v", "d", "s")
"""Inputs of the default models: eq. 22 as displacements, plus the absolute lateral offset and
station (where the vehicle is on the site: in which lane, how far the acceleration lane still
goes). The style-conditioned models add ``"p"``."""


def _positive_int(obj: object, name: str) -> None:
    value = getattr(obj, name)
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ConfigError(f"{type(obj).__name__}.{name} must be a positive integer, got {value!r}")


def _fraction(obj: object, name: str, *, upper_open: bool = True) -> None:
    value = getattr(obj, name)
    ok = (
        isinstance(value, int | float)
        and np.isfinite(value)
        and value >= 0
        and (value < 1 if upper_open else value <= 1)
    )
    if not ok:
        raise ConfigError(f"{type(obj).__name__}.{name} must be in [0, 1), got {value!r}")


@dataclass(frozen=True, kw_only=True)
class TransformerConfig:
    """Size and decoding of :class:`~mpcmerge.prediction.models.transformer.TrajectoryTransformer`.

    The default is small enough to train in a few minutes on two CPU cores;
    :meth:`paper` gives the paper's size (12 heads, 4 + 4 layers, a 64-neuron feed-forward).
    """

    d_model: int = 64
    """Width of the embedding of the input features (divisible by ``n_heads``)."""
    n_heads: int = 4
    """Attention heads (eqs. 11–12)."""
    n_encoder_layers: int = 2
    """Encoder layers."""
    n_decoder_layers: int = 2
    """Decoder layers."""
    d_ff: int = 128
    """Hidden width of the position-wise feed-forward network."""
    dropout: float = 0.0
    """Dropout after the embedding and the sub-layers (none inside attention); 0 by default:
    early stopping regularises, and dropout on CPU costs much time."""
    decoding: str = "direct"
    """One of :data:`DECODING_MODES`."""
    patch_steps: int = 5
    """Output steps per decoder token (5 steps = 0.5 s at 10 Hz); the rollout's "one step"."""

    def __post_init__(self) -> None:
        for name in ("d_model", "n_heads", "n_encoder_layers", "n_decoder_layers", "d_ff", "patch_steps"):
            _positive_int(self, name)
        if self.d_model % self.n_heads:
            raise ConfigError(
                f"TransformerConfig.d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads}); "
                f"e.g. d_model={self.n_heads * max(1, round(self.d_model / self.n_heads))}"
            )
        _fraction(self, "dropout")
        if self.decoding not in DECODING_MODES:
            raise ConfigError(
                f"TransformerConfig.decoding must be one of {list(DECODING_MODES)}, got {self.decoding!r}"
            )

    @classmethod
    def paper(cls, **overrides: Any) -> TransformerConfig:
        """The paper's size: 12 heads, 4 encoder and 4 decoder layers, feed-forward 64, width 96."""
        values: dict[str, Any] = {
            "d_model": 96,
            "n_heads": 12,
            "n_encoder_layers": 4,
            "n_decoder_layers": 4,
            "d_ff": 64,
            "dropout": 0.1,
        }
        values.update(overrides)
        return cls(**values)


@dataclass(frozen=True, kw_only=True)
class InteractionConfig:
    """Size of the default ``transformer`` of ``mpcmerge predict train`` (interaction-aware, multimodal).

    The network is :class:`~mpcmerge.prediction.models.interaction.InteractionTransformer`. Its
    encoder reads the history tokens and four scene tokens (the acceleration lane left and the
    target-lane leader, target-lane follower and own-lane leader of
    :mod:`mpcmerge.prediction.context`); its decoder writes a mean trajectory and ``n_modes``
    modes; two small heads give the modes' probabilities and the probability of being in the
    target lane by each time of the merge grid.
    """

    d_model: int = 64
    """Token width (divisible by ``n_heads``)."""
    n_heads: int = 4
    """Attention heads."""
    n_encoder_layers: int = 2
    """Encoder layers (over history and scene tokens)."""
    n_decoder_layers: int = 2
    """Decoder layers (patch queries attending to the encoder)."""
    d_ff: int = 128
    """Feed-forward width."""
    dropout: float = 0.0
    """Dropout after embeddings and sub-layers."""
    patch_steps: int = 10
    """Output steps per decoder token (10 steps = 1 s at 10 Hz)."""
    n_modes: int = 6
    """Modes ``K`` (3–6 is the usual range; minADE/minFDE are reported at this K)."""
    merge_step_s: float = 0.5
    """Spacing of the merge-probability grid ``τ = merge_step_s, 2·merge_step_s, …`` up to the horizon [s]."""
    mode_weight: float = 1.0
    """Weight of the winner-takes-all loss of the modes (the mean's MSE has weight 1)."""
    cls_weight: float = 0.5
    """Weight of the cross-entropy of the mode probabilities (target: the winning mode)."""
    merge_weight: float = 0.5
    """Weight of the binary cross-entropy of the merge probabilities."""

    def __post_init__(self) -> None:
        for name in (
            "d_model",
            "n_heads",
            "n_encoder_layers",
            "n_decoder_layers",
            "d_ff",
            "patch_steps",
            "n_modes",
        ):
            _positive_int(self, name)
        if self.d_model % self.n_heads:
            raise ConfigError(
                f"InteractionConfig.d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})"
            )
        _fraction(self, "dropout")
        for name in ("merge_step_s", "mode_weight", "cls_weight", "merge_weight"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not np.isfinite(value) or value < 0:
                raise ConfigError(f"InteractionConfig.{name} must be a non-negative number, got {value!r}")
        if self.merge_step_s <= 0:
            raise ConfigError(f"InteractionConfig.merge_step_s must be positive, got {self.merge_step_s!r}")


@dataclass(frozen=True, kw_only=True)
class LSTMConfig:
    """Size of :class:`~mpcmerge.prediction.models.lstm.LSTMEncoderDecoder` (the paper's LSTM baseline)."""

    hidden_size: int = 64
    """Hidden state width of the encoder and the decoder."""
    n_layers: int = 2
    """Stacked layers in each."""
    step_embedding: int = 16
    """Width of the learned per-step input of the decoder."""
    dropout: float = 0.0
    """Dropout between stacked layers (0, as the transformer's)."""

    def __post_init__(self) -> None:
        for name in ("hidden_size", "n_layers", "step_embedding"):
            _positive_int(self, name)
        _fraction(self, "dropout")


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """Optimisation and early stopping (the same for every learned model)."""

    batch_size: int = 128
    """Windows per batch."""
    learning_rate: float = 2e-3
    """AdamW peak learning rate."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    max_epochs: int = 24
    """Upper bound on epochs (the cosine schedule spans them)."""
    patience: int = 8
    """Stop after this many epochs without a better validation loss; the best weights are kept
    (8: the validation vehicles are few and their loss is noisy from epoch to epoch)."""
    grad_clip: float = 1.0
    """Gradient norm clip."""
    num_threads: int = 1
    """torch CPU threads during training (fixed so that results are reproducible). One thread:
    on a shared two-core machine two threads were four times slower (OpenMP spinning)."""
    max_train_windows: int | None = None
    """Train on at most this many windows per epoch (a fresh seeded sample each epoch; ``None``:
    all). A sample of 6000 halves the time but cost 2.5 % of validation RMSE on the SUMO default."""
    lr_schedule: str = "cosine"
    """``"cosine"``: the learning rate decays to 5 % over ``max_epochs`` (early stopping may end
    sooner); ``"constant"``."""

    def __post_init__(self) -> None:
        for name in ("batch_size", "max_epochs", "patience", "num_threads"):
            _positive_int(self, name)
        for name in ("learning_rate", "grad_clip"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not np.isfinite(value) or value <= 0:
                raise ConfigError(f"TrainConfig.{name} must be a positive number, got {value!r}")
        if not isinstance(self.weight_decay, int | float) or self.weight_decay < 0:
            raise ConfigError(f"TrainConfig.weight_decay must be >= 0, got {self.weight_decay!r}")
        if self.max_train_windows is not None:
            _positive_int(self, "max_train_windows")
        if self.lr_schedule not in ("cosine", "constant"):
            raise ConfigError(
                f"TrainConfig.lr_schedule must be 'cosine' or 'constant', got {self.lr_schedule!r}"
            )


@dataclass(frozen=True, kw_only=True)
class PipelineConfig:
    """Everything ``mpcmerge predict train`` does: windows, split, models, training, margins."""

    seed: int = 0
    """Seed of the split, the initialisation, the batches and dropout."""
    split: tuple[float, ...] = (0.7, 0.05, 0.1, 0.15)
    """Shares of train / validation / calibration / test vehicles (stratified by style). The
    default transformer's conformal margins and merge calibration are fitted on the validation
    and calibration vehicles together (with three shares, train / validation / test, on the
    validation vehicles). The test vehicles are the same for three and four shares with the same
    test share."""
    windows: WindowConfig = field(default_factory=WindowConfig)
    """Window definitions."""
    interaction: InteractionConfig = field(default_factory=InteractionConfig)
    """Size of the default ``transformer`` (interaction-aware, multimodal, calibrated)."""
    train_interaction: bool = True
    """Train the default ``transformer`` (file ``transformer.pt``)."""
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    """Size of the previous, single-trajectory transformer (``transformer_<decoding>``; the
    decoding field is overridden per trained variant)."""
    lstm: LSTMConfig = field(default_factory=LSTMConfig)
    """LSTM baseline size."""
    train: TrainConfig = field(default_factory=TrainConfig)
    """Optimisation."""
    features: tuple[str, ...] = DEFAULT_FEATURES
    """Input features (without ``"p"``; the conditioned models add it)."""
    decoding_modes: tuple[str, ...] = ()
    """Decoding modes of the previous single-trajectory transformer to train (``"direct"``,
    ``"rollout"``; none by default, ``mpcmerge predict train --compare`` trains ``direct``);
    without ``train_interaction`` the better on validation becomes the default."""
    per_style: bool = False
    """Also train one previous transformer per style (as the paper) in the better decoding mode."""
    train_lstm: bool = False
    """Train the LSTM baseline (``--compare`` or ``--lstm``)."""
    margin_quantile: float = 0.95
    """Quantile of the margins: the conformal level of the default transformer's, the
    validation-error quantile of the others' (``s_margin_m`` / ``d_margin_m``)."""
    conformal_levels: tuple[float, ...] = (0.9, 0.95)
    """Levels of the conformal margins fitted (and reported); ``margin_quantile`` is one of them."""
    selection_horizons_s: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 5.0, 8.0, 10.0)
    """Validation selection (window, decoding mode, conditioned vs per style) minimises the mean
    position RMSE over these horizons (those within the horizon)."""

    def __post_init__(self) -> None:
        if not isinstance(self.seed, int) or isinstance(self.seed, bool):
            raise ConfigError(f"PipelineConfig.seed must be an integer, got {self.seed!r}")
        split = tuple(float(x) for x in self.split)
        if len(split) not in (3, 4) or min(split) < 0 or abs(sum(split) - 1) > 1e-9 or min(split[1:]) == 0:
            raise ConfigError(
                f"PipelineConfig.split must be three (train, validation, test) or four (train, "
                f"validation, calibration, test) shares summing to 1, none but train empty, got "
                f"{self.split!r}"
            )
        object.__setattr__(self, "split", split)
        feats = check_features(self.features)
        if "p" in feats:
            raise ConfigError(
                f"PipelineConfig.features must not contain 'p' (the conditioned models add it); valid "
                f"names are {[f for f in INPUT_FEATURES if f != 'p']}"
            )
        object.__setattr__(self, "features", feats)
        modes = tuple(self.decoding_modes)
        if any(m not in DECODING_MODES for m in modes) or len(set(modes)) != len(modes):
            raise ConfigError(
                f"PipelineConfig.decoding_modes must be distinct modes among {list(DECODING_MODES)}, "
                f"got {modes!r}"
            )
        object.__setattr__(self, "decoding_modes", modes)
        if not modes and not self.train_interaction:
            raise ConfigError(
                "PipelineConfig: nothing to train; set train_interaction or give decoding_modes"
            )
        if self.per_style and not modes:
            raise ConfigError("PipelineConfig.per_style needs a decoding mode of the previous transformer")
        levels = tuple(float(x) for x in self.conformal_levels)
        if not levels or any(not 0 < x < 1 for x in levels):
            raise ConfigError(
                f"PipelineConfig.conformal_levels must be levels in (0, 1), got {self.conformal_levels!r}"
            )
        object.__setattr__(self, "conformal_levels", levels)
        if self.train_interaction and not any(abs(x - self.margin_quantile) < 1e-12 for x in levels):
            raise ConfigError(
                f"PipelineConfig.margin_quantile ({self.margin_quantile}) must be one of the conformal "
                f"levels {list(levels)}"
            )
        if not 0 < self.margin_quantile < 1:
            raise ConfigError(
                f"PipelineConfig.margin_quantile must be in (0, 1), got {self.margin_quantile!r}"
            )
        object.__setattr__(self, "selection_horizons_s", tuple(float(h) for h in self.selection_horizons_s))

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (nested dataclasses as mappings)."""
        out: dict[str, Any] = dataclasses.asdict(self)
        out["windows"] = self.windows.to_dict()
        for k in ("split", "features", "decoding_modes", "selection_horizons_s", "conformal_levels"):
            out[k] = list(out[k])
        return out

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> PipelineConfig:
        """Inverse of :meth:`to_dict` (strict: unknown keys are rejected)."""
        from mpcmerge.config import from_mapping

        vals = dict(values)
        for key, typ in (
            ("windows", WindowConfig),
            ("interaction", InteractionConfig),
            ("transformer", TransformerConfig),
            ("lstm", LSTMConfig),
            ("train", TrainConfig),
        ):
            if key in vals and isinstance(vals[key], Mapping):
                sub = dict(vals[key])
                if key == "windows" and "window_choices_s" in sub:
                    sub["window_choices_s"] = tuple(sub["window_choices_s"])
                vals[key] = from_mapping(typ, sub, source=f"PipelineConfig.{key}")
        for key in ("split", "features", "decoding_modes", "selection_horizons_s", "conformal_levels"):
            if key in vals:
                vals[key] = tuple(vals[key])
        return from_mapping(cls, vals, source="PipelineConfig")

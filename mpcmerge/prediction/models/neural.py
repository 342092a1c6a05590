"""Learned predictors (:class:`TransformerPredictor`, :class:`LSTMPredictor`): fitting and checkpoints.

A learned predictor is a trained network plus everything needed to use it: the window definition,
the input features, the normalisation statistics (fitted on the training windows), the input
window chosen on validation, and the validation-error margins. :meth:`NeuralPredictor.fit` makes
one from training and validation windows; :meth:`NeuralPredictor.save` writes a checkpoint that
:func:`load_predictor` reads back with ``torch.load(weights_only=True)``.

Checkpoint layout (a ``torch.save`` dict of plain values and tensors)::

    format = "mpcmerge-prediction-checkpoint", format_version = 1, kind = "transformer" | "lstm",
    mpcmerge_version, torch_version, name, model_config, dims, window_config, normalizer,
    input_window_s, margins, style, default_p_aggressive, train_summary, state_dict, sha256

``sha256`` (written by :func:`save_checkpoint`) is :func:`checkpoint_digest` of every other field,
the tensors by dtype, shape and bytes: ``torch.load`` does not check the bytes of a tensor, so a
flipped bit in the weights would otherwise load silently. Checkpoints without it (written before
it existed) still load.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from mpcmerge import __version__
from mpcmerge.exceptions import ConfigError, ModelFormatError
from mpcmerge.prediction.config import LSTMConfig, TrainConfig, TransformerConfig
from mpcmerge.prediction.features import (
    Normalizer,
    check_features,
    decode_targets,
    encode_targets,
    input_features,
)
from mpcmerge.prediction.margins import MarginTable
from mpcmerge.prediction.models.checkpoint import CHECKSUM_KEY, checkpoint_digest, save_checkpoint
from mpcmerge.prediction.models.core import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_FORMAT_VERSION,
    WindowPredictor,
    checkpoint_head,
    position_rmse,
    selection_score,
    window_p,
    with_trained_window,
)
from mpcmerge.prediction.models.fit import TrainResult, fit_model
from mpcmerge.prediction.models.lstm import LSTMEncoderDecoder
from mpcmerge.prediction.models.transformer import TrajectoryTransformer
from mpcmerge.prediction.windows import STYLE_CODES, WindowConfig, WindowSet

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_FORMAT_VERSION",
    "LSTMPredictor",
    "NeuralPredictor",
    "TransformerPredictor",
    "checkpoint_digest",
    "load_predictor",
    "position_rmse",
    "save_checkpoint",
    "window_p",
]

_INFER_CHUNK = 1024

_selection_score = selection_score


class NeuralPredictor(WindowPredictor):
    """A trained network behind the :class:`~mpcmerge.prediction.base.Predictor` protocol.

    Use :meth:`fit` or :func:`load_predictor` rather than the constructor.

    Parameters
    ----------
    model
        The trained network (in eval mode).
    model_config
        Its configuration.
    window_config
        Windows it was trained on (its step and horizon).
    normalizer
        Input/target statistics of the training windows (also fixes the feature list).
    input_window_s
        Input window used for prediction (one of ``window_config.window_choices_s``).
    margins
        Validation-error quantiles.
    name
        Report name.
    style
        ``"normal"`` / ``"aggressive"`` for a per-style model, ``None`` otherwise.
    default_p_aggressive
        Style probability used by a conditioned model when the caller gives none (the training
        share of aggressive vehicles).
    train_summary
        JSON-able facts about the training (losses, epochs, window selection).
    """

    kind: ClassVar[str] = ""

    def __init__(
        self,
        model: nn.Module,
        *,
        model_config: TransformerConfig | LSTMConfig,
        window_config: WindowConfig,
        normalizer: Normalizer,
        input_window_s: float,
        margins: MarginTable | None,
        name: str,
        style: str | None = None,
        default_p_aggressive: float | None = None,
        train_summary: Mapping[str, Any] | None = None,
    ) -> None:
        if input_window_s not in window_config.window_choices_s:
            raise ConfigError(
                f"input_window_s={input_window_s} is not one of the trained windows "
                f"{list(window_config.window_choices_s)}"
            )
        self.model = model.eval()
        self.model_config = model_config
        self.window_config = window_config
        self.normalizer = normalizer
        self.input_window_s = float(input_window_s)
        self.margins = margins
        self.name = name
        self.style = style
        self.default_p_aggressive = default_p_aggressive
        self.train_summary: dict[str, Any] = dict(train_summary or {})
        self.step_s = window_config.step_s
        self.input_step_s = window_config.input_step_s
        self.window_steps = window_config.window_steps(input_window_s)
        self.max_horizon_s = window_config.horizon_s
        self.uses_style = "p" in normalizer.features

    # -- construction -------------------------------------------------------------------------

    @classmethod
    def build_model(
        cls,
        model_config: TransformerConfig | LSTMConfig,
        *,
        n_features: int,
        horizon_steps: int,
        max_input_steps: int,
        input_ratio: int = 1,
    ) -> nn.Module:
        """A freshly initialised network of this kind."""
        raise NotImplementedError

    @classmethod
    def fit(
        cls,
        train: WindowSet,
        val: WindowSet,
        *,
        model_config: TransformerConfig | LSTMConfig,
        features: Sequence[str],
        train_config: TrainConfig | None = None,
        seed: int = 0,
        style: str | None = None,
        margin_quantile: float = 0.95,
        selection_horizons_s: Sequence[float] = (1.0, 2.0, 3.0, 4.0, 5.0, 8.0, 10.0),
        name: str | None = None,
        progress: Callable[[int, int, dict[str, float]], None] | None = None,
    ) -> NeuralPredictor:
        """Train a predictor on ``train`` with early stopping on ``val``.

        Parameters
        ----------
        train, val
            Windows of the training and validation vehicles (same :class:`WindowConfig`).
        model_config
            Network size (and decoding mode for the transformer).
        features
            Input features (:data:`~mpcmerge.prediction.features.INPUT_FEATURES`); with ``"p"``
            the model is conditioned on the style (the windows' ground-truth style code in
            training; 0.5 where unknown).
        train_config
            Optimisation (default :class:`TrainConfig`).
        seed
            Seed of the initialisation and the training loop.
        style
            Train a per-style model on the windows of this style only (``"normal"`` or
            ``"aggressive"``).
        margin_quantile
            Quantile of the validation error kept as margins.
        selection_horizons_s
            The input window is chosen among ``window_choices_s`` by the mean validation
            position RMSE at these horizons.
        name
            Report name (default: the kind, decoding and style).
        progress
            Per-epoch callback (see :func:`~mpcmerge.prediction.models.fit.fit_model`).

        Returns
        -------
        NeuralPredictor
            Trained, with margins; ``train_summary`` holds the losses and the window selection.

        Raises
        ------
        ConfigError
            On unknown features or style, mismatched window configurations, or no windows.
        """
        feats = check_features(features)
        tcfg = train_config or TrainConfig()
        if train.config != val.config:
            raise ConfigError("fit: training and validation windows were cut with different WindowConfigs")
        if style is not None:
            if style not in STYLE_CODES:
                raise ConfigError(f"fit: style must be one of {list(STYLE_CODES)} or None, got {style!r}")
            if "p" in feats:
                raise ConfigError(
                    "fit: a per-style model is not conditioned on the style; drop 'p' from features"
                )
            train = train.subset(train.style == STYLE_CODES[style])
            val = val.subset(val.style == STYLE_CODES[style])
        wcfg = train.config
        tau = train.future_times_s()
        p_tr, p_va = window_p(train), window_p(val)
        x_tr = input_features(train.inputs, feats, p_tr)
        y_tr = encode_targets(train.inputs[:, -1], train.targets, tau)
        norm = Normalizer.fit(feats, x_tr, y_tr, train.mask)
        x_va = input_features(val.inputs, feats, p_va)
        y_va = encode_targets(val.inputs[:, -1], val.targets, tau)
        arrays_tr = (
            norm.norm_inputs(x_tr).astype(np.float32),
            norm.norm_targets(y_tr).astype(np.float32),
            train.mask,
        )
        arrays_va = (
            norm.norm_inputs(x_va).astype(np.float32),
            norm.norm_targets(y_va).astype(np.float32),
            val.mask,
        )
        torch.manual_seed(seed)
        model = cls.build_model(
            model_config,
            n_features=len(feats),
            horizon_steps=wcfg.horizon_steps,
            max_input_steps=wcfg.max_window_steps,
            input_ratio=wcfg.input_ratio,
        )
        result: TrainResult = fit_model(
            model,
            arrays_tr,
            arrays_va,
            window_steps=[wcfg.window_steps(w) for w in wcfg.window_choices_s],
            cfg=tcfg,
            seed=seed,
            progress=progress,
        )
        vehicles, first = np.unique(train.vehicle_id, return_index=True)
        share = float(np.mean(train.style[first] == 1))
        pred = cls(
            model,
            model_config=model_config,
            window_config=wcfg,
            normalizer=norm,
            input_window_s=wcfg.window_choices_s[-1],
            margins=None,
            name=name or cls.default_name(model_config, style, "p" in feats),
            style=style,
            default_p_aggressive=share if "p" in feats else None,
        )
        # choose the input window on validation, then fit the margins there
        scores: dict[str, float] = {}
        best_w, best_score, best_future = wcfg.window_choices_s[-1], math.inf, None
        with torch.no_grad():
            for w in wcfg.window_choices_s:
                fut = pred.with_window(w).predict_states(val.inputs, p_va, wcfg.horizon_steps)
                score = _selection_score(
                    position_rmse(fut, val.targets, val.mask), wcfg.step_s, selection_horizons_s
                )
                scores[str(float(w))] = round(score, 6)
                if score < best_score:
                    best_w, best_score, best_future = w, score, fut
        if best_future is None:  # only if every score is NaN
            raise ConfigError(f"fit: validation scores are not finite ({scores}); the training diverged")
        pred.input_window_s = float(best_w)
        pred.window_steps = wcfg.window_steps(best_w)
        err = best_future - val.targets
        pred.margins = MarginTable.fit(
            err[..., 0], err[..., 1], val.mask, val.style, tau, quantile=margin_quantile
        )
        pred.train_summary = {
            **result.to_dict(),
            "n_train_windows": len(train),
            "n_val_windows": len(val),
            "n_train_vehicles": len(vehicles),
            "n_val_vehicles": len(np.unique(val.vehicle_id)),
            "seed": seed,
            "train_config": dataclasses.asdict(tcfg),
            "val_selection_score_by_window_m": scores,
            "val_selection_score_m": round(best_score, 6),
        }
        return pred

    @staticmethod
    def default_name(
        model_config: TransformerConfig | LSTMConfig, style: str | None, conditioned: bool
    ) -> str:
        """Report name, e.g. ``transformer_direct``, ``transformer_rollout_normal``, ``lstm``."""
        raise NotImplementedError

    # -- prediction -----------------------------------------------------------------------------

    def with_window(self, window_s: float) -> NeuralPredictor:
        """The same predictor reading another of its trained input windows."""
        return with_trained_window(self, window_s)

    def predict_normalised(
        self, states: np.ndarray, p_aggressive: np.ndarray | None, n_steps: int
    ) -> np.ndarray:
        """Network output (normalised targets) of windows, ``(N, n_steps, 4)``; see :meth:`predict_states`."""
        if n_steps > self.window_config.horizon_steps:
            raise ConfigError(
                f"{self.name}: {n_steps} steps exceed the trained horizon of "
                f"{self.window_config.horizon_steps}"
            )
        win = states[:, states.shape[1] - self.window_steps :]
        if win.shape[1] < self.window_steps:
            raise ConfigError(
                f"{self.name}: windows have {states.shape[1]} samples, the predictor reads "
                f"{self.window_steps}"
            )
        x = self.normalizer.norm_inputs(input_features(win, self.normalizer.features, p_aggressive))
        xt = torch.as_tensor(x, dtype=torch.float32)
        outs = []
        with torch.inference_mode():
            for lo in range(0, len(xt), _INFER_CHUNK):
                outs.append(self.model.generate(xt[lo : lo + _INFER_CHUNK], n_steps).double().numpy())  # type: ignore[operator]
        return np.concatenate(outs) if outs else np.zeros((0, n_steps, 4))

    def predict_states(self, states: np.ndarray, p_aggressive: np.ndarray | None, n_steps: int) -> np.ndarray:
        """Future states of resampled windows ``(N, T, 4)`` -> ``(N, n_steps, 4)``.

        The network's output, made physical: speeds are clipped at 0 and the station is made
        non-decreasing from the anchor's (vehicles do not reverse).
        """
        z = self.predict_normalised(states, p_aggressive, n_steps)
        tau = self.step_s * np.arange(1, n_steps + 1)
        out = decode_targets(states[:, -1], self.normalizer.denorm_targets(z), tau)
        # vehicles do not reverse: speeds >= 0 and the station never decreases
        out[..., 2:] = np.maximum(out[..., 2:], 0.0)
        out[..., 0] = np.maximum.accumulate(np.maximum(out[..., 0], states[:, -1:, 0]), axis=1)
        return out

    # -- persistence ----------------------------------------------------------------------------

    def to_checkpoint(self) -> dict[str, Any]:
        """The checkpoint dict (see the module docstring)."""
        return {
            **checkpoint_head(self.kind, self.name, self.model_config),
            "dims": {
                "n_features": len(self.normalizer.features),
                "horizon_steps": self.window_config.horizon_steps,
                "max_input_steps": self.window_config.max_window_steps,
                "input_ratio": self.window_config.input_ratio,
            },
            "window_config": self.window_config.to_dict(),
            "normalizer": self.normalizer.to_dict(),
            "input_window_s": self.input_window_s,
            "margins": None if self.margins is None else self.margins.to_dict(),
            "style": self.style,
            "default_p_aggressive": self.default_p_aggressive,
            "train_summary": self.train_summary,
            "state_dict": self.model.state_dict(),
        }

    def save(self, path: str | Path) -> Path:
        """Write the checkpoint atomically with its digest (:func:`save_checkpoint`); returns the path."""
        return save_checkpoint(self.to_checkpoint(), path)


class TransformerPredictor(NeuralPredictor):
    """The paper's transformer (:class:`~mpcmerge.prediction.models.transformer.TrajectoryTransformer`)."""

    kind = "transformer"
    model_config: TransformerConfig

    @classmethod
    def build_model(
        cls,
        model_config: TransformerConfig | LSTMConfig,
        *,
        n_features: int,
        horizon_steps: int,
        max_input_steps: int,
        input_ratio: int = 1,
    ) -> nn.Module:
        """A freshly initialised :class:`TrajectoryTransformer`."""
        if not isinstance(model_config, TransformerConfig):
            raise ConfigError(
                f"TransformerPredictor needs a TransformerConfig, got {type(model_config).__name__}"
            )
        return TrajectoryTransformer(
            model_config,
            n_features=n_features,
            horizon_steps=horizon_steps,
            max_input_steps=max_input_steps,
            input_ratio=input_ratio,
        )

    @staticmethod
    def default_name(
        model_config: TransformerConfig | LSTMConfig, style: str | None, conditioned: bool
    ) -> str:
        """``transformer_<decoding>[_<style>]``."""
        decoding = getattr(model_config, "decoding", "direct")
        return f"transformer_{decoding}" + (f"_{style}" if style else "")


class LSTMPredictor(NeuralPredictor):
    """The LSTM encoder–decoder baseline (:class:`~mpcmerge.prediction.models.lstm.LSTMEncoderDecoder`)."""

    kind = "lstm"
    model_config: LSTMConfig

    @classmethod
    def build_model(
        cls,
        model_config: TransformerConfig | LSTMConfig,
        *,
        n_features: int,
        horizon_steps: int,
        max_input_steps: int,
        input_ratio: int = 1,
    ) -> nn.Module:
        """A freshly initialised :class:`LSTMEncoderDecoder`."""
        if not isinstance(model_config, LSTMConfig):
            raise ConfigError(f"LSTMPredictor needs an LSTMConfig, got {type(model_config).__name__}")
        return LSTMEncoderDecoder(
            model_config, n_features=n_features, horizon_steps=horizon_steps, max_input_steps=max_input_steps
        )

    @staticmethod
    def default_name(
        model_config: TransformerConfig | LSTMConfig, style: str | None, conditioned: bool
    ) -> str:
        """``lstm[_<style>]``."""
        return "lstm" + (f"_{style}" if style else "")


_KINDS: dict[str, tuple[type[NeuralPredictor], type[TransformerConfig] | type[LSTMConfig]]] = {
    "transformer": (TransformerPredictor, TransformerConfig),
    "lstm": (LSTMPredictor, LSTMConfig),
}


def load_predictor(path: str | Path) -> NeuralPredictor:
    """Read a checkpoint written by :meth:`NeuralPredictor.save`.

    Uses ``torch.load(..., weights_only=True)``: loading runs no code from the file.

    Raises
    ------
    ModelFormatError
        If the file is missing, unreadable or truncated, not a prediction checkpoint (e.g. a style
        model file), of another format version, its content differs from its stored digest (a
        flipped byte), or its weights do not fit its configuration.
    """
    path = Path(path)
    fix = "retrain it with `mpcmerge predict train --data DIR --out DIR`"
    if path.is_dir():
        raise ModelFormatError(
            f"{path}: a folder, not a checkpoint file (a model folder is read by load_models); {fix}"
        )
    if not path.is_file():
        raise ModelFormatError(f"{path}: checkpoint file does not exist; {fix}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises assorted types (RuntimeError, UnpicklingError, EOFError …)
        reason = next((ln.strip() for ln in str(exc).splitlines() if "error" in ln.lower()), str(exc).strip())
        raise ModelFormatError(
            f"{path}: not a readable mpcmerge prediction checkpoint ({type(exc).__name__}: {reason[:300]}); "
            f"the file is corrupt or truncated, or holds objects other than plain values and tensors; {fix}"
        ) from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        got = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ModelFormatError(
            f"{path}: not an mpcmerge prediction checkpoint (format {got!r}, expected {CHECKPOINT_FORMAT!r})"
        )
    if ckpt.get("format_version") != CHECKPOINT_FORMAT_VERSION:
        raise ModelFormatError(
            f"{path}: checkpoint format version {ckpt.get('format_version')!r} (mpcmerge "
            f"{ckpt.get('mpcmerge_version')!r}); this mpcmerge ({__version__}) reads version "
            f"{CHECKPOINT_FORMAT_VERSION}; {fix}"
        )
    stored = ckpt.get(CHECKSUM_KEY)
    if stored is not None and stored != checkpoint_digest(ckpt):
        raise ModelFormatError(
            f"{path}: checksum mismatch: the checkpoint's content changed after it was written "
            f"(corrupted or edited: its SHA-256 differs from the stored one); {fix}"
        )
    kind = ckpt.get("kind")
    if kind == "interaction":
        from mpcmerge.prediction.models.multimodal import InteractionPredictor

        try:
            return InteractionPredictor.from_checkpoint(ckpt)  # type: ignore[return-value]
        except ModelFormatError as exc:
            raise ModelFormatError(f"{path}: {exc}; {fix}") from exc
    if kind not in _KINDS:
        raise ModelFormatError(
            f"{path}: unknown model kind {kind!r}; expected one of {sorted([*_KINDS, 'interaction'])}"
        )
    pred_cls, cfg_cls = _KINDS[kind]
    try:
        model_config = cfg_cls(**ckpt["model_config"])
        window_config = WindowConfig.from_dict(ckpt["window_config"])
        normalizer = Normalizer.from_dict(ckpt["normalizer"])
        dims = {k: int(v) for k, v in ckpt["dims"].items()}
        margins = None if ckpt["margins"] is None else MarginTable.from_dict(ckpt["margins"])
        model = pred_cls.build_model(model_config, **dims)
        model.load_state_dict(ckpt["state_dict"], strict=True)
        return pred_cls(
            model,
            model_config=model_config,
            window_config=window_config,
            normalizer=normalizer,
            input_window_s=float(ckpt["input_window_s"]),
            margins=margins,
            name=str(ckpt["name"]),
            style=ckpt["style"],
            default_p_aggressive=ckpt["default_p_aggressive"],
            train_summary=ckpt["train_summary"],
        )
    except ModelFormatError as exc:
        raise ModelFormatError(f"{path}: {exc}") from exc
    except (KeyError, TypeError, ValueError, RuntimeError, ConfigError) as exc:
        raise ModelFormatError(
            f"{path}: checkpoint does not match this mpcmerge's {kind} model "
            f"({type(exc).__name__}: {exc}); {fix}"
        ) from exc

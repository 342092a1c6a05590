"""The default ``transformer``: interaction-aware, multimodal and calibrated (:class:`InteractionPredictor`).

It reads the vehicle's window (as the paper's transformer, conditioned on the style
probability) and the scene around it (:class:`~mpcmerge.prediction.context.SceneContext`), and
returns a :class:`~mpcmerge.prediction.base.Prediction` with

* the **mean** trajectory (``s_m, d_m, v_mps``; its own MSE-trained head),
* ``K`` **modes** with probabilities (``modes``, ``mode_probs``),
* **split-conformal margins** around the mean (``s_margin_m``, ``d_margin_m`` at
  ``PipelineConfig.margin_quantile``; :class:`~mpcmerge.prediction.conformal.ConformalMargins`,
  fitted on calibration vehicles),
* the calibrated probability of having entered the target lane by each time (``p_merge``;
  :class:`~mpcmerge.prediction.conformal.MergeCalibration`). The merge head is trained and
  calibrated on vehicles right of the target lane (the acceleration lane); a vehicle in the lane
  has ``p_merge = 1``, and one left of it (the next lane over) gets the modes' probability share
  whose path is in the lane by each time, not the head's output.

Without a scene (``context=None``, or :meth:`predict` of the protocol) it sees an empty road
around the vehicle: give it the scene wherever there is one (every closed loop of
:mod:`mpcmerge.sim` does).

Fitting (:meth:`InteractionPredictor.fit`): training windows for the weights, validation
windows for early stopping, the input window and the conformal scales, calibration windows for
the conformal quantiles and the merge calibration. The checkpoint is the learned predictors'
(:mod:`.neural`) with ``kind = "interaction"`` and the extra fields ``context_mean``,
``context_std``, ``site``, ``conformal``, ``merge_calibration``, ``merge_tau_s`` and
``mode_sigma``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from mpcmerge.exceptions import ConfigError, ModelFormatError
from mpcmerge.prediction.base import Prediction
from mpcmerge.prediction.config import InteractionConfig, TrainConfig
from mpcmerge.prediction.conformal import ConformalMargins, MergeCalibration, box_scale, merge_labels
from mpcmerge.prediction.context import (
    CONTEXT_FEATURES,
    SceneContext,
    SiteGeometry,
    context_features_batch,
    empty_context_features,
)
from mpcmerge.prediction.features import (
    Normalizer,
    check_features,
    decode_targets,
    encode_targets,
    input_features,
)
from mpcmerge.prediction.models.core import (
    WindowPredictor,
    check_p_aggressive,
    checkpoint_head,
    output_grid,
    position_rmse,
    selection_score,
    window_p,
    with_trained_window,
)
from mpcmerge.prediction.models.fit import fit_interaction_model, thread_limit
from mpcmerge.prediction.models.interaction import InteractionTransformer
from mpcmerge.prediction.windows import WindowConfig, WindowSet, resample_states

__all__ = ["CONTEXT_KEY", "InteractionPredictor"]

logger = logging.getLogger(__name__)

CONTEXT_KEY = "context"
"""Key of the ``(N, 10)`` context features in :attr:`WindowSet.extra`."""


def _interp_matrix(x: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """``(len(x), len(grid))`` weights of ``np.interp(x, grid, ·)`` (held constant outside the grid)."""
    xc = np.clip(x, grid[0], grid[-1])
    j = np.clip(np.searchsorted(grid, xc, side="right") - 1, 0, len(grid) - 2)
    frac = (xc - grid[j]) / (grid[j + 1] - grid[j])
    w = np.zeros((len(x), len(grid)))
    rows = np.arange(len(x))
    w[rows, j] = 1.0 - frac
    w[rows, j + 1] += frac
    return w


def _physical(out: np.ndarray, anchor_s: np.ndarray) -> np.ndarray:
    """Speeds >= 0 and a station that never decreases from the anchor's (last axis: channels)."""
    out[..., 2:] = np.maximum(out[..., 2:], 0.0)
    out[..., 0] = np.maximum.accumulate(np.maximum(out[..., 0], anchor_s), axis=-1)
    return out


def _bucket(n: int) -> int:
    """The batch size a batch of ``n`` is padded to: the next power of two."""
    return 1 << max(0, int(n) - 1).bit_length()


class InteractionPredictor(WindowPredictor):
    """The interaction-aware multimodal transformer behind the predictor protocol.

    Use :meth:`fit` or :func:`~mpcmerge.prediction.models.neural.load_predictor`.
    """

    kind: ClassVar[str] = "interaction"
    uses_context: ClassVar[bool] = True

    def __init__(
        self,
        model: InteractionTransformer,
        *,
        model_config: InteractionConfig,
        window_config: WindowConfig,
        normalizer: Normalizer,
        context_mean: np.ndarray,
        context_std: np.ndarray,
        site: SiteGeometry,
        input_window_s: float,
        merge_tau_s: np.ndarray,
        conformal: ConformalMargins | None = None,
        margin_quantile: float = 0.95,
        merge_calibration: MergeCalibration | None = None,
        mode_sigma: np.ndarray | None = None,
        name: str = "transformer",
        default_p_aggressive: float | None = None,
        train_summary: Mapping[str, Any] | None = None,
    ) -> None:
        if input_window_s not in window_config.window_choices_s:
            raise ConfigError(
                f"input_window_s={input_window_s} is not one of {list(window_config.window_choices_s)}"
            )
        self.model = model.eval()
        self.model_config = model_config
        self.window_config = window_config
        self.normalizer = normalizer
        self.context_mean = np.asarray(context_mean, float)
        self.context_std = np.asarray(context_std, float)
        self.site = site
        self.input_window_s = float(input_window_s)
        self.merge_tau_s = np.asarray(merge_tau_s, float)
        self.conformal = conformal
        self.margin_quantile = float(margin_quantile)
        self.margins = conformal.table(margin_quantile) if conformal is not None else None
        self.merge_calibration = merge_calibration
        self.mode_sigma = mode_sigma
        self.name = name
        self.default_p_aggressive = default_p_aggressive
        self.train_summary: dict[str, Any] = dict(train_summary or {})
        self.step_s = window_config.step_s
        self.input_step_s = window_config.input_step_s
        self.window_steps = window_config.window_steps(input_window_s)
        self.max_horizon_s = window_config.horizon_s
        self.uses_style = "p" in normalizer.features
        self._compiled: dict[tuple[int, ...], Any] = {}

    compiled_inference: ClassVar[bool] = True
    """Run the network as a frozen TorchScript trace (``torch.jit.trace`` + ``torch.jit.freeze``):
    the same numbers (checked against the eager module on the first batch of every shape), about
    1 ms less per call here (``benchmarks/bench_prediction.py``). ONNX Runtime was not taken: the
    ``onnx`` exporter needs a protobuf newer than the one Ray's pin allows."""

    def warm_up(self, max_batch: int = 16) -> None:
        """Compile the network for every batch bucket up to ``max_batch`` vehicles now.

        A bucket is compiled on its first batch otherwise (0.1–0.4 s, once per process): a
        real-time caller does it before the first control step.
        """
        n_ctx = len(self.context_mean)
        n_feat = len(self.normalizer.features)
        with torch.inference_mode():
            for b in sorted({_bucket(n) for n in range(1, max_batch + 1)}):
                self._network(torch.zeros(b, self.window_steps, n_feat), torch.zeros(b, n_ctx))

    def _network(self, x: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The network on normalised inputs (in inference mode).

        Compiled once per batch bucket (:func:`_bucket`: the batch is padded to the next power of
        two, so that a few fixed shapes serve every batch), and the rows of the batch returned.
        """
        if not self.compiled_inference:
            return tuple(self.model(x, c))
        n = x.shape[0]
        b = _bucket(n)
        if b != n:
            x = torch.cat([x, x[-1:].expand(b - n, *x.shape[1:])])
            c = torch.cat([c, c[-1:].expand(b - n, *c.shape[1:])])
        return tuple(out[:n] for out in self._network_fixed(x, c))

    def _network_fixed(self, x: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, ...]:
        key = tuple(x.shape) + tuple(c.shape)
        traced = self._compiled.get(key)
        if traced is None:
            eager = tuple(self.model(x, c))
            traced = False
            try:
                with warnings.catch_warnings(), torch.inference_mode(False), torch.no_grad():
                    warnings.simplefilter("ignore")
                    candidate = torch.jit.freeze(torch.jit.trace(self.model, (x.clone(), c.clone())))
                    same = tuple(candidate(x.clone(), c.clone()))
                if all(torch.allclose(a, b, rtol=1e-5, atol=1e-6) for a, b in zip(eager, same, strict=True)):
                    traced = candidate
            except (
                RuntimeError,
                torch.jit.Error,
            ) as exc:  # pragma: no cover - a torch build without TorchScript
                logger.debug("%s: TorchScript trace failed (%s); eager inference", self.name, exc)
            self._compiled[key] = traced
            return eager
        if traced is False:
            return tuple(self.model(x, c))
        return tuple(traced(x, c))

    @property
    def n_modes(self) -> int:
        """``K``."""
        return int(self.model_config.n_modes)

    def with_window(self, window_s: float) -> InteractionPredictor:
        """The same predictor reading another of its trained input windows."""
        return with_trained_window(self, window_s)

    # -- the network on arrays ----------------------------------------------------------------

    def forecast_windows(
        self,
        states: np.ndarray,
        p_aggressive: np.ndarray | None,
        context: np.ndarray | None,
        n_steps: int,
        *,
        calibrated: bool = True,
    ) -> dict[str, np.ndarray]:
        """Everything the network says about windows ``(N, T, 4)`` with context features ``(N, 10)``.

        Returns
        -------
        dict
            ``mean`` ``(N, n_steps, 4)`` and ``modes`` ``(N, K, n_steps, 4)`` (physical states,
            channels ``s, d, vs, v``), ``probs`` ``(N, K)``, ``p_merge`` ``(N, J)`` on
            :attr:`merge_tau_s` (calibrated unless ``calibrated=False`` or not fitted).
        """
        if n_steps > self.window_config.horizon_steps:
            raise ConfigError(
                f"{self.name}: {n_steps} steps exceed the trained horizon {self.window_config.horizon_steps}"
            )
        n = len(states)
        win = states[:, states.shape[1] - self.window_steps :]
        if win.shape[1] < self.window_steps:
            raise ConfigError(
                f"{self.name}: windows have {states.shape[1]} samples, the predictor reads "
                f"{self.window_steps}"
            )
        if context is None:
            context = empty_context_features(states[:, -1, 0], self.site)
        p = p_aggressive if p_aggressive is not None else np.full(n, self.default_p_aggressive or 0.5)
        x = self.normalizer.norm_inputs(input_features(win, self.normalizer.features, p))
        c = (np.asarray(context, float) - self.context_mean) / self.context_std
        with torch.inference_mode():
            mean, modes, logits, merge = self._network(
                torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(c, dtype=torch.float32)
            )
            probs = torch.softmax(logits, dim=-1).double().numpy()
            raw_merge = torch.sigmoid(merge).double().numpy()
            mean_np = mean[:, :n_steps].double().numpy()
            modes_np = modes[:, :, :n_steps].double().numpy()
        tau = self.step_s * np.arange(1, n_steps + 1)
        last = states[:, -1]
        mean_x = _physical(
            decode_targets(last, self.normalizer.denorm_targets(mean_np), tau), last[:, None, 0]
        )
        k = modes_np.shape[1]
        flat = modes_np.reshape(n * k, n_steps, 4)
        modes_x = decode_targets(np.repeat(last, k, axis=0), self.normalizer.denorm_targets(flat), tau)
        modes_x = _physical(modes_x, np.repeat(last[:, None, 0], k, axis=0)).reshape(n, k, n_steps, 4)
        p_merge = raw_merge
        if calibrated and self.merge_calibration is not None:
            p_merge = self.merge_calibration.apply(raw_merge)
        return {
            "mean": mean_x,
            "modes": modes_x,
            "probs": probs,
            "p_merge": np.maximum.accumulate(p_merge, axis=1),
        }

    def predict_states(self, states: np.ndarray, p_aggressive: np.ndarray | None, n_steps: int) -> np.ndarray:
        """The mean future of windows on an empty road, ``(N, n_steps, 4)`` (:class:`WindowPredictor`)."""
        return self.forecast_windows(states, p_aggressive, None, n_steps)["mean"]

    def window_forecasts(self, windows: WindowSet, *, calibrated: bool = True) -> dict[str, np.ndarray]:
        """:meth:`forecast_windows` of a :class:`WindowSet` (its ``extra["context"]``, its styles).

        Up to the windows' horizon or the model's, whichever is shorter.
        """
        if CONTEXT_KEY not in windows.extra:
            raise ConfigError(f"{self.name}: the windows carry no scene context; build them with context")
        out: dict[str, list[np.ndarray]] = {}
        for lo in range(0, len(windows), 1024):
            rows = slice(lo, lo + 1024)
            part = self.forecast_windows(
                windows.inputs[rows],
                window_p(windows)[rows] if self.uses_style else None,
                windows.extra[CONTEXT_KEY][rows],
                min(windows.targets.shape[1], self.window_config.horizon_steps),
                calibrated=calibrated,
            )
            for key, val in part.items():
                out.setdefault(key, []).append(val)
        return {k: np.concatenate(v) for k, v in out.items()}

    # -- the protocol ------------------------------------------------------------------------

    def predict_arrays_batch(
        self,
        histories: Sequence[tuple[np.ndarray, np.ndarray]],
        horizon_s: float,
        *,
        dt_s: float = 0.1,
        p_aggressive: Sequence[float | None] | None = None,
        vehicle_ids: Sequence[int | None] | None = None,
        context: Sequence[SceneContext | None] | None = None,
    ) -> list[Prediction]:
        """Forecasts of several vehicles from ``(t_s, states)`` arrays, each with its scene.

        Parameters
        ----------
        histories, horizon_s, dt_s, p_aggressive, vehicle_ids
            As :meth:`WindowPredictor.predict_arrays_batch`.
        context
            One :class:`~mpcmerge.prediction.context.SceneContext` (or ``None``: an empty road)
            per history.
        """
        return self._predict_scene(self.window_histories(histories), horizon_s, dt_s, p_aggressive, context)

    def predict_batch(
        self,
        histories: Sequence[Any],
        horizon_s: float,
        *,
        dt_s: float = 0.1,
        p_aggressive: Sequence[float | None] | None = None,
        context: Sequence[SceneContext | None] | None = None,
    ) -> list[Prediction]:
        """:meth:`WindowPredictor.predict_batch` with an optional scene per history."""
        from mpcmerge.prediction.models.core import history_states

        span = self.input_step_s * (self.window_steps - 1)
        return self._predict_scene(
            [history_states(h, span) for h in histories], horizon_s, dt_s, p_aggressive, context
        )

    def _predict_arrays(
        self,
        arrays: Sequence[tuple[np.ndarray, np.ndarray]],
        horizon_s: float,
        dt_s: float,
        p_aggressive: Sequence[float | None] | None,
    ) -> list[Prediction]:
        return self._predict_scene(arrays, horizon_s, dt_s, p_aggressive, None)

    def _predict_scene(
        self,
        arrays: Sequence[tuple[np.ndarray, np.ndarray]],
        horizon_s: float,
        dt_s: float,
        p_aggressive: Sequence[float | None] | None,
        context: Sequence[SceneContext | None] | None,
    ) -> list[Prediction]:
        tau = output_grid(horizon_s, dt_s)
        self._check_horizon(float(tau[-1]))
        n = len(arrays)
        ps = [check_p_aggressive(p) for p in (p_aggressive or [None] * n)]
        scenes = list(context) if context is not None else [None] * n
        if len(ps) != n or len(scenes) != n:
            raise ConfigError(
                f"{self.name}: {n} histories, {len(ps)} style probabilities, {len(scenes)} scenes"
            )
        if n == 0:
            return []
        n_steps = int(np.ceil(tau[-1] / self.step_s - 1e-6))
        offsets = self.input_step_s * np.arange(-(self.window_steps - 1), 1)
        states = np.stack([resample_states(t, x, t[-1] + offsets) for t, x in arrays])
        ctx = context_features_batch(states[:, -1, :3], scenes, self.site)
        p_used = [p if p is not None else self.default_p_aggressive for p in ps]
        p_arr = np.array([0.5 if p is None else p for p in p_used], dtype=float) if self.uses_style else None
        out = self.forecast_windows(states, p_arr, ctx, n_steps)
        # every path (mean and modes of every vehicle) onto the caller's grid in one product:
        # w[k, j] is the linear-interpolation weight of model step j (0: the anchor) at tau[k]
        grid = self.step_s * np.arange(0, n_steps + 1)
        paths = np.concatenate(
            [out["mean"][:, None, :, :3], out["modes"][..., :3]], axis=1
        )  # (N, 1 + K, n, 3)
        if len(tau) == n_steps and np.allclose(tau, grid[1:], rtol=0, atol=1e-9):
            on_tau = paths  # the caller's grid is the model's
        else:
            anchor = np.broadcast_to(states[:, None, None, -1, :3], (n, paths.shape[1], 1, 3))
            full = np.concatenate([anchor, paths], axis=2).transpose(0, 1, 3, 2)  # (N, 1 + K, 3, n + 1)
            on_tau = (full @ _interp_matrix(tau, grid).T).transpose(0, 1, 3, 2)  # (N, 1 + K, len(tau), 3)
        d_now = states[:, -1, 1]
        right, left = self.site.right_d_m, self.site.right_d_m + self.site.lane_width_m  # the lane's edges
        inside_now = (d_now >= right) & (d_now < left)
        w_m = _interp_matrix(tau, np.r_[0.0, self.merge_tau_s])
        pm = np.concatenate([inside_now[:, None].astype(float), out["p_merge"]], axis=1) @ w_m.T
        pm = np.where(inside_now[:, None], 1.0, np.maximum.accumulate(np.clip(pm, 0.0, 1.0), axis=1))
        probs = out["probs"] / out["probs"].sum(axis=1, keepdims=True)
        left_now = d_now >= left
        if left_now.any():
            # the merge head learnt (and was calibrated on) vehicles right of the target lane:
            # "entered" is its centre crossing the right boundary, which a vehicle in the lane to
            # the left has done already (the head says 1 for it). For such a vehicle the
            # probability is the modes' share whose path is in the lane by each step.
            d_modes = on_tau[left_now, 1:, :, 1]  # (n_left, K, len(tau))
            entered = np.maximum.accumulate((d_modes >= right) & (d_modes < left), axis=2)
            pm[left_now] = np.clip((probs[left_now, :, None] * entered).sum(axis=1), 0.0, 1.0)
        if self.margins is not None:
            s_margin, d_margin = self.margins.margins_batch(tau, ps)
        else:
            s_margin = d_margin = np.zeros((n, len(tau)))
        t0 = np.array([float(a[0][-1]) for a in arrays])
        return Prediction.batch(
            t0[:, None] + tau,
            on_tau[:, 0],
            s_margin,
            d_margin,
            predictor=self.name,
            p_aggressive=[p_used[i] if self.uses_style else ps[i] for i in range(n)],
            quantile=self.margin_quantile if self.margins is not None else None,
            modes=on_tau[:, 1:],
            mode_probs=probs,
            p_merge=pm,
        )

    # -- fitting ------------------------------------------------------------------------------

    @classmethod
    def fit(
        cls,
        train: WindowSet,
        val: WindowSet,
        cal: WindowSet,
        *,
        site: SiteGeometry,
        model_config: InteractionConfig | None = None,
        features: Sequence[str],
        train_config: TrainConfig | None = None,
        seed: int = 0,
        margin_quantile: float = 0.95,
        conformal_levels: Sequence[float] = (0.9, 0.95),
        selection_horizons_s: Sequence[float] = (1.0, 2.0, 3.0, 4.0, 5.0, 8.0, 10.0),
        name: str = "transformer",
        progress: Callable[[int, int, dict[str, float]], None] | None = None,
    ) -> InteractionPredictor:
        """Train on ``train`` (early stopping and window choice on ``val``), calibrate on ``cal``.

        The three window sets must carry ``extra["context"]``
        (:func:`~mpcmerge.prediction.context.window_contexts`).
        ``cal`` must hold no training vehicle; it may hold the validation vehicles (the pipeline
        calibrates on the validation and calibration vehicles together: they were never trained
        on, and more vehicles make the conformal quantiles less noisy).

        Raises
        ------
        ConfigError
            On missing context, mismatched window configurations or empty sets.
        """
        mcfg = model_config or InteractionConfig()
        tcfg = train_config or TrainConfig()
        feats = check_features(features)
        for part, ws in (("train", train), ("val", val), ("cal", cal)):
            if CONTEXT_KEY not in ws.extra:
                raise ConfigError(f"InteractionPredictor.fit: the {part} windows carry no scene context")
            if ws.config != train.config:
                raise ConfigError(
                    "InteractionPredictor.fit: the window sets were cut with different WindowConfigs"
                )
            if len(ws) == 0:
                raise ConfigError(f"InteractionPredictor.fit: no {part} windows; use more data")
        wcfg = train.config
        tau = train.future_times_s()
        n_merge = max(1, math.floor(wcfg.horizon_s / mcfg.merge_step_s + 1e-9))
        merge_tau = mcfg.merge_step_s * np.arange(1, n_merge + 1)
        tau_index = np.minimum(np.rint(merge_tau / wcfg.step_s).astype(int) - 1, wcfg.horizon_steps - 1)

        def arrays(ws: WindowSet) -> Any:
            x = input_features(ws.inputs, feats, window_p(ws))
            y = encode_targets(ws.inputs[:, -1], ws.targets, tau)
            lab, known = merge_labels(ws.targets[..., 1], ws.mask, site.right_d_m, tau_index)
            return x, y, ws.mask, ws.extra[CONTEXT_KEY], lab, known

        x_tr, y_tr, m_tr, c_tr, l_tr, k_tr = arrays(train)
        norm = Normalizer.fit(feats, x_tr, y_tr, m_tr)
        c_mean = c_tr.mean(axis=0)
        c_std = np.where(c_tr.std(axis=0) > 1e-8, c_tr.std(axis=0), 1.0)
        x_va, y_va, m_va, c_va, l_va, k_va = arrays(val)

        def tensors(
            x: np.ndarray, y: np.ndarray, m: np.ndarray, c: np.ndarray, lab: np.ndarray, known: np.ndarray
        ) -> list[torch.Tensor]:
            return [
                torch.as_tensor(norm.norm_inputs(x), dtype=torch.float32),
                torch.as_tensor(norm.norm_targets(y), dtype=torch.float32),
                torch.as_tensor(m),
                torch.as_tensor((c - c_mean) / c_std, dtype=torch.float32),
                torch.as_tensor(lab, dtype=torch.float32),
                torch.as_tensor(known),
            ]

        tr = tensors(x_tr, y_tr, m_tr, c_tr, l_tr, k_tr)
        va = tensors(x_va, y_va, m_va, c_va, l_va, k_va)
        torch.manual_seed(seed)
        model = InteractionTransformer(
            mcfg,
            n_features=len(feats),
            n_context=len(CONTEXT_FEATURES),
            horizon_steps=wcfg.horizon_steps,
            max_input_steps=wcfg.max_window_steps,
            input_ratio=wcfg.input_ratio,
            n_merge=n_merge,
        )
        steps = [wcfg.window_steps(w) for w in wcfg.window_choices_s]
        result = fit_interaction_model(
            model, tr, va, window_steps=steps, cfg=tcfg, loss_cfg=mcfg, seed=seed, progress=progress
        )
        best = (result.best_val_loss, result.best_epoch)
        fit_wall, fit_cpu = result.wall_s, result.cpu_s
        with thread_limit(tcfg.num_threads):
            vehicles, first = np.unique(train.vehicle_id, return_index=True)
            share = float(np.mean(train.style[first] == 1))
            pred = cls(
                model,
                model_config=mcfg,
                window_config=wcfg,
                normalizer=norm,
                context_mean=c_mean,
                context_std=c_std,
                site=site,
                input_window_s=wcfg.window_choices_s[-1],
                merge_tau_s=merge_tau,
                margin_quantile=margin_quantile,
                name=name,
                default_p_aggressive=share if "p" in feats else None,
            )
            scores: dict[str, float] = {}
            best_w, best_score = wcfg.window_choices_s[-1], math.inf
            for w in wcfg.window_choices_s:
                fut = pred.with_window(w).window_forecasts(val, calibrated=False)["mean"]
                score = selection_score(
                    position_rmse(fut, val.targets, val.mask), wcfg.step_s, selection_horizons_s
                )
                scores[str(float(w))] = round(score, 6)
                if score < best_score:
                    best_w, best_score = w, score
            if not math.isfinite(best_score):
                raise ConfigError(
                    f"InteractionPredictor.fit: validation scores are not finite ({scores}); the "
                    "training diverged"
                )
            pred = pred.with_window(best_w)
            # conformal box scales on the training windows (they only shape the box across steps
            # and axes; the quantile sets its size), mode bandwidths on validation, quantiles and
            # the merge map on the calibration windows
            ft = pred.window_forecasts(train, calibrated=False)["mean"]
            scale_s = box_scale(ft[..., 0] - train.targets[..., 0], train.mask)
            scale_d = box_scale(ft[..., 1] - train.targets[..., 1], train.mask)
            fv = pred.window_forecasts(val, calibrated=False)
            pos = np.sqrt(
                ((fv["modes"][..., :2] - val.targets[:, None, :, :2]) ** 2).sum(axis=-1)
            )  # (N, K, H)
            best_k = np.argmin(np.where(val.mask[:, None], pos, 0.0).sum(axis=2), axis=1)
            e_best = fv["modes"][np.arange(len(val)), best_k] - val.targets
            m = val.mask
            sig = np.sqrt(
                np.stack([((e_best[..., j] ** 2) * m).sum(0) / np.maximum(m.sum(0), 1) for j in (0, 1)])
            )
            pred.mode_sigma = np.maximum(sig, 0.05)  # (2, H): σ_s, σ_d of the winning mode
            fc = pred.window_forecasts(cal, calibrated=False)
            err_c = fc["mean"] - cal.targets
            pred.conformal = ConformalMargins.fit(
                err_c[..., 0],
                err_c[..., 1],
                cal.mask,
                cal.style,
                tau,
                scale_s,
                scale_d,
                levels=conformal_levels,
            )
            if f"{float(margin_quantile):g}" not in pred.conformal.q:
                raise ConfigError(
                    f"margin_quantile {margin_quantile} must be one of the conformal levels "
                    f"{list(conformal_levels)}"
                )
            pred.margins = pred.conformal.table(margin_quantile)
            lab_c, known_c = merge_labels(cal.targets[..., 1], cal.mask, site.right_d_m, tau_index)
            before = cal.inputs[:, -1, 1] < site.right_d_m
            pred.merge_calibration = MergeCalibration.fit(
                merge_tau, fc["p_merge"][before], lab_c[before], known_c[before]
            )
        pred.train_summary = {
            "best_epoch": best[1],
            "best_val_loss": best[0],
            "epochs_run": result.epochs_run,
            "wall_s": round(fit_wall, 2),
            "cpu_s": round(fit_cpu, 2),
            "n_parameters": sum(p.numel() for p in model.parameters() if p.requires_grad),
            "history": result.history,
            "n_train_windows": len(train),
            "n_val_windows": len(val),
            "n_cal_windows": len(cal),
            "n_train_vehicles": len(vehicles),
            "n_val_vehicles": len(np.unique(val.vehicle_id)),
            "n_cal_vehicles": len(np.unique(cal.vehicle_id)),
            "seed": seed,
            "train_config": dataclasses.asdict(tcfg),
            "val_selection_score_by_window_m": scores,
            "val_selection_score_m": round(best_score, 6),
        }
        return pred

    # -- persistence ---------------------------------------------------------------------------

    def to_checkpoint(self) -> dict[str, Any]:
        """The checkpoint dict (see the module docstring)."""
        return {
            **checkpoint_head(self.kind, self.name, self.model_config),
            "dims": {
                "n_features": len(self.normalizer.features),
                "n_context": len(CONTEXT_FEATURES),
                "horizon_steps": self.window_config.horizon_steps,
                "max_input_steps": self.window_config.max_window_steps,
                "input_ratio": self.window_config.input_ratio,
                "n_merge": len(self.merge_tau_s),
            },
            "window_config": self.window_config.to_dict(),
            "normalizer": self.normalizer.to_dict(),
            "context_mean": self.context_mean.tolist(),
            "context_std": self.context_std.tolist(),
            "site": self.site.to_dict(),
            "input_window_s": self.input_window_s,
            "merge_tau_s": self.merge_tau_s.tolist(),
            "conformal": None if self.conformal is None else self.conformal.to_dict(),
            "margin_quantile": self.margin_quantile,
            "merge_calibration": None if self.merge_calibration is None else self.merge_calibration.to_dict(),
            "mode_sigma": None if self.mode_sigma is None else np.asarray(self.mode_sigma).tolist(),
            "default_p_aggressive": self.default_p_aggressive,
            "train_summary": self.train_summary,
            "state_dict": self.model.state_dict(),
        }

    def save(self, path: str | Path) -> Path:
        """Write the checkpoint atomically with its digest; returns the path."""
        from mpcmerge.prediction.models.checkpoint import save_checkpoint

        return save_checkpoint(self.to_checkpoint(), path)

    @classmethod
    def from_checkpoint(cls, ckpt: Mapping[str, Any]) -> InteractionPredictor:
        """Rebuild from a checkpoint dict (read by :func:`~mpcmerge.prediction.models.neural.load_predictor`).

        Raises
        ------
        ModelFormatError
            If a field is missing or does not fit the network.
        """
        try:
            mcfg = InteractionConfig(**ckpt["model_config"])
            dims = {k: int(v) for k, v in ckpt["dims"].items()}
            model = InteractionTransformer(mcfg, **dims)
            model.load_state_dict(ckpt["state_dict"], strict=True)
            conformal = None if ckpt["conformal"] is None else ConformalMargins.from_dict(ckpt["conformal"])
            merge = (
                None
                if ckpt["merge_calibration"] is None
                else MergeCalibration.from_dict(ckpt["merge_calibration"])
            )
            return cls(
                model,
                model_config=mcfg,
                window_config=WindowConfig.from_dict(ckpt["window_config"]),
                normalizer=Normalizer.from_dict(ckpt["normalizer"]),
                context_mean=np.asarray(ckpt["context_mean"], float),
                context_std=np.asarray(ckpt["context_std"], float),
                site=SiteGeometry.from_dict(ckpt["site"]),
                input_window_s=float(ckpt["input_window_s"]),
                merge_tau_s=np.asarray(ckpt["merge_tau_s"], float),
                conformal=conformal,
                margin_quantile=float(ckpt["margin_quantile"]),
                merge_calibration=merge,
                mode_sigma=None if ckpt["mode_sigma"] is None else np.asarray(ckpt["mode_sigma"], float),
                name=str(ckpt["name"]),
                default_p_aggressive=ckpt["default_p_aggressive"],
                train_summary=ckpt["train_summary"],
            )
        except ModelFormatError:
            raise
        except (KeyError, TypeError, ValueError, RuntimeError, ConfigError) as exc:
            raise ModelFormatError(
                f"checkpoint does not match this mpcmerge's interaction model ({type(exc).__name__}: {exc})"
            ) from exc

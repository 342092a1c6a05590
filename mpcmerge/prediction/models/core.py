"""The machinery every window-based predictor shares: history -> resampled window -> :class:`Prediction`.

A window-based predictor only implements :meth:`WindowPredictor.predict_states` (arrays of
resampled windows in, future states out). :meth:`WindowPredictor.predict` (the :class:`Predictor`
protocol) and :meth:`WindowPredictor.predict_batch` resample a history onto the predictor's grid
with :func:`mpcmerge.prediction.windows.resample_states` — the same function that cuts the
training windows — and put the result on the caller's output grid with the margins.
"""

from __future__ import annotations

import abc
import copy
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from mpcmerge.exceptions import ConfigError, DataFormatError
from mpcmerge.prediction.base import HISTORY_COLUMNS, Prediction
from mpcmerge.prediction.margins import MarginTable
from mpcmerge.prediction.windows import STATE_COLUMNS, WindowSet, resample_states

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_FORMAT_VERSION",
    "StyleMixturePredictor",
    "WindowPredictor",
    "batch_lists",
    "check_p_aggressive",
    "check_states",
    "checkpoint_head",
    "history_states",
    "output_grid",
    "position_rmse",
    "selection_score",
    "window_p",
    "with_trained_window",
]


CHECKPOINT_FORMAT = "mpcmerge-prediction-checkpoint"
"""Value of the ``format`` field of every checkpoint."""
CHECKPOINT_FORMAT_VERSION = 1
"""Bumped whenever the checkpoint layout changes; other versions are refused."""


def checkpoint_head(kind: str, name: str, model_config: Any) -> dict[str, Any]:
    """The fields every prediction checkpoint starts with (format, versions, kind, name, configuration)."""
    import dataclasses

    import torch

    from mpcmerge import __version__

    return {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_FORMAT_VERSION,
        "kind": kind,
        "mpcmerge_version": __version__,
        "torch_version": str(torch.__version__),
        "name": name,
        "model_config": dataclasses.asdict(model_config),
    }


def with_trained_window(pred: Any, window_s: float) -> Any:
    """A copy of a learned predictor reading another of its trained input windows.

    ``pred`` has ``window_config``, ``input_window_s``, ``window_steps`` and ``name``.

    Raises
    ------
    ConfigError
        If ``window_s`` is not one of ``pred.window_config.window_choices_s``.
    """
    if window_s not in pred.window_config.window_choices_s:
        raise ConfigError(
            f"{pred.name}: window {window_s} s is not one of the trained windows "
            f"{list(pred.window_config.window_choices_s)}"
        )
    other = copy.copy(pred)  # shallow: the network and the tables are shared
    other.input_window_s = float(window_s)
    other.window_steps = pred.window_config.window_steps(window_s)
    return other


def window_p(windows: WindowSet) -> np.ndarray:
    """Style probability of each window from its style code: 0, 1, or 0.5 where unknown."""
    return np.where(windows.style < 0, 0.5, windows.style).astype(float)


def position_rmse(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Position RMSE per step ``sqrt(mean(e_s² + e_d²))`` over valid windows, shape ``(H,)`` [m]."""
    se = ((pred[..., 0] - truth[..., 0]) ** 2 + (pred[..., 1] - truth[..., 1]) ** 2) * mask
    return np.sqrt(se.sum(axis=0) / np.maximum(mask.sum(axis=0), 1))


def selection_score(rmse: np.ndarray, step_s: float, horizons_s: Sequence[float]) -> float:
    """Mean of a per-step RMSE ``(H,)`` at the given horizons [s] (all steps if none is within ``H``)."""
    idx = [round(h / step_s) - 1 for h in horizons_s if 0 < round(h / step_s) <= len(rmse)]
    return float(np.mean(rmse[idx])) if idx else float(np.mean(rmse))


def history_states(history: pd.DataFrame, span_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(t, states)`` of a history table: shapes ``(n,)`` and ``(n, 4)`` (:data:`STATE_COLUMNS`).

    Parameters
    ----------
    history
        Canonical rows of one vehicle, increasing time.
    span_s
        Only the rows needed to interpolate the last ``span_s`` seconds are read and checked (one
        row before the span, then the span); ``None`` reads all.

    Raises
    ------
    DataFormatError
        If a column of :data:`HISTORY_COLUMNS` is missing, the table is empty, a value is not
        finite or time does not increase.
    """
    missing = [c for c in HISTORY_COLUMNS if c not in history.columns]
    if missing:
        raise DataFormatError(
            f"history lacks columns {missing}; a predictor needs the canonical columns "
            f"{list(HISTORY_COLUMNS)}"
        )
    if len(history) == 0:
        raise DataFormatError("history is empty; pass at least the current state (one row)")
    t_all = history["t_s"].to_numpy(dtype=float)
    start = 0
    if span_s is not None and len(t_all) > 2:
        start = max(0, int(np.searchsorted(t_all, t_all[-1] - span_s - 1e-9)) - 1)
    # one column at a time: selecting a list of columns copies through pandas' indexers (slow)
    x = np.column_stack([history[c].to_numpy(dtype=float)[start:] for c in STATE_COLUMNS])
    return check_states(t_all[start:], x, first_row=start)


def check_states(t: np.ndarray, states: np.ndarray, *, first_row: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Validate a history given as arrays: ``t`` ``(n,)`` strictly increasing, ``states`` ``(n, 4)``.

    ``first_row`` is the row number of ``t[0]`` in the caller's table (for the error message).

    Raises
    ------
    DataFormatError
        If the shapes disagree, the history is empty, a value is not finite or time does not increase.
    """
    t = np.asarray(t, dtype=float)
    x = np.asarray(states, dtype=float)
    if t.ndim != 1 or x.shape != (len(t), len(STATE_COLUMNS)):
        raise DataFormatError(
            f"history arrays must have shapes (n,) and (n, {len(STATE_COLUMNS)}) "
            f"(channels {list(STATE_COLUMNS)}), got {t.shape} and {x.shape}"
        )
    if len(t) == 0:
        raise DataFormatError("history is empty; pass at least the current state (one row)")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(x))):
        bad = first_row + int(np.flatnonzero(~(np.isfinite(t) & np.isfinite(x).all(axis=1)))[0])
        raise DataFormatError(f"history row {bad} holds a non-finite value; drop or repair it")
    if len(t) > 1 and not np.all(np.diff(t) > 0):
        bad = first_row + int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
        raise DataFormatError(f"history t_s must increase strictly; row {bad} does not")
    return t, x


def check_p_aggressive(p_aggressive: float | None) -> float | None:
    """Validate a style probability (``None`` or a number in [0, 1])."""
    if p_aggressive is None:
        return None
    p = float(p_aggressive)
    if not 0.0 <= p <= 1.0:
        raise ConfigError(f"p_aggressive must be in [0, 1] or None, got {p_aggressive!r}")
    return p


def batch_lists(
    n: int,
    p_aggressive: Sequence[float | None] | None,
    vehicle_ids: Sequence[int | None] | None,
    *,
    who: str,
    default_ids: Sequence[int | None] | None = None,
) -> tuple[list[float | None], list[int | None]]:
    """One style probability and one vehicle id per history of a batch call.

    ``None`` lists mean unknown probabilities and ``default_ids`` (``None`` each if not given).

    Raises
    ------
    ConfigError
        If a list's length is not ``n``; the message names ``who``.
    """
    ps: list[float | None] = list(p_aggressive) if p_aggressive is not None else [None] * n
    ids: list[int | None]
    if vehicle_ids is not None:
        ids = list(vehicle_ids)
    else:
        ids = list(default_ids) if default_ids is not None else [None] * n
    if len(ps) != n or len(ids) != n:
        raise ConfigError(f"{who}: {n} histories, {len(ps)} style probabilities, {len(ids)} vehicle ids")
    return ps, ids


def output_grid(horizon_s: float, dt_s: float) -> np.ndarray:
    """Horizons ``dt_s, 2 dt_s, …`` up to ``horizon_s`` (inclusive up to rounding) [s].

    Raises
    ------
    ConfigError
        If ``horizon_s`` or ``dt_s`` is not positive and finite, or ``dt_s > horizon_s``.
    """
    for name, value in (("horizon_s", horizon_s), ("dt_s", dt_s)):
        if not np.isfinite(value) or value <= 0:
            raise ConfigError(f"predict: {name} must be a positive finite number, got {value!r}")
    n = int(np.floor(horizon_s / dt_s + 1e-6))
    if n < 1:
        raise ConfigError(f"predict: dt_s ({dt_s}) must not exceed horizon_s ({horizon_s})")
    return dt_s * np.arange(1, n + 1)


class WindowPredictor(abc.ABC):
    """Base class of predictors that map a resampled window to future states.

    Subclasses set :attr:`name`, :attr:`step_s`, :attr:`window_steps`, :attr:`max_horizon_s`,
    :attr:`margins` and implement :meth:`predict_states`.
    """

    name: str = "window"
    """Short name used in reports."""
    step_s: float = 0.1
    """Step of :meth:`predict_states`' output [s]."""
    input_step_s: float = 0.2
    """Sampling step of the windows it reads [s]."""
    window_steps: int = 2
    """Samples of history the predictor reads (the last is the current state)."""
    max_horizon_s: float | None = None
    """Longest horizon it can predict [s] (``None``: any)."""
    margins: MarginTable | None = None
    """Error quantiles for the margins (``None``: zero margins)."""
    uses_style: bool = False
    """Whether :meth:`predict_states` reads the style probability."""
    default_p_aggressive: float | None = None
    """Style probability used when the caller gives none and the predictor needs one."""

    @abc.abstractmethod
    def predict_states(self, states: np.ndarray, p_aggressive: np.ndarray | None, n_steps: int) -> np.ndarray:
        """Future states of windows.

        Parameters
        ----------
        states
            Windows resampled every ``input_step_s``, shape ``(N, T, 4)`` with ``T >= window_steps`` (channels
            :data:`~mpcmerge.prediction.windows.STATE_COLUMNS`; the last sample is the anchor).
        p_aggressive
            ``(N,)`` style probabilities, or ``None``.
        n_steps
            Number of future steps of ``step_s`` to return.

        Returns
        -------
        numpy.ndarray
            ``(N, n_steps, 4)``: step ``k`` is ``(k + 1)·step_s`` after the anchor.
        """

    def _check_horizon(self, horizon_s: float) -> None:
        if self.max_horizon_s is not None and horizon_s > self.max_horizon_s + 1e-6:
            raise ConfigError(
                f"{self.name}: horizon_s={horizon_s} exceeds the {self.max_horizon_s} s it was trained "
                "for; ask for a shorter horizon or retrain with `mpcmerge predict train --horizon-s`"
            )

    def predict(
        self,
        history: pd.DataFrame,
        horizon_s: float,
        *,
        dt_s: float = 0.1,
        p_aggressive: float | None = None,
    ) -> Prediction:
        """Forecast one vehicle (the :class:`~mpcmerge.prediction.base.Predictor` protocol).

        Parameters
        ----------
        history
            The vehicle's rows up to now (:data:`~mpcmerge.prediction.base.HISTORY_COLUMNS`).
            Less history than the window is extended backwards at the first speed.
        horizon_s
            How far ahead [s].
        dt_s
            Output step [s].
        p_aggressive
            Style probability in [0, 1]; ``None`` for unknown.

        Returns
        -------
        Prediction
            Mean ``s, d, v`` and margins on ``t_last + dt_s, …, t_last + horizon_s``.

        Raises
        ------
        DataFormatError
            On a malformed history.
        ConfigError
            On a bad horizon, step or probability, or a horizon beyond :attr:`max_horizon_s`.
        """
        return self.predict_batch([history], horizon_s, dt_s=dt_s, p_aggressive=[p_aggressive])[0]

    def predict_batch(
        self,
        histories: Sequence[pd.DataFrame],
        horizon_s: float,
        *,
        dt_s: float = 0.1,
        p_aggressive: Sequence[float | None] | None = None,
    ) -> list[Prediction]:
        """:meth:`predict` for several vehicles at once (one model call).

        Parameters
        ----------
        histories
            One history per vehicle.
        horizon_s
            As :meth:`predict`.
        dt_s
            As :meth:`predict`.
        p_aggressive
            One probability (or ``None``) per vehicle; ``None`` for all unknown.
        """
        span = self.input_step_s * (self.window_steps - 1)
        arrays = [history_states(h, span) for h in histories]
        return self._predict_arrays(arrays, horizon_s, dt_s, p_aggressive)

    def predict_arrays(
        self,
        t_s: np.ndarray,
        states: np.ndarray,
        horizon_s: float,
        *,
        dt_s: float = 0.1,
        p_aggressive: float | None = None,
        vehicle_id: int | None = None,
    ) -> Prediction:
        """:meth:`predict` from arrays instead of a table (the closed loop's fast path).

        Parameters
        ----------
        t_s
            Observation times ``(n,)``, strictly increasing; the last is now.
        states
            ``(n, 4)`` states, channels :data:`~mpcmerge.prediction.windows.STATE_COLUMNS`.
        horizon_s, dt_s, p_aggressive
            As :meth:`predict`.
        vehicle_id
            The vehicle (unused: a window predictor needs only its states).
        """
        return self.predict_arrays_batch([(t_s, states)], horizon_s, dt_s=dt_s, p_aggressive=[p_aggressive])[
            0
        ]

    def predict_arrays_batch(
        self,
        histories: Sequence[tuple[np.ndarray, np.ndarray]],
        horizon_s: float,
        *,
        dt_s: float = 0.1,
        p_aggressive: Sequence[float | None] | None = None,
        vehicle_ids: Sequence[int | None] | None = None,
    ) -> list[Prediction]:
        """:meth:`predict_batch` from ``(t_s, states)`` arrays (see :meth:`predict_arrays`).

        ``vehicle_ids`` (one per history) is accepted for the protocol's batch form and unused: a
        window predictor needs only the states.
        """
        return self._predict_arrays(self.window_histories(histories), horizon_s, dt_s, p_aggressive)

    def window_histories(
        self, histories: Sequence[tuple[np.ndarray, np.ndarray]]
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """The checked rows of each ``(t_s, states)`` history that the input window needs.

        Only those rows (one before the window's span, then the span) are read and checked, so a
        long history costs no more than a short one.
        """
        span = self.input_step_s * (self.window_steps - 1)
        arrays = []
        for t_s, states in histories:
            t = np.asarray(t_s, dtype=float)
            start = 0
            if len(t) > 2:
                start = max(0, int(np.searchsorted(t, t[-1] - span - 1e-9)) - 1)
            arrays.append(check_states(t[start:], np.asarray(states)[start:], first_row=start))
        return arrays

    def _predict_arrays(
        self,
        arrays: Sequence[tuple[np.ndarray, np.ndarray]],
        horizon_s: float,
        dt_s: float,
        p_aggressive: Sequence[float | None] | None,
    ) -> list[Prediction]:
        tau = output_grid(horizon_s, dt_s)
        self._check_horizon(float(tau[-1]))
        ps = [check_p_aggressive(p) for p in (p_aggressive or [None] * len(arrays))]
        if len(ps) != len(arrays):
            raise ConfigError(f"predict_batch: got {len(arrays)} histories but {len(ps)} style probabilities")
        n_steps = int(np.ceil(tau[-1] / self.step_s - 1e-6))
        offsets = self.input_step_s * np.arange(-(self.window_steps - 1), 1)
        states = np.stack([resample_states(t, x, t[-1] + offsets) for t, x in arrays])  # (N, T, 4)
        t_last = [float(t[-1]) for t, _ in arrays]
        p_used = [p if p is not None else self.default_p_aggressive for p in ps]
        p_arr = None
        if self.uses_style:
            p_arr = np.array([0.5 if p is None else p for p in p_used], dtype=float)
        future = self.predict_states(states, p_arr, n_steps)  # (N, n_steps, 4)
        grid = self.step_s * np.arange(0, n_steps + 1)
        out = []
        for i in range(len(arrays)):
            path = np.concatenate([states[i, -1:], future[i]], axis=0)  # (n_steps + 1, 4)
            s, d, vs = (np.interp(tau, grid, path[:, j]) for j in range(3))
            if self.margins is not None:
                sm, dm = self.margins.margins(tau, ps[i])  # style tables mixed by the caller's p
                quant: float | None = self.margins.quantile
            else:
                sm, dm, quant = np.zeros_like(tau), np.zeros_like(tau), None
            out.append(
                Prediction(
                    t_s=t_last[i] + tau,
                    s_m=s,
                    d_m=d,
                    v_mps=vs,
                    s_margin_m=sm,
                    d_margin_m=dm,
                    predictor=self.name,
                    p_aggressive=p_used[i] if self.uses_style else ps[i],
                    quantile=quant,
                )
            )
        return out


class StyleMixturePredictor(WindowPredictor):
    """Per-style models (as the paper) behind one predictor: their forecasts mixed by ``p_aggressive``.

    The mean is ``p·aggressive + (1 - p)·normal``; the margins take each model's own style table.
    Without a probability the training share of aggressive vehicles is used.

    Parameters
    ----------
    normal, aggressive
        The two per-style predictors (same step and horizon).
    prior_p_aggressive
        ``p`` used when the caller gives none.
    name
        Report name.
    """

    def __init__(
        self,
        normal: WindowPredictor,
        aggressive: WindowPredictor,
        *,
        prior_p_aggressive: float = 0.5,
        name: str = "transformer_per_style",
    ) -> None:
        if normal.step_s != aggressive.step_s or normal.input_step_s != aggressive.input_step_s:
            raise ConfigError("StyleMixturePredictor: the two models must share step_s and input_step_s")
        self.normal, self.aggressive = normal, aggressive
        self.name = name
        self.step_s = normal.step_s
        self.input_step_s = normal.input_step_s
        self.window_steps = max(normal.window_steps, aggressive.window_steps)
        horizons = [h for h in (normal.max_horizon_s, aggressive.max_horizon_s) if h is not None]
        self.max_horizon_s = min(horizons) if horizons else None
        self.uses_style = True
        self.default_p_aggressive = check_p_aggressive(prior_p_aggressive)
        self.margins = None
        if normal.margins is not None and aggressive.margins is not None:
            mn, ma = normal.margins, aggressive.margins
            if mn.horizon_s.shape == ma.horizon_s.shape and np.allclose(mn.horizon_s, ma.horizon_s):
                p = float(prior_p_aggressive)
                self.margins = MarginTable(
                    mn.horizon_s,
                    {
                        "normal": mn.s_m["normal"],
                        "aggressive": ma.s_m["aggressive"],
                        "all": p * ma.s_m["aggressive"] + (1 - p) * mn.s_m["normal"],
                    },
                    {
                        "normal": mn.d_m["normal"],
                        "aggressive": ma.d_m["aggressive"],
                        "all": p * ma.d_m["aggressive"] + (1 - p) * mn.d_m["normal"],
                    },
                    mn.quantile,
                )

    def predict_states(self, states: np.ndarray, p_aggressive: np.ndarray | None, n_steps: int) -> np.ndarray:
        """``p·aggressive + (1 - p)·normal`` forecast, shape ``(N, n_steps, 4)``."""
        p = np.full(len(states), self.default_p_aggressive or 0.5) if p_aggressive is None else p_aggressive
        w = np.asarray(p, dtype=float)[:, None, None]
        out = np.zeros((len(states), n_steps, 4))
        if np.any(w < 1):
            out += (1 - w) * self.normal.predict_states(states, None, n_steps)
        if np.any(w > 0):
            out += w * self.aggressive.predict_states(states, None, n_steps)
        return out

"""Baselines without learning: no motion, constant velocity, constant acceleration, and the oracle.

All but the oracle are :class:`~mpcmerge.prediction.models.core.WindowPredictor` s on the same 10 Hz
windows as the learned models, so they see exactly the same history. Their margins are the
validation-error quantiles (:class:`~mpcmerge.prediction.margins.MarginTable`), fitted by the
training pipeline like those of the learned models.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from mpcmerge.exceptions import ConfigError
from mpcmerge.prediction.base import Prediction
from mpcmerge.prediction.margins import MarginTable
from mpcmerge.prediction.models.core import (
    WindowPredictor,
    batch_lists,
    check_p_aggressive,
    check_states,
    history_states,
    output_grid,
)
from mpcmerge.prediction.windows import resample_states, vehicle_series

__all__ = [
    "ConstantAccelerationPredictor",
    "ConstantVelocityPredictor",
    "NoMotionPredictor",
    "OraclePredictor",
    "slope",
]


def slope(values: np.ndarray, step_s: float) -> np.ndarray:
    """Least-squares slope over the last axis of equally spaced samples.

    Parameters
    ----------
    values
        Shape ``(N, n)`` with ``n >= 2``.
    step_s
        Spacing [s].

    Returns
    -------
    numpy.ndarray
        ``(N,)`` [unit/s].
    """
    n = values.shape[-1]
    x = step_s * (np.arange(n) - (n - 1) / 2)
    return (values @ x) / float(x @ x)


class NoMotionPredictor(WindowPredictor):
    """Everything stays where it is (a sanity row: any predictor must beat it).

    Parameters
    ----------
    margins
        Validation-error quantiles (``None``: zero margins).
    step_s
        Output step [s].
    input_step_s
        Input (window) step [s].
    """

    def __init__(
        self, *, margins: MarginTable | None = None, step_s: float = 0.1, input_step_s: float = 0.2
    ) -> None:
        self.name = "no_motion"
        self.step_s = step_s
        self.input_step_s = input_step_s
        self.window_steps = 1
        self.margins = margins

    def predict_states(self, states: np.ndarray, p_aggressive: np.ndarray | None, n_steps: int) -> np.ndarray:
        """The anchor state repeated, shape ``(N, n_steps, 4)``."""
        return np.repeat(states[:, -1:, :], n_steps, axis=1)


class ConstantVelocityPredictor(WindowPredictor):
    """Constant velocity: ``s = s_0 + vs_0·tau`` and ``d = d_0 + vd_0·tau`` (or ``d_0``).

    Parameters
    ----------
    lateral
        ``"velocity"`` extrapolates the lateral speed ``vd_0`` (least-squares slope of ``d`` over
        ``fit_s``); ``"hold"`` keeps ``d_0``.
    fit_s
        History used for ``vd_0`` [s].
    margins
        Validation-error quantiles (``None``: zero margins).
    step_s
        Output step [s].
    input_step_s
        Input (window) step [s].
    name
        Report name (default ``"cv"``, or ``"cv_hold_d"`` with ``lateral="hold"``).
    """

    def __init__(
        self,
        *,
        lateral: str = "velocity",
        fit_s: float = 0.5,
        margins: MarginTable | None = None,
        step_s: float = 0.1,
        input_step_s: float = 0.2,
        name: str | None = None,
    ) -> None:
        if lateral not in ("velocity", "hold"):
            raise ConfigError(
                f"ConstantVelocityPredictor: lateral must be 'velocity' or 'hold', got {lateral!r}"
            )
        if not np.isfinite(fit_s) or fit_s < input_step_s:
            raise ConfigError(
                f"ConstantVelocityPredictor: fit_s must be >= input_step_s ({input_step_s}), got {fit_s!r}"
            )
        self.lateral = lateral
        self.name = name or ("cv" if lateral == "velocity" else "cv_hold_d")
        self.step_s = step_s
        self.input_step_s = input_step_s
        self.window_steps = round(fit_s / input_step_s) + 1
        self.margins = margins

    def predict_states(self, states: np.ndarray, p_aggressive: np.ndarray | None, n_steps: int) -> np.ndarray:
        """Constant-velocity extrapolation, shape ``(N, n_steps, 4)``."""
        last = states[:, -1, :]  # (N, 4)
        tau = self.step_s * np.arange(1, n_steps + 1)  # (H,)
        out = np.repeat(last[:, None, :], n_steps, axis=1)
        out[..., 0] = last[:, None, 0] + last[:, None, 2] * tau
        if self.lateral == "velocity":
            vd = slope(states[:, -self.window_steps :, 1], self.input_step_s)  # (N,)
            out[..., 1] = last[:, None, 1] + vd[:, None] * tau
        return out


class ConstantAccelerationPredictor(WindowPredictor):
    """Constant longitudinal acceleration (stopping at standstill), constant lateral velocity.

    ``a_0`` is the least-squares slope of ``vs`` over ``fit_s``, clipped to ``±max_accel_mps2``;
    ``vs = max(vs_0 + a_0 tau, 0)`` and ``s`` its integral; ``v`` changes by the same amount as
    ``vs``; ``d`` as :class:`ConstantVelocityPredictor` with ``lateral="velocity"``.

    Parameters
    ----------
    fit_s
        History used for ``a_0`` and ``vd_0`` [s].
    max_accel_mps2
        Bound on ``|a_0|`` [m/s²].
    margins
        Validation-error quantiles (``None``: zero margins).
    step_s
        Output step [s].
    input_step_s
        Input (window) step [s].
    """

    def __init__(
        self,
        *,
        fit_s: float = 1.0,
        max_accel_mps2: float = 8.0,
        margins: MarginTable | None = None,
        step_s: float = 0.1,
        input_step_s: float = 0.2,
    ) -> None:
        if not np.isfinite(fit_s) or fit_s < input_step_s:
            raise ConfigError(
                f"ConstantAccelerationPredictor: fit_s must be >= input_step_s ({input_step_s}), "
                f"got {fit_s!r}"
            )
        self.name = "ca"
        self.step_s = step_s
        self.input_step_s = input_step_s
        self.window_steps = round(fit_s / input_step_s) + 1
        self.max_accel_mps2 = max_accel_mps2
        self.margins = margins

    def predict_states(self, states: np.ndarray, p_aggressive: np.ndarray | None, n_steps: int) -> np.ndarray:
        """Constant-acceleration extrapolation, shape ``(N, n_steps, 4)``."""
        last = states[:, -1, :]
        tau = self.step_s * np.arange(1, n_steps + 1)[None, :]  # (1, H)
        win = states[:, -self.window_steps :, :]
        a = np.clip(slope(win[..., 2], self.input_step_s), -self.max_accel_mps2, self.max_accel_mps2)[:, None]
        vd = slope(win[..., 1], self.input_step_s)[:, None]
        v0 = last[:, None, 2]
        # time to standstill (inf unless decelerating)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_stop = np.where(a < 0, v0 / np.maximum(-a, 1e-12), np.inf)
        te = np.minimum(tau, t_stop)  # (N, H) time spent moving
        vs = np.maximum(v0 + a * te, 0.0)
        out = np.repeat(last[:, None, :], n_steps, axis=1)
        out[..., 0] = last[:, None, 0] + v0 * te + 0.5 * a * te**2
        out[..., 1] = last[:, None, 1] + vd * tau
        out[..., 2] = vs
        out[..., 3] = np.maximum(last[:, None, 3] + (vs - v0), 0.0)
        return out


class OraclePredictor:
    """The recorded future (an upper bound for the planner): zero error, zero margins.

    Parameters
    ----------
    tracks
        Canonical track table holding the vehicles to be predicted.
    vehicle_id
        The vehicle to predict when the history has no ``vehicle_id`` column.

    Notes
    -----
    The vehicle is taken from the history's ``vehicle_id`` column (or ``vehicle_id``). Past the
    end of its track the oracle continues at the last speed; ``extra["truth"]`` tells which steps
    are recorded.
    """

    name = "oracle"

    def __init__(self, tracks: pd.DataFrame, *, vehicle_id: int | None = None) -> None:
        self.vehicle_id = vehicle_id
        self._tracks = vehicle_series(tracks)

    @classmethod
    def from_series(
        cls, series: dict[int, tuple[np.ndarray, np.ndarray]], *, vehicle_id: int | None = None
    ) -> OraclePredictor:
        """An oracle over records already split by vehicle (not copied).

        ``series``: id → ``(t, states)``, as :func:`~mpcmerge.prediction.windows.vehicle_series`
        gives them.
        """
        oracle = cls.__new__(cls)
        oracle.vehicle_id = vehicle_id
        oracle._tracks = series
        return oracle

    def predict(
        self,
        history: pd.DataFrame,
        horizon_s: float,
        *,
        dt_s: float = 0.1,
        p_aggressive: float | None = None,
    ) -> Prediction:
        """The recorded future of the history's vehicle (see the class docstring).

        Raises
        ------
        ConfigError
            If the vehicle cannot be told or is not in the tracks, or on a bad horizon/step.
        """
        t_hist, _ = history_states(history, 0.0)
        vid = None
        if "vehicle_id" in history.columns:
            vid = int(history["vehicle_id"].iloc[-1])
        return self._future(vid, float(t_hist[-1]), horizon_s, dt_s, p_aggressive)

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
        """:meth:`predict` from arrays (``t_s`` ``(n,)``, ``states`` ``(n, 4)``) of ``vehicle_id``."""
        t = np.asarray(t_s, dtype=float)
        check_states(t[-1:], np.asarray(states)[-1:], first_row=len(t) - 1)
        return self._future(vehicle_id, float(t[-1]), horizon_s, dt_s, p_aggressive)

    def predict_arrays_batch(
        self,
        histories: Sequence[tuple[np.ndarray, np.ndarray]],
        horizon_s: float,
        *,
        dt_s: float = 0.1,
        p_aggressive: Sequence[float | None] | None = None,
        vehicle_ids: Sequence[int | None] | None = None,
    ) -> list[Prediction]:
        """:meth:`predict_arrays` of several vehicles (``vehicle_ids``: one id per history).

        Raises
        ------
        ConfigError
            If the lists disagree in length, or as :meth:`predict_arrays`.
        """
        ps, ids = batch_lists(
            len(histories), p_aggressive, vehicle_ids, who="OraclePredictor.predict_arrays_batch"
        )
        return [
            self.predict_arrays(t, x, horizon_s, dt_s=dt_s, p_aggressive=p, vehicle_id=vid)
            for (t, x), p, vid in zip(histories, ps, ids, strict=True)
        ]

    def _future(
        self, vid: int | None, t_now: float, horizon_s: float, dt_s: float, p_aggressive: float | None
    ) -> Prediction:
        tau = output_grid(horizon_s, dt_s)
        check_p_aggressive(p_aggressive)
        if vid is None:
            vid = self.vehicle_id
        if vid is None:
            raise ConfigError("OraclePredictor: the history has no vehicle_id column; pass vehicle_id=")
        vid = int(vid)
        if vid not in self._tracks:
            raise ConfigError(f"OraclePredictor: vehicle {vid} is not in the tracks it was given")
        t, x = self._tracks[vid]
        times = t_now + tau
        # only the samples around the forecast are read (the whole track each step is O(track))
        lo = max(0, int(np.searchsorted(t, times[0])) - 1)
        hi = int(np.searchsorted(t, times[-1])) + 1
        fut = resample_states(t[lo:hi], x[lo:hi], times)  # lo <= len - 1 < hi: never empty
        after = times > t[-1]
        if np.any(after):
            fut[after, 0] = x[-1, 0] + x[-1, 2] * (times[after] - t[-1])
        zeros = np.zeros_like(tau)
        return Prediction(
            t_s=times,
            s_m=fut[:, 0],
            d_m=fut[:, 1],
            v_mps=fut[:, 2],
            s_margin_m=zeros,
            d_margin_m=zeros.copy(),
            predictor=self.name,
            p_aggressive=p_aggressive,
            quantile=None,
            extra={"truth": ~after},
        )

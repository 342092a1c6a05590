"""Prediction at a lower rate than planning: a forecast is reused until it is stale or wrong.

A planner at 10 Hz does not need a new trajectory forecast every 0.1 s: the transformer's inputs
are sampled every 0.2 s and a forecast made half a second ago still covers the horizon.
:class:`RefreshingPredictor` wraps any predictor and runs it again for a vehicle only when

* ``interval_s`` has passed since that vehicle's last forecast (the refresh period);
* the style probability moved by more than ``p_tolerance`` (the forecast is style-conditioned);
* the vehicle left its forecast: the observed ``s`` or ``d`` differs from the forecast at now by
  more than the forecast's own margin there plus ``min_error_m`` (an error-triggered refresh,
  so a merge the forecast did not foresee is re-predicted at once);
* or the caller asks further ahead, at another step, or back in time.

Otherwise the last forecast is re-based onto the new time grid (interpolated; past its end the
vehicle continues at the last forecast speed and the last margins are held).

For several vehicles (:meth:`RefreshingPredictor.predict_arrays_batch`), ``max_refresh`` caps
how many vehicles are re-predicted in one call for a moved style or an expired period (style
first, then the stalest), so the model calls of many vehicles spread over the steps instead of
all landing on one; the others keep their forecast one more step. Vehicles without a forecast,
or that left theirs, are always re-predicted.

A wrapped interaction-aware predictor (``uses_context``) makes the wrapper one too: the scene
given with a vehicle (``context``) goes to the model when that vehicle is re-predicted; a kept
forecast is kept whatever the scene does (a new scene is no refresh trigger).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from mpcmerge.exceptions import ConfigError
from mpcmerge.prediction.base import Prediction, Predictor
from mpcmerge.prediction.context import SceneContext
from mpcmerge.prediction.models.core import (
    batch_lists,
    check_p_aggressive,
    check_states,
    history_states,
    output_grid,
)

__all__ = ["RefreshStats", "RefreshingPredictor", "rebase"]


@dataclass
class RefreshStats:
    """How a :class:`RefreshingPredictor`'s calls were answered (per vehicle-call)."""

    calls: int = 0
    """Vehicle forecasts asked for."""
    model_calls: int = 0
    """Vehicles the wrapped model forecast (the rest were re-based)."""
    first: int = 0
    """… because the vehicle had no usable forecast (new, other step or horizon, time went back)."""
    period: int = 0
    """… because ``interval_s`` had passed."""
    style: int = 0
    """… because the style probability moved by more than ``p_tolerance``."""
    error: int = 0
    """… because the vehicle left its forecast."""

    @property
    def model_share(self) -> float:
        """Share of vehicle forecasts that ran the model (1.0 before any call)."""
        return self.model_calls / self.calls if self.calls else 1.0


def rebase(prediction: Prediction, t_now: float, horizon_s: float, dt_s: float) -> Prediction:
    """``prediction`` on the grid ``t_now + dt_s, …, t_now + horizon_s``.

    Inside the forecast: linear interpolation of every channel. After its last time: ``s``
    continues at the last forecast speed, ``d``, ``v`` and the margins are held.
    """
    tau = output_grid(horizon_s, dt_s)
    times = t_now + tau
    t = prediction.t_s
    s = np.interp(times, t, prediction.s_m)
    after = times > t[-1]
    if after.any():
        s[after] = prediction.s_m[-1] + prediction.v_mps[-1] * (times[after] - t[-1])
    return Prediction(
        t_s=times,
        s_m=s,
        d_m=np.interp(times, t, prediction.d_m),
        v_mps=np.interp(times, t, prediction.v_mps),
        s_margin_m=np.interp(times, t, prediction.s_margin_m),
        d_margin_m=np.interp(times, t, prediction.d_margin_m),
        predictor=prediction.predictor,
        p_aggressive=prediction.p_aggressive,
        quantile=prediction.quantile,
    )


@dataclass
class _Entry:
    prediction: Prediction
    t_made: float
    p: float | None
    horizon_s: float
    dt_s: float


class RefreshingPredictor:
    """Run ``predictor`` again for a vehicle only when its forecast is stale or wrong (module docstring).

    Parameters
    ----------
    predictor
        The wrapped predictor. With an array path (``predict_arrays_batch``, as the window
        predictors have) several vehicles needing a new forecast go to it in one call.
    interval_s
        Refresh period per vehicle [s]; ``0`` re-predicts every call (the wrapped predictor's
        behaviour, for comparisons).
    p_tolerance
        Largest change of the style probability a forecast is reused across.
    min_error_m
        Added to the forecast's margins in the error trigger [m] (margins of 0, as the oracle's,
        would otherwise re-predict on rounding).
    max_refresh
        At most this many period refreshes per :meth:`predict_arrays_batch` call (``None``: no cap).

    Notes
    -----
    Forecasts are kept per ``vehicle_id`` (``None`` is one vehicle of its own); :meth:`reset`
    forgets them (a new episode). :attr:`stats` counts why the model ran. :attr:`uses_context`
    is the wrapped predictor's.
    """

    uses_context: bool
    """Whether the wrapped predictor reads a scene (then the ``context`` given goes to it)."""

    def __init__(
        self,
        predictor: Predictor,
        *,
        interval_s: float = 0.5,
        p_tolerance: float = 0.05,
        min_error_m: float = 0.3,
        max_refresh: int | None = None,
    ) -> None:
        for name, value in (
            ("interval_s", interval_s),
            ("p_tolerance", p_tolerance),
            ("min_error_m", min_error_m),
        ):
            if not np.isfinite(value) or value < 0:
                raise ConfigError(f"RefreshingPredictor: {name} must be a finite number >= 0, got {value!r}")
        if max_refresh is not None and (not isinstance(max_refresh, int) or max_refresh < 1):
            raise ConfigError(
                f"RefreshingPredictor: max_refresh must be a positive integer or None, got {max_refresh!r}"
            )
        if not (hasattr(predictor, "predict_arrays_batch") or hasattr(predictor, "predict_arrays")):
            raise ConfigError(
                f"RefreshingPredictor: {type(predictor).__name__} has no array path "
                "(predict_arrays / predict_arrays_batch); wrap a window predictor or the oracle"
            )
        self.predictor = predictor
        self.name = str(predictor.name)
        self.interval_s = float(interval_s)
        self.p_tolerance = float(p_tolerance)
        self.min_error_m = float(min_error_m)
        self.max_refresh = max_refresh
        self.max_horizon_s = getattr(predictor, "max_horizon_s", None)
        self.uses_context = bool(getattr(predictor, "uses_context", False))
        self.stats = RefreshStats()
        self._cache: dict[int | None, _Entry] = {}

    def reset(self) -> None:
        """Forget every vehicle's forecast (and the counts)."""
        self._cache.clear()
        self.stats = RefreshStats()

    # -- the Predictor protocol -------------------------------------------------------------------
    def predict(
        self,
        history: pd.DataFrame,
        horizon_s: float,
        *,
        dt_s: float = 0.1,
        p_aggressive: float | None = None,
    ) -> Prediction:
        """:meth:`predict_arrays` of a history table (its ``vehicle_id`` column keys the cache)."""
        t, x = history_states(history, None)
        vid = int(history["vehicle_id"].iloc[-1]) if "vehicle_id" in history.columns else None
        return self.predict_arrays(t, x, horizon_s, dt_s=dt_s, p_aggressive=p_aggressive, vehicle_id=vid)

    def predict_arrays(
        self,
        t_s: np.ndarray,
        states: np.ndarray,
        horizon_s: float,
        *,
        dt_s: float = 0.1,
        p_aggressive: float | None = None,
        vehicle_id: int | None = None,
        context: SceneContext | None = None,
    ) -> Prediction:
        """One vehicle (see :meth:`predict_arrays_batch`)."""
        return self.predict_arrays_batch(
            [(t_s, states)],
            horizon_s,
            dt_s=dt_s,
            p_aggressive=[p_aggressive],
            vehicle_ids=[vehicle_id],
            context=None if context is None else [context],
        )[0]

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
        """Forecasts of several vehicles: reused where fresh, the rest in one model call.

        Parameters
        ----------
        histories
            ``(t_s, states)`` per vehicle (as :meth:`WindowPredictor.predict_arrays`).
        horizon_s, dt_s
            As the wrapped predictor.
        p_aggressive
            One probability (or ``None``) per vehicle.
        vehicle_ids
            One id per vehicle (the cache key); ``None``: ``0, 1, …`` by position.
        context
            One scene per vehicle (or ``None``), for a wrapped predictor that ``uses_context``
            (ignored otherwise): the re-predicted vehicles' go to the model with them.

        Raises
        ------
        ConfigError
            If the lists disagree in length, or on what the wrapped predictor rejects.
        DataFormatError
            On a malformed history.
        """
        n = len(histories)
        ps, ids = batch_lists(n, p_aggressive, vehicle_ids, who="predict_arrays_batch", default_ids=range(n))
        scenes = None
        if context is not None and self.uses_context:
            scenes = list(context)
            if len(scenes) != n:
                raise ConfigError(f"predict_arrays_batch: {n} histories but {len(scenes)} scenes")
        output_grid(horizon_s, dt_s)  # the horizon and step are checked whatever is reused
        now: list[tuple[np.ndarray, np.ndarray]] = []
        forced: list[int] = []  # re-predicted whatever the cap
        due: list[tuple[int, float, int]] = []  # (rank, -age, index): style moved (0) or period ran out (1)
        for i, (t_s, states) in enumerate(histories):
            t = np.asarray(t_s, dtype=float)
            x = np.asarray(states, dtype=float)
            check_states(t[-1:], x[-1:], first_row=len(t) - 1)
            now.append((t, x))
            p = check_p_aggressive(ps[i])
            reason = self._reason(self._cache.get(ids[i]), float(t[-1]), x[-1], p, horizon_s, dt_s)
            self.stats.calls += 1
            if reason in ("first", "error"):
                forced.append(i)
                setattr(self.stats, reason, getattr(self.stats, reason) + 1)
            elif reason is not None:
                age = float(t[-1]) - self._cache[ids[i]].t_made
                due.append((0 if reason == "style" else 1, -age, i))
        due.sort()
        cap = len(due) if self.max_refresh is None else max(0, self.max_refresh - len(forced))
        chosen = due[:cap]
        self.stats.style += sum(1 for rank, _, _ in chosen if rank == 0)
        self.stats.period += sum(1 for rank, _, _ in chosen if rank == 1)
        run = sorted(forced + [i for _, _, i in chosen])
        fresh: dict[int, Prediction] = {}
        if run:
            self.stats.model_calls += len(run)
            fresh = dict(
                zip(
                    run,
                    self._model(
                        [now[i] for i in run],
                        horizon_s,
                        dt_s,
                        [ps[i] for i in run],
                        [ids[i] for i in run],
                        None if scenes is None else [scenes[i] for i in run],
                    ),
                    strict=True,
                )
            )
        out = []
        for i in range(n):
            t_now = float(now[i][0][-1])
            if i in fresh:
                self._cache[ids[i]] = _Entry(fresh[i], t_now, ps[i], float(horizon_s), float(dt_s))
                out.append(fresh[i])
            else:
                out.append(rebase(self._cache[ids[i]].prediction, t_now, horizon_s, dt_s))
        return out

    # -- internals ---------------------------------------------------------------------------------
    def _reason(
        self,
        entry: _Entry | None,
        t_now: float,
        state: np.ndarray,
        p: float | None,
        horizon_s: float,
        dt_s: float,
    ) -> str | None:
        """Why the vehicle needs the model now (``None``: its forecast can be reused)."""
        if (
            entry is None
            or t_now < entry.t_made - 1e-9
            or abs(dt_s - entry.dt_s) > 1e-9
            or horizon_s > entry.horizon_s + 1e-9
        ):
            return "first"
        age = t_now - entry.t_made
        if p is None or entry.p is None:
            if (p is None) != (entry.p is None):
                return "style"
        elif abs(p - entry.p) > self.p_tolerance:
            return "style"
        pred = entry.prediction
        if age > 1e-9:  # the forecast at now against what is observed (s_m, d_m: state channels 0, 1)
            s_hat, d_hat, _ = pred.at(t_now)
            s_tol = float(np.interp(t_now, pred.t_s, pred.s_margin_m)) + self.min_error_m
            d_tol = float(np.interp(t_now, pred.t_s, pred.d_margin_m)) + self.min_error_m
            if abs(float(state[0]) - float(s_hat)) > s_tol or abs(float(state[1]) - float(d_hat)) > d_tol:
                return "error"
        if age >= self.interval_s - 1e-9:
            return "period"
        return None

    def _model(
        self,
        histories: list[tuple[np.ndarray, np.ndarray]],
        horizon_s: float,
        dt_s: float,
        ps: list[float | None],
        ids: list[int | None],
        scenes: list[SceneContext | None] | None = None,
    ) -> list[Prediction]:
        batch = getattr(self.predictor, "predict_arrays_batch", None)
        if batch is not None:
            extra = {} if scenes is None else {"context": scenes}
            out: list[Prediction] = batch(
                histories, horizon_s, dt_s=dt_s, p_aggressive=ps, vehicle_ids=ids, **extra
            )
            return out
        single = self.predictor.predict_arrays  # type: ignore[attr-defined]  # checked in __init__
        return [
            single(t, x, horizon_s, dt_s=dt_s, p_aggressive=p, vehicle_id=vid)
            for (t, x), p, vid in zip(histories, ps, ids, strict=True)
        ]

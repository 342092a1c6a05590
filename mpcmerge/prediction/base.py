"""The predictor protocol and its result type, shared by every trajectory predictor and the planner."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
import pandas as pd

from mpcmerge.exceptions import ConfigError

__all__ = ["HISTORY_COLUMNS", "Prediction", "Predictor"]

HISTORY_COLUMNS: tuple[str, ...] = ("t_s", "s_m", "d_m", "v_mps", "vs_mps", "vd_mps")
"""Columns a history must have (canonical track columns of one vehicle, increasing time)."""


@dataclass(frozen=True)
class Prediction:
    """A forecast of one vehicle's future, on a fixed grid of future times.

    All arrays have shape ``(H,)``: one entry per future step, ``t_s[0] > `` the last observed time.
    """

    t_s: np.ndarray
    """Absolute future times [s], strictly increasing."""
    s_m: np.ndarray
    """Predicted mean longitudinal station of the centre [m]."""
    d_m: np.ndarray
    """Predicted mean lateral offset of the centre [m] (positive to the left)."""
    v_mps: np.ndarray
    """Predicted mean longitudinal speed [m/s]."""
    s_margin_m: np.ndarray
    """Per-step uncertainty of ``s_m`` [m]: the predictor's error quantile at that horizon (and
    style), e.g. the 95 % quantile of |error| on validation vehicles; 0 for the oracle."""
    d_margin_m: np.ndarray
    """Per-step uncertainty of ``d_m`` [m], as ``s_margin_m``."""
    predictor: str
    """Name of the predictor that made it."""
    p_aggressive: float | None = None
    """Style probability the predictor used (``None`` if it used none)."""
    quantile: float | None = None
    """The quantile the margins correspond to (``None`` when margins are not quantiles)."""
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    """Anything else a predictor wants to expose (e.g. samples); not used by the planner."""
    modes: np.ndarray | None = None
    """A multimodal predictor's ``K`` futures, shape ``(K, H, 3)``: channels ``(s_m, d_m, v_mps)``
    on ``t_s`` (``None`` for a single-trajectory predictor). The mean fields above stay the
    forecast for planners that want one trajectory."""
    mode_probs: np.ndarray | None = None
    """Probabilities of the ``modes``, shape ``(K,)``, summing to 1."""
    p_merge: np.ndarray | None = None
    """Calibrated probability that the vehicle's centre has entered the target lane by
    ``t_s[k]``, shape ``(H,)``, non-decreasing in ``k`` (``None``: the predictor gives none)."""

    def __post_init__(self) -> None:
        names = ("t_s", "s_m", "d_m", "v_mps", "s_margin_m", "d_margin_m")
        arrays = [np.asarray(getattr(self, n), dtype=float) for n in names]
        h = arrays[0].shape
        if any(arr.ndim != 1 or arr.shape != h for arr in arrays):
            name, arr = next(
                (n, a) for n, a in zip(names, arrays, strict=True) if a.ndim != 1 or a.shape != h
            )
            raise ConfigError(f"Prediction.{name} must have shape {h} like t_s, got {arr.shape}")
        # one check over all six arrays (this runs every control step); the message names the first bad one
        stacked = np.stack(arrays)
        if not np.isfinite(stacked).all():
            name = names[int(np.flatnonzero(~np.isfinite(stacked).all(axis=1))[0])]
            raise ConfigError(
                f"Prediction.{name} holds non-finite values; a predictor must return finite numbers"
            )
        for name, arr in zip(names, arrays, strict=True):
            object.__setattr__(self, name, arr)
        if h[0] > 1 and not (arrays[0][1:] > arrays[0][:-1]).all():
            raise ConfigError("Prediction.t_s must be strictly increasing")
        if (stacked[4:] < 0).any():
            raise ConfigError("Prediction margins must be >= 0")
        if self.modes is not None or self.mode_probs is not None:
            modes = np.asarray(self.modes, dtype=float)
            probs = np.asarray(self.mode_probs, dtype=float)
            if modes.ndim != 3 or modes.shape[1:] != (h[0], 3) or probs.shape != (modes.shape[0],):
                raise ConfigError(
                    f"Prediction.modes must have shape (K, {h[0]}, 3) and mode_probs (K,), got "
                    f"{modes.shape} and {probs.shape}"
                )
            if not (np.isfinite(modes).all() and np.isfinite(probs).all()) or abs(probs.sum() - 1) > 1e-6:
                raise ConfigError("Prediction.modes must be finite and mode_probs finite, summing to 1")
            object.__setattr__(self, "modes", modes)
            object.__setattr__(self, "mode_probs", probs)
        if self.p_merge is not None:
            pm = np.asarray(self.p_merge, dtype=float)
            if pm.shape != h or not np.isfinite(pm).all() or (pm < 0).any() or (pm > 1).any():
                raise ConfigError(f"Prediction.p_merge must have shape {h} with values in [0, 1]")
            object.__setattr__(self, "p_merge", pm)

    @classmethod
    def batch(
        cls,
        t_s: np.ndarray,
        paths: np.ndarray,
        s_margin_m: np.ndarray,
        d_margin_m: np.ndarray,
        *,
        predictor: str,
        p_aggressive: list[float | None],
        quantile: float | None = None,
        modes: np.ndarray | None = None,
        mode_probs: np.ndarray | None = None,
        p_merge: np.ndarray | None = None,
    ) -> list[Prediction]:
        """The forecasts of ``N`` vehicles on one grid, checked together.

        The arrays are stacked over vehicles: ``t_s`` ``(N, H)``, ``paths`` ``(N, H, 3)`` (the
        means' ``s, d, v``), margins ``(N, H)``, ``modes`` ``(N, K, H, 3)``, ``mode_probs``
        ``(N, K)``, ``p_merge`` ``(N, H)``. The same checks as one ``Prediction`` each, made once on
        the stacks (a batched predictor builds its forecasts every control step); if one fails, the
        forecast that fails it is built alone to raise its error.
        """
        n = len(paths)
        arrays = [np.asarray(a, dtype=float) for a in (t_s, paths, s_margin_m, d_margin_m)]
        optional = [None if a is None else np.asarray(a, dtype=float) for a in (modes, mode_probs, p_merge)]
        shape = arrays[0].shape
        if (
            len(p_aggressive) != n
            or arrays[0].ndim != 2
            or arrays[1].shape != (*shape, 3)
            or arrays[2].shape != shape
            or arrays[3].shape != shape
        ):
            raise ConfigError(
                f"Prediction.batch: t_s {shape}, paths {arrays[1].shape}, margins {arrays[2].shape} "
                f"and {arrays[3].shape}, {len(p_aggressive)} style probabilities: expected (N, H), "
                "(N, H, 3), (N, H), (N, H) and N"
            )
        ok = (
            all(np.isfinite(a).all() for a in arrays)
            and (shape[1] < 2 or bool((np.diff(arrays[0], axis=1) > 0).all()))
            and bool((arrays[2] >= 0).all() and (arrays[3] >= 0).all())
        )
        m, pr, pm = optional
        if ok and (m is not None or pr is not None):
            ok = (
                m is not None
                and pr is not None
                and m.ndim == 4
                and m.shape[0] == n
                and m.shape[2:] == (shape[1], 3)
                and pr.shape == m.shape[:2]
                and bool(np.isfinite(m).all() and np.isfinite(pr).all())
                and bool((np.abs(pr.sum(axis=1) - 1) <= 1e-6).all())
            )
        if ok and pm is not None:
            ok = pm.shape == shape and bool(np.isfinite(pm).all() and (pm >= 0).all() and (pm <= 1).all())

        def one(i: int, checked: bool) -> Prediction:
            values: dict[str, object] = {
                "t_s": arrays[0][i],
                "s_m": arrays[1][i, :, 0],
                "d_m": arrays[1][i, :, 1],
                "v_mps": arrays[1][i, :, 2],
                "s_margin_m": arrays[2][i],
                "d_margin_m": arrays[3][i],
                "predictor": predictor,
                "p_aggressive": p_aggressive[i],
                "quantile": quantile,
                "extra": {},
                "modes": None if m is None or m.ndim < 1 else m[i],
                "mode_probs": None if pr is None or pr.ndim < 1 else pr[i],
                "p_merge": None if pm is None or pm.ndim < 1 else pm[i],
            }
            if not checked:
                return cls(**values)  # type: ignore[arg-type]
            obj = cls.__new__(cls)
            for key, value in values.items():
                object.__setattr__(obj, key, value)
            return obj

        return [one(i, ok) for i in range(n)]

    @property
    def horizon_s(self) -> float:
        """Time from the first to the last predicted step [s] (0 for one step)."""
        return float(self.t_s[-1] - self.t_s[0]) if len(self.t_s) else 0.0

    def at(self, t_s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Linearly interpolated (s, d, v) at times ``t_s`` (held constant outside the grid)."""
        t = np.asarray(t_s, dtype=float)
        return (
            np.interp(t, self.t_s, self.s_m),
            np.interp(t, self.t_s, self.d_m),
            np.interp(t, self.t_s, self.v_mps),
        )


@runtime_checkable
class Predictor(Protocol):
    """History in, :class:`Prediction` out.

    Implementations: constant velocity, constant acceleration, the transformer, an LSTM
    encoder–decoder and the oracle. The simulator and the planner depend on this protocol only.
    """

    name: str
    """Short name used in reports (``"cv"``, ``"transformer"`` …)."""

    def predict(
        self,
        history: pd.DataFrame,
        horizon_s: float,
        *,
        dt_s: float = 0.1,
        p_aggressive: float | None = None,
    ) -> Prediction:
        """Forecast one vehicle.

        Parameters
        ----------
        history
            The vehicle's observed rows up to now, columns :data:`HISTORY_COLUMNS` at least,
            increasing ``t_s``; the last row is the current state.
        horizon_s
            How far ahead to predict [s].
        dt_s
            Output step [s]; the grid is ``t_last + dt_s, t_last + 2 dt_s, …, t_last + horizon_s``.
        p_aggressive
            The current style probability of the vehicle, for predictors that use it.
        """
        ...

"""Per-step uncertainty of a predictor: the error quantile by horizon and style, fitted on validation.

The planner tightens its headway constraint by ``Prediction.s_margin_m``; this table is where
that number comes from. For each style (``"normal"``, ``"aggressive"`` and ``"all"``) and each
horizon step it holds the ``quantile`` of the absolute longitudinal and lateral error of the
predictor on the **validation** vehicles (never the test vehicles). The tables are made
non-decreasing in the horizon (a running maximum), so a margin never shrinks further ahead
because of sampling noise.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from mpcmerge.exceptions import ConfigError, ModelFormatError

__all__ = ["STYLE_KEYS", "MarginTable"]

STYLE_KEYS: tuple[str, str, str] = ("all", "normal", "aggressive")
"""Keys of a margin table; ``normal`` and ``aggressive`` are style codes 0 and 1."""


def _quantile_by_step(err: np.ndarray, mask: np.ndarray, q: float) -> np.ndarray:
    """Column-wise ``q``-quantile of ``|err|`` over valid rows; NaN where a column has none."""
    a = np.where(mask, np.abs(err), np.nan)
    out = np.full(err.shape[1], np.nan)
    has = mask.any(axis=0)
    if has.any():
        out[has] = np.nanquantile(a[:, has], q, axis=0)
    return out


@dataclass(frozen=True)
class MarginTable:
    """Error quantiles by horizon and style."""

    horizon_s: np.ndarray
    """Horizon of each entry, shape ``(K,)`` [s], strictly increasing, > 0."""
    s_m: Mapping[str, np.ndarray]
    """Style key -> longitudinal quantile ``(K,)`` [m]."""
    d_m: Mapping[str, np.ndarray]
    """Style key -> lateral quantile ``(K,)`` [m]."""
    quantile: float
    """The quantile (e.g. 0.95)."""

    @classmethod
    def fit(
        cls,
        err_s: np.ndarray,
        err_d: np.ndarray,
        mask: np.ndarray,
        style: np.ndarray,
        horizon_s: np.ndarray,
        *,
        quantile: float = 0.95,
    ) -> MarginTable:
        """Fit from validation errors.

        Parameters
        ----------
        err_s, err_d
            Prediction minus truth, shape ``(N, K)`` [m].
        mask
            ``(N, K)`` bool: the truth exists.
        style
            ``(N,)`` style codes (0 normal, 1 aggressive, -1 unknown).
        horizon_s
            ``(K,)`` [s].
        quantile
            In (0, 1).

        Notes
        -----
        A style with no validation window at a step uses the ``"all"`` value; a step with no
        window at all repeats the previous step.
        """
        if not 0 < quantile < 1:
            raise ConfigError(f"margin quantile must be in (0, 1), got {quantile!r}")
        tables: dict[str, dict[str, np.ndarray]] = {"s": {}, "d": {}}
        for axis, err in (("s", err_s), ("d", err_d)):
            base = _quantile_by_step(err, mask, quantile)
            base = _fill_forward(base)
            tables[axis]["all"] = np.maximum.accumulate(base)
            for code, key in ((0, "normal"), (1, "aggressive")):
                rows = style == code
                q = _quantile_by_step(err[rows], mask[rows], quantile) if rows.any() else base.copy()
                q = np.where(np.isnan(q), base, q)
                tables[axis][key] = np.maximum.accumulate(q)
        return cls(np.asarray(horizon_s, dtype=float), tables["s"], tables["d"], float(quantile))

    @property
    def max_horizon_s(self) -> float:
        """The longest horizon the table covers [s]."""
        return float(self.horizon_s[-1])

    def margins(self, tau_s: np.ndarray, p_aggressive: float | None) -> tuple[np.ndarray, np.ndarray]:
        """``(s_margin, d_margin)`` at horizons ``tau_s`` [s] for a style probability.

        Linear in the horizon between entries (0 at horizon 0); ``p_aggressive`` mixes the style
        tables linearly, ``None`` uses ``"all"``.

        Raises
        ------
        ConfigError
            If a horizon exceeds the table's :attr:`max_horizon_s`.
        """
        tau = np.asarray(tau_s, dtype=float)
        if tau.size and float(tau.max()) > self.max_horizon_s + 1e-6:
            raise ConfigError(
                f"margins were fitted up to a horizon of {self.max_horizon_s} s, asked for "
                f"{float(tau.max())} s; ask for a shorter horizon or retrain with a longer horizon_s"
            )
        grid = np.r_[0.0, self.horizon_s]
        out = []
        for table in (self.s_m, self.d_m):
            if p_aggressive is None:
                vals = table["all"]
            else:
                vals = p_aggressive * table["aggressive"] + (1 - p_aggressive) * table["normal"]
            out.append(np.interp(tau, grid, np.r_[0.0, vals]))
        return out[0], out[1]

    def margins_batch(
        self, tau_s: np.ndarray, p_aggressive: list[float | None]
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`margins` of several vehicles on one grid, shapes ``(N, len(tau_s))`` each.

        The style tables are interpolated once and mixed per vehicle (``None``: ``"all"``).
        """
        tau = np.asarray(tau_s, dtype=float)
        if tau.size and float(tau.max()) > self.max_horizon_s + 1e-6:
            self.margins(tau, None)  # the error message
        grid = np.r_[0.0, self.horizon_s]
        out = []
        for table in (self.s_m, self.d_m):
            on = {k: np.interp(tau, grid, np.r_[0.0, table[k]]) for k in STYLE_KEYS}
            rows = [
                on["all"] if p is None else p * on["aggressive"] + (1 - p) * on["normal"]
                for p in p_aggressive
            ]
            out.append(np.array(rows).reshape(len(p_aggressive), len(tau)))
        return out[0], out[1]

    def to_dict(self) -> dict[str, object]:
        """JSON- and ``torch.load(weights_only=True)``-safe form."""
        return {
            "horizon_s": self.horizon_s.tolist(),
            "s_m": {k: v.tolist() for k, v in self.s_m.items()},
            "d_m": {k: v.tolist() for k, v in self.d_m.items()},
            "quantile": self.quantile,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, object]) -> MarginTable:
        """Inverse of :meth:`to_dict`.

        Raises
        ------
        ModelFormatError
            If a key is missing or the shapes disagree.
        """
        raw: Any = d
        try:
            h = np.asarray(raw["horizon_s"], dtype=float)
            s = {k: np.asarray(raw["s_m"][k], dtype=float) for k in STYLE_KEYS}
            dd = {k: np.asarray(raw["d_m"][k], dtype=float) for k in STYLE_KEYS}
            q = float(raw["quantile"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFormatError(f"margin table is incomplete or malformed ({exc!r})") from exc
        if h.ndim != 1 or any(v.shape != h.shape for v in (*s.values(), *dd.values())):
            raise ModelFormatError("margin table arrays have inconsistent shapes")
        return cls(h, s, dd, q)


def _fill_forward(x: np.ndarray) -> np.ndarray:
    out = x.copy()
    for k in range(len(out)):
        if np.isnan(out[k]):
            out[k] = out[k - 1] if k > 0 else 0.0
    return out

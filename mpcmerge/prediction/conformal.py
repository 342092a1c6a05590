"""Calibration on held-out vehicles: split-conformal margins and the calibrated merge probability.

**Conformal margins** (split conformal prediction; Lindemann et al., "Safe planning in dynamic
environments using conformal prediction", 2023). The calibration vehicles are disjoint from the
training and test vehicles (``mpcmerge predict train`` calibrates on its validation and
calibration vehicles, 15 % of the vehicles; the validation ones also chose the epoch and the
input window). At each horizon step ``k`` and for each style (Mondrian
conformal: ``normal``, ``aggressive``; ``all`` pools them), the nonconformity score of a window
is the position error of the mean forecast in a box,

    r = max(|e_s| / σ_s(k), |e_d| / σ_d(k)),

with scales ``σ`` the median absolute errors on the training windows (so one score covers both
axes; the scales only shape the box, the quantile sets its size). With ``n`` calibration
scores the quantile is the ``⌈(n + 1)(1 − α)⌉``-th smallest; the margins are ``q·σ_s(k)``
and ``q·σ_d(k)``: the true position lies in the box ``ŝ ± s_margin, d̂ ± d_margin`` with
probability at least ``1 − α`` for a new window exchangeable with the calibration ones.
Windows of one vehicle are correlated, so the guarantee is over vehicles drawn like the
calibration vehicles; the test coverage is reported.

**Merge probability.** The network's probability that the vehicle has entered the target lane by
``τ`` is recalibrated per ``τ`` by isotonic regression (``sklearn.isotonic.IsotonicRegression``)
on the calibration windows whose vehicle had not yet entered the lane at the anchor; the map is
stored as its breakpoints and applied by linear interpolation.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from mpcmerge.exceptions import ConfigError, ModelFormatError
from mpcmerge.prediction.margins import STYLE_KEYS, MarginTable, _fill_forward, _quantile_by_step

__all__ = ["ConformalMargins", "MergeCalibration", "box_scale", "merge_labels"]


def box_scale(err: np.ndarray, mask: np.ndarray, floor: float = 0.05) -> np.ndarray:
    """Per-step median absolute error over valid rows, ``(K,)`` (at least ``floor``; forward-filled)."""
    return np.maximum(_fill_forward(_quantile_by_step(err, mask, 0.5)), floor)


def _conformal_quantile(scores: np.ndarray, alpha: float) -> float:
    n = len(scores)
    if n == 0:
        return float("nan")
    rank = int(np.ceil((n + 1) * (1 - alpha)))
    if rank > n:
        return float(np.max(scores))  # too few scores for this level: the largest (documented)
    return float(np.sort(scores)[rank - 1])


@dataclass(frozen=True)
class ConformalMargins:
    """Conformal box margins by quantile level, style and horizon step."""

    horizon_s: np.ndarray
    """``(K,)`` horizons [s]."""
    scale_s: np.ndarray
    """``(K,)`` σ_s [m] (validation)."""
    scale_d: np.ndarray
    """``(K,)`` σ_d [m] (validation)."""
    q: Mapping[str, Mapping[str, np.ndarray]]
    """``level -> style key -> (K,)`` score quantiles (level as a string, e.g. ``"0.95"``)."""
    n_calibration: Mapping[str, int]
    """Calibration windows per style key."""

    @classmethod
    def fit(
        cls,
        err_s: np.ndarray,
        err_d: np.ndarray,
        mask: np.ndarray,
        style: np.ndarray,
        horizon_s: np.ndarray,
        scale_s: np.ndarray,
        scale_d: np.ndarray,
        levels: Sequence[float] = (0.9, 0.95),
    ) -> ConformalMargins:
        """Fit on calibration errors ``(N, K)`` (prediction − truth) with validation scales ``(K,)``."""
        if any(not 0 < lv < 1 for lv in levels):
            raise ConfigError(f"conformal levels must be in (0, 1), got {list(levels)}")
        r = np.maximum(np.abs(err_s) / scale_s, np.abs(err_d) / scale_d)
        groups = {"all": np.ones(len(style), bool), "normal": style == 0, "aggressive": style == 1}
        q: dict[str, dict[str, np.ndarray]] = {}
        for lv in levels:
            key = f"{float(lv):g}"
            q[key] = {}
            for name, rows in groups.items():
                vals = np.array(
                    [_conformal_quantile(r[rows & mask[:, k], k], 1 - lv) for k in range(r.shape[1])]
                )
                if name != "all":
                    vals = np.where(np.isnan(vals), q[key]["all"], vals)
                else:
                    vals = np.where(np.isnan(vals), 0.0, vals)
                    for k in range(1, len(vals)):  # a step without calibration windows: the previous
                        if not mask[:, k].any():
                            vals[k] = vals[k - 1]
                q[key][name] = vals
        counts = {name: int(rows.sum()) for name, rows in groups.items()}
        return cls(
            np.asarray(horizon_s, float), np.asarray(scale_s, float), np.asarray(scale_d, float), q, counts
        )

    @property
    def levels(self) -> list[float]:
        """The fitted levels."""
        return sorted(float(k) for k in self.q)

    def table(self, level: float) -> MarginTable:
        """The :class:`~mpcmerge.prediction.margins.MarginTable` at ``level`` (the planner's margins)."""
        key = f"{float(level):g}"
        if key not in self.q:
            raise ConfigError(f"no conformal quantile at level {level}; fitted: {self.levels}")
        qs = self.q[key]
        return MarginTable(
            self.horizon_s,
            {k: qs[k] * self.scale_s for k in STYLE_KEYS},
            {k: qs[k] * self.scale_d for k in STYLE_KEYS},
            float(level),
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON- and ``weights_only``-safe form."""
        return {
            "horizon_s": self.horizon_s.tolist(),
            "scale_s": self.scale_s.tolist(),
            "scale_d": self.scale_d.tolist(),
            "q": {lv: {k: v.tolist() for k, v in by.items()} for lv, by in self.q.items()},
            "n_calibration": dict(self.n_calibration),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ConformalMargins:
        """Inverse of :meth:`to_dict`.

        Raises
        ------
        ModelFormatError
            If a key is missing or the shapes disagree.
        """
        try:
            h = np.asarray(d["horizon_s"], float)
            out = cls(
                h,
                np.asarray(d["scale_s"], float),
                np.asarray(d["scale_d"], float),
                {lv: {k: np.asarray(by[k], float) for k in STYLE_KEYS} for lv, by in d["q"].items()},
                {k: int(v) for k, v in d["n_calibration"].items()},
            )
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ModelFormatError(f"conformal margins are incomplete or malformed ({exc!r})") from exc
        arrays = [out.scale_s, out.scale_d, *(v for by in out.q.values() for v in by.values())]
        if any(a.shape != h.shape for a in arrays):
            raise ModelFormatError("conformal margin arrays have inconsistent shapes")
        return out


def merge_labels(
    target_d: np.ndarray, mask: np.ndarray, right_d_m: float, tau_index: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Whether the centre has entered the lane ``d >= right_d_m`` by each merge-grid step.

    Parameters
    ----------
    target_d
        ``(N, H)`` future lateral offsets.
    mask
        ``(N, H)`` valid steps.
    right_d_m
        The merge boundary.
    tau_index
        ``(J,)`` step indices of the merge grid.

    Returns
    -------
    tuple
        ``(labels, known)``, both ``(N, J)``: a label is known where the track exists at that
        step or the vehicle had already entered.
    """
    entered = np.logical_or.accumulate((target_d >= right_d_m) & mask, axis=1)
    labels = entered[:, tau_index]
    known = mask[:, tau_index] | labels
    return labels.astype(float), known


@dataclass(frozen=True)
class MergeCalibration:
    """Isotonic maps from the network's merge probability to a calibrated one, per grid time."""

    tau_s: np.ndarray
    """``(J,)`` grid times [s]."""
    x: list[np.ndarray]
    """Per time, the increasing breakpoints of raw probability."""
    y: list[np.ndarray]
    """Per time, the calibrated probability at the breakpoints (non-decreasing)."""

    @classmethod
    def fit(
        cls, tau_s: np.ndarray, raw: np.ndarray, labels: np.ndarray, known: np.ndarray
    ) -> MergeCalibration:
        """Fit on calibration windows: raw probabilities, labels and known masks, each ``(N, J)``."""
        from sklearn.isotonic import IsotonicRegression

        xs, ys = [], []
        for j in range(len(tau_s)):
            rows = known[:, j]
            if rows.sum() < 2 or len(np.unique(labels[rows, j])) < 2:
                xs.append(np.array([0.0, 1.0]))
                ys.append(
                    np.array([0.0, 1.0]) if rows.sum() < 2 else np.full(2, float(labels[rows, j].mean()))
                )
                continue
            iso = IsotonicRegression(y_min=0.0, y_max=1.0, out_of_bounds="clip").fit(
                raw[rows, j], labels[rows, j]
            )
            xs.append(np.asarray(iso.X_thresholds_, float))
            ys.append(np.asarray(iso.y_thresholds_, float))
        return cls(np.asarray(tau_s, float), xs, ys)

    def apply(self, raw: np.ndarray) -> np.ndarray:
        """Calibrated probabilities of raw ones ``(N, J)``, made non-decreasing in ``τ``."""
        out = np.empty_like(raw, dtype=float)
        for j in range(raw.shape[1]):
            out[:, j] = np.interp(raw[:, j], self.x[j], self.y[j])
        return np.maximum.accumulate(np.clip(out, 0.0, 1.0), axis=1)

    def to_dict(self) -> dict[str, Any]:
        """JSON- and ``weights_only``-safe form."""
        return {
            "tau_s": self.tau_s.tolist(),
            "x": [a.tolist() for a in self.x],
            "y": [a.tolist() for a in self.y],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> MergeCalibration:
        """Inverse of :meth:`to_dict`."""
        try:
            tau = np.asarray(d["tau_s"], float)
            xs = [np.asarray(a, float) for a in d["x"]]
            ys = [np.asarray(a, float) for a in d["y"]]
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFormatError(f"merge calibration is incomplete or malformed ({exc!r})") from exc
        if (
            len(xs) != len(tau)
            or len(ys) != len(tau)
            or any(a.shape != b.shape for a, b in zip(xs, ys, strict=True))
        ):
            raise ModelFormatError("merge calibration arrays have inconsistent shapes")
        return cls(tau, xs, ys)

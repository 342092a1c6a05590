"""Error metrics of trajectory predictions: metres by horizon, bootstrap CIs over vehicles, Table 2.

All functions take the per-window errors of one predictor, ``err = prediction - truth`` of shape
``(N, K, 4)`` (channels ``s, d, vs, v``; step ``k`` at horizon ``(k + 1)·step_s``), the validity
mask ``(N, K)`` (the track still exists) and the vehicle of each window.

Definitions, at a horizon ``h`` (step ``k``), over the windows whose truth reaches ``h``:

* ``rmse_lon_m = sqrt(mean e_s²)``, ``rmse_lat_m = sqrt(mean e_d²)``, ``rmse_m = sqrt(mean(e_s² +
  e_d²))`` (position RMSE, the combined number), ``speed_rmse_mps = sqrt(mean e_vs²)``;
* ``ade_m``: the mean over windows of the mean Euclidean position error over steps ``0 … k``;
  ``fde_m``: the mean Euclidean error at step ``k``;
* 95 % CIs: percentile bootstrap over **vehicles** (windows of one vehicle are resampled
  together, as they are strongly correlated); the same resamples are used for every predictor, so
  paired ratios have CIs too.

The paper's normalised MSE (eq. 23, Table 2), as we interpret it: each of the four features
``(x, y, v_x, v)`` of a window is min–max normalised with the minimum and maximum of that
vehicle's event series (35 s before A to 5 s after B); the squared normalised error is averaged
over the four features and the predicted steps of a vehicle's windows, then over vehicles (eq.
23's ``1/N`` over the N vehicles tested).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "DEFAULT_HORIZONS_S",
    "REPORT_ORDER",
    "Bootstrap",
    "first_crossing_s",
    "hkey",
    "horizon_metrics",
    "normalised_mse",
    "normalised_mse_by_step",
    "ratio_ci",
]

DEFAULT_HORIZONS_S: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 5.0, 8.0, 10.0, 15.0, 20.0, 25.0, 30.0)
"""Horizons reported [s] (those beyond a predictor's horizon or the data are left out)."""

REPORT_ORDER = (
    "transformer",
    "transformer_direct",
    "transformer_rollout",
    "transformer_per_style",
    "transformer_p_unknown",
    "lstm",
    "cv",
    "cv_hold_d",
    "ca",
    "no_motion",
    "oracle",
)
"""The order in which reports list the predictors (others follow, sorted)."""

_CI = (2.5, 97.5)


@dataclass(frozen=True)
class Bootstrap:
    """Resamples of vehicles: ``weights[b, v]`` counts vehicle ``vehicles[v]`` in resample ``b``."""

    vehicles: np.ndarray
    """``(V,)`` sorted vehicle ids."""
    weights: np.ndarray
    """``(B, V)`` multiplicities (each row sums to ``V``)."""

    @classmethod
    def draw(cls, vehicles: np.ndarray, n_boot: int, rng: np.random.Generator) -> Bootstrap:
        """``n_boot`` resamples with replacement of the unique ``vehicles``."""
        v = np.unique(vehicles)
        idx = rng.integers(0, len(v), size=(n_boot, len(v)))
        w = np.zeros((n_boot, len(v)))
        np.add.at(w, (np.repeat(np.arange(n_boot), len(v)), idx.ravel()), 1.0)
        return cls(v, w)

    def per_vehicle(self, vehicle_id: np.ndarray, values: np.ndarray) -> np.ndarray:
        """Sum ``values`` ``(N, …)`` per vehicle -> ``(V, …)`` (other vehicles are dropped)."""
        pos = np.searchsorted(self.vehicles, vehicle_id)
        pos = np.clip(pos, 0, len(self.vehicles) - 1)
        keep = self.vehicles[pos] == vehicle_id
        out = np.zeros((len(self.vehicles), *values.shape[1:]))
        np.add.at(out, pos[keep], values[keep])
        return out


def _ratio_stats(
    num_v: np.ndarray, den_v: np.ndarray, boot: Bootstrap, *, sqrt: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Point value and ``(2, K)`` CI of ``sum num / sum den`` (sqrt'ed) from per-vehicle sums ``(V, K)``."""
    with np.errstate(invalid="ignore", divide="ignore"):
        point = num_v.sum(axis=0) / den_v.sum(axis=0)
        boots = (boot.weights @ num_v) / (boot.weights @ den_v)  # (B, K)
    if sqrt:
        point, boots = np.sqrt(point), np.sqrt(boots)
    ci = np.full((2, len(point)), np.nan)
    for j in range(len(point)):
        col = boots[:, j]
        if np.isfinite(col).any():
            ci[:, j] = np.nanpercentile(col, _CI)
    return point, ci


def hkey(h: float) -> str:
    """Key of a horizon or window in the metrics: ``"1.0"``, ``"1.67"``, ``"30.0"``."""
    return str(float(round(h, 4)))


def _r(x: float) -> float | None:
    return None if not np.isfinite(x) else round(float(x), 4)


def horizon_metrics(
    err: np.ndarray,
    mask: np.ndarray,
    vehicle_id: np.ndarray,
    *,
    step_s: float,
    horizons_s: Sequence[float],
    boot: Bootstrap,
) -> dict[str, Any]:
    """Metres-by-horizon metrics with bootstrap CIs (see the module docstring).

    Parameters
    ----------
    err
        ``(N, K, 4)`` prediction minus truth.
    mask
        ``(N, K)`` bool.
    vehicle_id
        ``(N,)``.
    step_s
        Step of the errors [s].
    horizons_s
        Horizons to report; those beyond ``K·step_s`` are skipped.
    boot
        Vehicle resamples (their vehicles define the population).

    Returns
    -------
    dict
        ``{"horizons_s": [...], "rmse_m": {"1.0": x, ...}, "ci95_m": {"1.0": [lo, hi]}, "rmse_lon_m",
        "rmse_lat_m", "speed_rmse_mps", "ade_m", "fde_m"`` (each with a ``…_ci95`` twin)``,
        "n_windows", "n_vehicles"}``; values rounded to 4 digits.
    """
    k_max = mask.shape[1]
    hs = [float(h) for h in horizons_s if 0 < round(h / step_s) <= k_max]
    ks = np.array([round(h / step_s) - 1 for h in hs], dtype=int)
    m = mask[:, ks].astype(float)  # (N, Kh)
    e = err[:, ks, :]  # (N, Kh, 4)
    pos_err = np.sqrt(err[..., 0] ** 2 + err[..., 1] ** 2)  # (N, K)
    cum = np.cumsum(np.where(mask, pos_err, 0.0), axis=1) / np.arange(1, k_max + 1)  # mean error up to k
    per = {
        "rmse_m": (e[..., 0] ** 2 + e[..., 1] ** 2, True),
        "rmse_lon_m": (e[..., 0] ** 2, True),
        "rmse_lat_m": (e[..., 1] ** 2, True),
        "speed_rmse_mps": (e[..., 2] ** 2, True),
        "ade_m": (cum[:, ks], False),
        "fde_m": (pos_err[:, ks], False),
    }
    den_v = boot.per_vehicle(vehicle_id, m)
    out: dict[str, Any] = {"horizons_s": hs}
    for name, (vals, sq) in per.items():
        num_v = boot.per_vehicle(vehicle_id, np.where(m > 0, vals, 0.0))
        point, ci = _ratio_stats(num_v, den_v, boot, sqrt=sq)
        key_ci = "ci95_m" if name == "rmse_m" else f"{name}_ci95"
        out[name] = {hkey(h): _r(point[j]) for j, h in enumerate(hs)}
        out[key_ci] = {hkey(h): [_r(ci[0, j]), _r(ci[1, j])] for j, h in enumerate(hs)}
    out["n_windows"] = {hkey(h): int(m[:, j].sum()) for j, h in enumerate(hs)}
    out["n_vehicles"] = {hkey(h): int((den_v[:, j] > 0).sum()) for j, h in enumerate(hs)}
    return out


def ratio_ci(
    err_a: np.ndarray,
    err_b: np.ndarray,
    mask: np.ndarray,
    vehicle_id: np.ndarray,
    *,
    step_s: float,
    horizon_s: float,
    boot: Bootstrap,
) -> dict[str, Any]:
    """Paired ratio ``rmse_a / rmse_b`` of position RMSE at one horizon, with its bootstrap CI."""
    k = round(horizon_s / step_s) - 1
    m = mask[:, k].astype(float)
    den_v = boot.per_vehicle(vehicle_id, m[:, None])
    vals = []
    for err in (err_a, err_b):
        se = np.where(m > 0, err[:, k, 0] ** 2 + err[:, k, 1] ** 2, 0.0)[:, None]
        vals.append(boot.per_vehicle(vehicle_id, se))
    with np.errstate(invalid="ignore", divide="ignore"):
        point = np.sqrt(vals[0].sum() / den_v.sum()) / np.sqrt(vals[1].sum() / den_v.sum())
        ba = np.sqrt((boot.weights @ vals[0]) / (boot.weights @ den_v))[:, 0]
        bb = np.sqrt((boot.weights @ vals[1]) / (boot.weights @ den_v))[:, 0]
        ratios = ba / bb
    if not np.isfinite(ratios).any():
        return {"ratio": _r(point), "ci95": [None, None]}
    if not np.isfinite(ratios).any():
        return {"ratio": _r(point), "ci95": [None, None]}
    lo, hi = np.nanpercentile(ratios, _CI)
    return {"ratio": _r(point), "ci95": [_r(lo), _r(hi)]}


def _normalised_sq(err: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    span = np.maximum(hi - lo, 1e-3)  # (N, 4)
    return (err / span[:, None, :]) ** 2  # (N, K, 4)


def normalised_mse(
    err: np.ndarray,
    mask: np.ndarray,
    vehicle_id: np.ndarray,
    event_min: np.ndarray,
    event_max: np.ndarray,
    *,
    steps: slice | np.ndarray | None = None,
) -> float:
    """The paper's normalised MSE over the given steps (all by default).

    The mean over vehicles of the per-vehicle mean squared min–max-normalised error over windows,
    steps and the 4 features.
    """
    sq = _normalised_sq(err, event_min, event_max)  # (N, K, 4)
    m = mask.astype(float)
    if steps is not None:
        sq, m = sq[:, steps], m[:, steps]
    per_window_sum = (sq.mean(axis=-1) * m).sum(axis=1)  # (N,)
    per_window_n = m.sum(axis=1)
    vs = np.unique(vehicle_id)
    vals = []
    for v in vs:
        rows = vehicle_id == v
        n = per_window_n[rows].sum()
        if n > 0:
            vals.append(per_window_sum[rows].sum() / n)
    return float(np.mean(vals)) if vals else float("nan")


def normalised_mse_by_step(
    err: np.ndarray, mask: np.ndarray, vehicle_id: np.ndarray, event_min: np.ndarray, event_max: np.ndarray
) -> np.ndarray:
    """The paper's normalised MSE at each step separately, shape ``(K,)`` (mean over vehicles)."""
    sq = _normalised_sq(err, event_min, event_max).mean(axis=-1)  # (N, K)
    m = mask.astype(float)
    vs, inv = np.unique(vehicle_id, return_inverse=True)
    num = np.zeros((len(vs), sq.shape[1]))
    den = np.zeros_like(num)
    np.add.at(num, inv, sq * m)
    np.add.at(den, inv, m)
    with np.errstate(invalid="ignore", divide="ignore"):
        per_v = num / den
    per_v = np.where(den > 0, per_v, 0.0)
    n_v = (den > 0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return per_v.sum(axis=0) / n_v  # NaN where no vehicle has that step


def first_crossing_s(values: np.ndarray, threshold: float, step_s: float) -> Mapping[str, float | bool]:
    """The longest horizon up to which ``values`` (by step) stay below ``threshold``.

    Returns
    -------
    dict
        ``{"horizon_s": h, "censored": c}``: ``h`` is the horizon of the last step before the
        first step at or above the threshold (0 if the first step already is); ``censored`` is
        true when no step reaches it (``h`` is then the last step's horizon: a lower bound).
    """
    above = np.flatnonzero(~(values < threshold))
    if len(above) == 0:
        return {"horizon_s": round(len(values) * step_s, 4), "censored": True}
    return {"horizon_s": round(int(above[0]) * step_s, 4), "censored": False}

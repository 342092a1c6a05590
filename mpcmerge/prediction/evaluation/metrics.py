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

Probabilistic metrics (:func:`mode_scores`, :func:`box_coverage`, :func:`brier_by_tau`), at a
horizon ``h`` (step ``k``) over the windows whose truth reaches ``h`` (plain means over windows;
a single-trajectory predictor is the case ``K = 1`` with probability 1):

* ``min_fde_m``: the mean over windows of ``min_j ||x̂_j(k) - x(k)||`` over the ``K`` modes (position
  ``(s, d)``); ``min_ade_m``: the mean of ``min_j`` of mode ``j``'s mean position error over steps
  ``0 … k`` (each minimum taken on its own); ``miss_rate_2m``: the share of windows whose best
  mode at ``h`` is more than 2 m from the truth (``min_fde > 2 m``);
* ``rmse_top_mode_m``: the position RMSE of the most likely mode (largest probability);
* ``nll``: the mean negative log-likelihood [nats] of the true position ``(s, d)`` under the
  Gaussian mixture ``sum_j pi_j N(s; ŝ_j, σ_s²) N(d; d̂_j, σ_d²)`` with the mode probabilities
  ``pi_j`` and per-step standard deviations ``σ_s(k), σ_d(k)`` (the multimodal model's
  ``mode_sigma``: its winning mode's RMS error on validation; a single-trajectory predictor's:
  its margin at quantile ``q`` over ``z = Φ⁻¹((1 + q) / 2)``, 1.96 at ``q = 0.95``, of its
  ``"all"`` margin table); σ is floored at :data:`SIGMA_FLOOR_M`;
* ``coverage``: the share of windows whose true position lies in the margin box around the mean,
  ``|e_s| <= s_margin(k)`` and ``|e_d| <= d_margin(k)``, with the table of the window's
  ground-truth style (``"all"`` where it is unknown);
* ``brier_merge``: at a time ``τ`` of the merge grid, ``mean (p̂(τ) - y(τ))²`` over the windows
  whose vehicle is not in the target lane at the anchor and whose label (has the centre entered
  the lane by ``τ``) is known; the climatology's Brier is that of the constant forecast
  ``p̂ = base rate`` (the test windows' share of ``y = 1``), ``b (1 - b)``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from statistics import NormalDist
from typing import Any

import numpy as np

__all__ = [
    "DEFAULT_HORIZONS_S",
    "MISS_THRESHOLD_M",
    "REPORT_ORDER",
    "SIGMA_FLOOR_M",
    "Bootstrap",
    "HorizonScores",
    "box_coverage",
    "brier_by_tau",
    "first_crossing_s",
    "hkey",
    "horizon_metrics",
    "margin_sigma",
    "mean_ratio_ci",
    "mode_scores",
    "normalised_mse",
    "normalised_mse_by_step",
    "ratio_ci",
    "summarise_scores",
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

MISS_THRESHOLD_M = 2.0
"""A window is a miss at a horizon when its best mode is farther than this from the truth [m]."""

SIGMA_FLOOR_M = 0.05
"""Smallest standard deviation of the likelihoods [m] (as the multimodal model's ``mode_sigma``)."""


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


@dataclass(frozen=True)
class HorizonScores:
    """Per-window scores at the reported horizons of one predictor."""

    horizons_s: list[float]
    """The horizons ``(J,)`` [s] within the predictor's (and the data's) horizon."""
    valid: np.ndarray
    """``(N, J)`` bool: the truth reaches the horizon."""
    values: dict[str, np.ndarray]
    """Score name -> ``(N, J)`` per-window values (meaningful where ``valid``)."""
    n_modes: int = 1
    """``K``."""


def _steps(horizons_s: Sequence[float], step_s: float, n_steps: int) -> tuple[list[float], np.ndarray]:
    hs = [float(h) for h in horizons_s if 0 < round(h / step_s) <= n_steps]
    return hs, np.array([round(h / step_s) - 1 for h in hs], dtype=int)


def _logsumexp(x: np.ndarray, axis: int) -> np.ndarray:
    mx = np.max(x, axis=axis, keepdims=True)
    mx = np.where(np.isfinite(mx), mx, 0.0)
    return np.squeeze(mx, axis=axis) + np.log(np.sum(np.exp(x - mx), axis=axis))


def mode_scores(
    modes: np.ndarray,
    probs: np.ndarray,
    targets: np.ndarray,
    mask: np.ndarray,
    *,
    step_s: float,
    horizons_s: Sequence[float],
    sigma: np.ndarray | None = None,
    threshold_m: float = MISS_THRESHOLD_M,
) -> HorizonScores:
    """minADE, minFDE, misses, top-mode squared error and NLL per window (module docstring).

    Parameters
    ----------
    modes
        ``(N, K, H, C)`` forecasts (channels ``s, d, …``); a single trajectory is ``K = 1``.
    probs
        ``(N, K)`` mode probabilities.
    targets, mask
        ``(N, H', 4)`` truth and ``(N, H')`` validity, ``H' >= H``.
    step_s
        Step of the forecasts [s].
    horizons_s
        Horizons to score; those beyond ``H`` steps are skipped.
    sigma
        ``(2, H'')`` standard deviations ``σ_s, σ_d`` of the mixture's components by step [m] (no
        ``nll`` without; NaN at steps beyond ``H''``).
    threshold_m
        Miss distance [m].

    Returns
    -------
    HorizonScores
        Values ``min_fde``, ``min_ade``, ``miss``, ``top_se`` and (with ``sigma``) ``nll``.
    """
    n, k, h = modes.shape[:3]
    hs, ks = _steps(horizons_s, step_s, h)
    t, m = targets[:, :h], mask[:, :h]
    es = modes[..., 0] - t[:, None, :, 0]  # (N, K, H)
    ed = modes[..., 1] - t[:, None, :, 1]
    disp = np.hypot(es, ed)
    count = np.maximum(np.cumsum(m, axis=1), 1)[:, None, :]
    ade = np.cumsum(np.where(m[:, None, :], disp, 0.0), axis=2) / count
    min_fde = disp[:, :, ks].min(axis=1)
    values = {
        "min_fde": min_fde,
        "min_ade": ade[:, :, ks].min(axis=1),
        "miss": (min_fde > threshold_m).astype(float),
    }
    top = np.argmax(probs, axis=1)
    values["top_se"] = (es[np.arange(n), top] ** 2 + ed[np.arange(n), top] ** 2)[:, ks]
    if sigma is not None:
        sigma = np.asarray(sigma, dtype=float)
        ok = ks < sigma.shape[1]  # steps the σ cover (NaN beyond)
        sig = np.maximum(sigma[:, ks[ok]], SIGMA_FLOOR_M)  # (2, J')
        zs, zd = es[:, :, ks[ok]] / sig[0], ed[:, :, ks[ok]] / sig[1]  # (N, K, J')
        ll = -0.5 * (zs**2 + zd**2) - np.log(sig[0] * sig[1]) - np.log(2 * np.pi)
        with np.errstate(divide="ignore"):
            log_w = np.log(np.asarray(probs, dtype=float))[:, :, None]
        nll = np.full((n, len(ks)), np.nan)
        nll[:, ok] = -_logsumexp(log_w + ll, axis=1)
        values["nll"] = nll
    return HorizonScores(hs, m[:, ks], values, n_modes=k)


def margin_sigma(table: Any, n_steps: int, step_s: float) -> np.ndarray:
    """``(2, n')`` σ_s, σ_d of a margin table's ``"all"`` margins at quantile ``q``: margin / z.

    ``z = Φ⁻¹((1 + q) / 2)`` (1.96 at ``q = 0.95``), floored at :data:`SIGMA_FLOOR_M`.

    ``n' = min(n_steps, steps the table covers)``; ``table`` is a
    :class:`~mpcmerge.prediction.margins.MarginTable`.
    """
    n = min(n_steps, int(np.floor(table.max_horizon_s / step_s + 1e-6)))
    z = NormalDist().inv_cdf((1 + float(table.quantile)) / 2)
    s_m, d_m = table.margins(step_s * np.arange(1, n + 1), None)
    return np.maximum(np.stack([s_m, d_m]) / z, SIGMA_FLOOR_M)


def box_coverage(
    err: np.ndarray,
    mask: np.ndarray,
    style: np.ndarray,
    table: Any,
    *,
    step_s: float,
    horizons_s: Sequence[float],
) -> HorizonScores:
    """Whether the truth lies in the margin box of each window's style (module docstring).

    Parameters
    ----------
    err
        ``(N, H, 4)`` prediction minus truth of the mean.
    mask
        ``(N, H')`` validity, ``H' >= H``.
    style
        ``(N,)`` style codes (0, 1; others use ``"all"``).
    table
        A :class:`~mpcmerge.prediction.margins.MarginTable`.
    step_s, horizons_s
        As :func:`mode_scores`; horizons beyond the table are skipped.

    Returns
    -------
    HorizonScores
        Value ``covered`` (0/1).
    """
    n_steps = min(err.shape[1], int(np.floor(table.max_horizon_s / step_s + 1e-6)))
    hs, ks = _steps(horizons_s, step_s, n_steps)
    tau = step_s * (ks + 1)
    grid = np.r_[0.0, table.horizon_s]
    keys = np.where(style == 0, "normal", np.where(style == 1, "aggressive", "all"))
    s_mar = np.empty((len(style), len(ks)))
    d_mar = np.empty_like(s_mar)
    for key in ("all", "normal", "aggressive"):
        rows = keys == key
        s_mar[rows] = np.interp(tau, grid, np.r_[0.0, table.s_m[key]])
        d_mar[rows] = np.interp(tau, grid, np.r_[0.0, table.d_m[key]])
    e = err[:, ks]
    covered = (np.abs(e[..., 0]) <= s_mar) & (np.abs(e[..., 1]) <= d_mar)
    return HorizonScores(hs, mask[:, ks], {"covered": covered.astype(float)})


def _mean_by_col(vals: np.ndarray, valid: np.ndarray) -> np.ndarray:
    n = valid.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.where(valid, vals, 0.0).sum(axis=0) / np.maximum(n, 1), np.nan)


def summarise_scores(scores: HorizonScores, rows: np.ndarray | None = None) -> dict[str, Any]:
    """Means over the (valid) windows ``rows`` of :func:`mode_scores` or :func:`box_coverage` values.

    Returns
    -------
    dict
        Per score, ``{"<horizon s>": mean}`` (rounded to 4 digits; ``None`` without windows):
        ``min_fde_m`` and ``min_ade_m`` (with ``"K"``), ``miss_rate_2m``, ``rmse_top_mode_m``
        (the square root of the mean ``top_se``), ``nll``, ``coverage``; and ``n_windows``.
    """
    sel = slice(None) if rows is None else rows
    valid = scores.valid[sel]
    names = {
        "min_fde": "min_fde_m",
        "min_ade": "min_ade_m",
        "miss": "miss_rate_2m",
        "top_se": "rmse_top_mode_m",
        "nll": "nll",
        "covered": "coverage",
    }
    out: dict[str, Any] = {}
    for key, vals in scores.values.items():
        mean = _mean_by_col(vals[sel], valid)
        if key == "top_se":
            mean = np.sqrt(mean)
        block: dict[str, Any] = {"K": scores.n_modes} if key in ("min_fde", "min_ade") else {}
        block.update({hkey(h): _r(mean[j]) for j, h in enumerate(scores.horizons_s)})
        out[names[key]] = block
    out["n_windows"] = {hkey(h): int(valid[:, j].sum()) for j, h in enumerate(scores.horizons_s)}
    return out


def mean_ratio_ci(
    a: np.ndarray, b: np.ndarray, valid: np.ndarray, vehicle_id: np.ndarray, boot: Bootstrap
) -> dict[str, Any]:
    """Paired ratio of the means of per-window values ``a``, ``b`` ``(N,)`` over ``valid`` windows, and CI."""
    w = valid.astype(float)
    num = boot.per_vehicle(vehicle_id, np.where(valid, a, 0.0)[:, None])
    den = boot.per_vehicle(vehicle_id, np.where(valid, b, 0.0)[:, None])
    if w.sum() == 0:
        return {"ratio": None, "ci95": [None, None]}
    with np.errstate(invalid="ignore", divide="ignore"):
        point = num.sum() / den.sum()
        ratios = ((boot.weights @ num) / (boot.weights @ den))[:, 0]
    if not np.isfinite(ratios).any():
        return {"ratio": _r(point), "ci95": [None, None]}
    lo, hi = np.nanpercentile(ratios, _CI)
    return {"ratio": _r(point), "ci95": [_r(lo), _r(hi)]}


def brier_by_tau(
    p: np.ndarray, labels: np.ndarray, known: np.ndarray, tau_s: Sequence[float]
) -> dict[str, dict[str, Any]]:
    """Brier scores of merge probabilities ``(N, J)`` against 0/1 ``labels`` where ``known``.

    Returns
    -------
    dict
        ``{"brier", "base_rate", "brier_climatology", "n_windows"}``, each ``{"<τ s>": value}``
        (``None`` without windows).
    """
    out: dict[str, dict[str, Any]] = {"brier": {}, "base_rate": {}, "brier_climatology": {}, "n_windows": {}}
    for j, tau in enumerate(tau_s):
        rows = known[:, j]
        key = hkey(tau)
        out["n_windows"][key] = int(rows.sum())
        if not rows.any():
            for name in ("brier", "base_rate", "brier_climatology"):
                out[name][key] = None
            continue
        y = labels[rows, j]
        base = float(np.mean(y))
        out["brier"][key] = _r(float(np.mean((p[rows, j] - y) ** 2)))
        out["base_rate"][key] = _r(base)
        out["brier_climatology"][key] = _r(base * (1 - base))
    return out

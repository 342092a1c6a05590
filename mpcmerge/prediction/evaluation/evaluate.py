"""``mpcmerge predict evaluate``: every predictor on the held-out test vehicles, in metres.

What is measured (``metrics.json``; definitions in :mod:`mpcmerge.prediction.evaluation.metrics`):

* position RMSE (combined, longitudinal, lateral), ADE, FDE and speed RMSE at 1, 2, 3, 4, 5, 8,
  10 s and on to 30 s where the tracks reach (with the number of windows and vehicles at each
  horizon), overall and per style, with 95 % bootstrap CIs over vehicles;
* the targets: transformer RMSE at 5 s against the better constant-velocity variant and the LSTM,
  as paired ratios with CIs, and whether the CIs of the RMSEs overlap;
* the decoding modes (direct vs rollout) and the per-style models vs the conditioned model;
* the paper's Table 2: normalised MSE by input window and style, in the paper's protocol
  (one step ahead, 0.1 s here, from the true history) and over the whole horizon (honest), beside
  the paper's numbers;
* the "3.5 times longer horizon at MSE < 0.05" claim, as the ratio of the horizons at which the
  transformer's and the LSTM's normalised MSE first reach 0.05 (and the same with position RMSE
  thresholds in metres);
* the probabilistic forecast (the multimodal default; single-trajectory predictors as ``K = 1``):
  coverage of the margin boxes (the default's split-conformal levels), minADE / minFDE over the
  ``K`` modes, the 2 m miss rate, the NLL of the truth under the mode mixture, the RMSE of the
  most likely mode, and the Brier score of the merge probability with its base rate and
  climatology; overall and per style; plus the 5 s target ``minFDE(transformer) / FDE(cv)``.

Style probabilities given to the models on test: the ground-truth population (0 or 1), and for the
``transformer_p_unknown`` row none (the training share). Every window's input is the recorded
history only; predictors that read the scene (``uses_context``) get the recorded vehicles around
the predicted one at the anchor (:func:`~mpcmerge.prediction.context.window_contexts`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import numpy as np

from mpcmerge import __version__
from mpcmerge.data.io import atomic_open, write_json
from mpcmerge.exceptions import ConfigError
from mpcmerge.prediction.conformal import merge_labels
from mpcmerge.prediction.context import window_contexts
from mpcmerge.prediction.evaluation.metrics import (
    DEFAULT_HORIZONS_S,
    MISS_THRESHOLD_M,
    REPORT_ORDER,
    SIGMA_FLOOR_M,
    Bootstrap,
    HorizonScores,
    box_coverage,
    brier_by_tau,
    first_crossing_s,
    hkey,
    horizon_metrics,
    margin_sigma,
    mean_ratio_ci,
    mode_scores,
    normalised_mse,
    normalised_mse_by_step,
    ratio_ci,
    summarise_scores,
)
from mpcmerge.prediction.models.core import WindowPredictor
from mpcmerge.prediction.training.pipeline import ModelBundle, load_models
from mpcmerge.prediction.windows import WindowSet, build_windows

__all__ = ["PAPER_TABLE2", "evaluate_models"]

logger = logging.getLogger(__name__)

PAPER_TABLE2: dict[str, dict[str, float]] = {
    "normal": {
        "1.67": 0.0534,
        "3.33": 0.0641,
        "5.0": 0.0418,
        "6.67": 0.0314,
        "8.33": 0.039,
        "10.0": 0.0315,
        "11.67": 0.0343,
    },
    "aggressive": {
        "1.67": 0.047,
        "3.33": 0.049,
        "5.0": 0.031,
        "6.67": 0.029,
        "8.33": 0.0288,
        "10.0": 0.0303,
        "11.67": 0.028,
    },
}
"""The paper's Table 2 (normalised MSE of the transformer by input window [s] and style)."""

_STYLES = {"normal": 0, "aggressive": 1}

CONTEXT_KEY = "context"
"""Key of the scene context in :attr:`WindowSet.extra` (``multimodal.CONTEXT_KEY``; torch-free here)."""

MERGE_TAU_S: tuple[float, ...] = (1.0, 2.0, 3.0, 5.0, 8.0, 10.0)
"""Times of the merge-probability Brier scores [s] (those on the model's merge grid)."""

RELIABILITY_TAU_S: tuple[float, ...] = (1.0, 3.0, 5.0, 10.0)
"""Times drawn in the reliability figure [s] (those scored)."""

MIN_FDE_LIMIT = 0.5
"""Target of ``minFDE(transformer) / FDE(cv)`` at 5 s."""

_CHUNK = 1024


def _uses_context(pred: WindowPredictor) -> bool:
    return bool(getattr(pred, "uses_context", False))


def _forecast(
    pred: WindowPredictor,
    windows: WindowSet,
    p: np.ndarray | None,
    *,
    n_steps: int | None = None,
    calibrated: bool = True,
) -> dict[str, np.ndarray]:
    """The forecast of every window: ``mean`` ``(N, H, 4)`` (and a multimodal predictor's more).

    A predictor that reads the scene gives :meth:`forecast_windows`' ``mean``, ``modes``,
    ``probs`` and ``p_merge`` with the windows' context. ``H`` is the windows' horizon (or
    ``n_steps``) cut at the predictor's; ``p`` is the style probability given to a predictor that
    uses it.
    """
    n = windows.targets.shape[1] if n_steps is None else n_steps
    if pred.max_horizon_s is not None:
        n = min(n, round(pred.max_horizon_s / windows.config.step_s))
    p_used = p if pred.uses_style else None
    if not _uses_context(pred):
        return {"mean": pred.predict_states(windows.inputs, p_used, n)}
    if CONTEXT_KEY not in windows.extra:
        raise ConfigError(f"predict evaluate: {pred.name} reads the scene; the windows carry no context")
    model = cast(Any, pred)
    parts: list[dict[str, np.ndarray]] = []
    for lo in range(0, len(windows), _CHUNK):
        rows = slice(lo, lo + _CHUNK)
        parts.append(
            model.forecast_windows(
                windows.inputs[rows],
                None if p_used is None else p_used[rows],
                windows.extra[CONTEXT_KEY][rows],
                n,
                calibrated=calibrated,
            )
        )
    return {k: np.concatenate([part[k] for part in parts]) for k in parts[0]}


def _oracle_errors(tracks: Any, windows: WindowSet, n_steps: int) -> np.ndarray:
    """Errors of :class:`OraclePredictor` through its public ``predict`` on history slices."""
    from mpcmerge.prediction.models.kinematic import OraclePredictor

    sub = tracks[tracks["vehicle_id"].isin(np.unique(windows.vehicle_id))]
    oracle = OraclePredictor(sub)
    groups = {int(v): g for v, g in sub.groupby("vehicle_id", sort=True)}
    step = windows.config.step_s
    err = np.zeros((len(windows), n_steps, 4))
    for i in range(len(windows)):
        g = groups[int(windows.vehicle_id[i])]
        hist = g[g["t_s"].to_numpy() <= windows.t_anchor_s[i] + 1e-9]
        pred = oracle.predict(hist, n_steps * step, dt_s=step)
        t0 = float(hist["t_s"].iloc[-1])
        # the oracle predicts from the last recorded sample; compare on its own grid
        from mpcmerge.prediction.windows import STATE_COLUMNS, resample_states

        truth = resample_states(
            g["t_s"].to_numpy(dtype=float),
            g[list(STATE_COLUMNS)].to_numpy(dtype=float),
            t0 + step * np.arange(1, n_steps + 1),
        )
        err[i, :, 0] = pred.s_m - truth[:, 0]
        err[i, :, 1] = pred.d_m - truth[:, 1]
        err[i, :, 2] = pred.v_mps - truth[:, 2]
    return err


def _row_block(
    errs: dict[str, np.ndarray],
    windows: WindowSet,
    horizons: tuple[float, ...],
    boot: Bootstrap,
    rows: np.ndarray,
) -> dict[str, dict[str, Any]]:
    out = {}
    for name, err in errs.items():
        k = err.shape[1]
        out[name] = horizon_metrics(
            err[rows],
            windows.mask[rows, :k],
            windows.vehicle_id[rows],
            step_s=windows.config.step_s,
            horizons_s=horizons,
            boot=boot,
        )
    return out


def _overlap(a: list[float | None], b: list[float | None]) -> bool | None:
    if None in a or None in b:
        return None
    return not (a[1] < b[0] or b[1] < a[0])  # type: ignore[operator]


def _split_text(split: tuple[float, ...], seed: int) -> str:
    """The protocol's split sentence from the index's configuration."""
    shares = "/".join(f"{round(100 * x, 2):g}" for x in split)
    if len(split) == 4:
        return (
            f"vehicles {shares} train/val/cal/test, stratified by style, seed {seed}; calibration "
            "vehicles fit only the default transformer's conformal margins and merge calibration; "
            "test vehicles used only here"
        )
    return (
        f"vehicles {shares} train/val/test, stratified by style, seed {seed} (no calibration share: a "
        "conformal calibration reuses the validation vehicles); test vehicles used only here"
    )


PROBABILISTIC_DEFINITIONS: dict[str, str] = {
    "coverage": "share of test windows whose true position lies in the margin box around the mean "
    "forecast, |e_s| <= s_margin and |e_d| <= d_margin, with the margin table of the window's "
    "ground-truth style ('all' where unknown; transformer_p_unknown: 'all'); the default's levels are "
    "its split-conformal levels, the other predictors' their validation-quantile margins",
    "min_fde_m": "mean over windows of the smallest position error at the horizon among the K modes "
    "(K = 1: FDE)",
    "min_ade_m": "mean over windows of the smallest, among the K modes, mean position error over the steps "
    "up to the horizon (K = 1: ADE)",
    "miss_rate_2m": f"share of windows whose best mode at the horizon is more than {MISS_THRESHOLD_M:g} m "
    "from the truth",
    "nll": "mean negative log-likelihood [nats] of the true (s, d) under the Gaussian mixture "
    "sum_j p_j N(s; s_j, sigma_s^2) N(d; d_j, sigma_d^2): multimodal model: mode probabilities p_j, "
    "modes' means, per-step sigma = mode_sigma (winning mode's RMS error on validation); "
    "single-trajectory predictors: one component, sigma = margin / z((1 + q) / 2) of its 'all' margin "
    "table at quantile q (1.96 at q = 0.95); sigma floored at "
    f"{SIGMA_FLOOR_M:g} m",
    "rmse_top_mode_m": "position RMSE of the most likely mode (the mean's is rmse_m['transformer'])",
    "brier_merge": "mean (p - y)^2 of the calibrated probability p that the centre has entered the "
    "target lane (d >= boundary) by tau, on test windows not yet in the lane at the anchor with a "
    "known outcome y; base rate = mean y on those windows; climatology Brier = base (1 - base); "
    "brier_uncalibrated: the network's probability before the isotonic calibration",
}
"""What the probabilistic keys of ``metrics.json`` mean (written into it)."""


def _single_mode(fc: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    mean = fc["mean"]
    return mean[:, None], np.ones((len(mean), 1))


def _probabilistic(
    bundle: ModelBundle,
    windows: WindowSet,
    forecasts: dict[str, dict[str, np.ndarray]],
    errs: dict[str, np.ndarray],
    horizons_s: tuple[float, ...],
) -> dict[str, Any]:
    """Coverage, minADE/minFDE, miss rate, NLL, top-mode RMSE and the merge Brier scores.

    Returns
    -------
    dict
        ``metrics`` (top-level keys of ``metrics.json``), ``by_style`` (keys added to each
        style's block), ``scores`` (name -> :class:`HorizonScores` of :func:`mode_scores`) and
        ``merge`` (arrays of the reliability figure, or ``None``).
    """
    step = windows.config.step_s
    default = bundle.default
    scores: dict[str, HorizonScores] = {}
    cover: dict[str, dict[str, HorizonScores]] = {}
    seen: dict[int, str] = {}  # the "transformer" alias shares its default's forecast
    for name, fc in forecasts.items():
        if id(fc) in seen:
            scores[name], cover[name] = scores[seen[id(fc)]], cover[seen[id(fc)]]
            continue
        seen[id(fc)] = name
        pred = default if name in ("transformer", "transformer_p_unknown") else bundle.predictors[name]
        if "modes" in fc:
            modes, probs = fc["modes"], fc["probs"]
            sigma = getattr(pred, "mode_sigma", None)
        else:
            modes, probs = _single_mode(fc)
            table = getattr(pred, "margins", None)
            sigma = None if table is None else margin_sigma(table, modes.shape[2], step)
        scores[name] = mode_scores(
            modes, probs, windows.targets, windows.mask, step_s=step, horizons_s=horizons_s, sigma=sigma
        )
        conformal = getattr(pred, "conformal", None)
        if conformal is not None:
            tables = {f"{lv:g}": conformal.table(lv) for lv in conformal.levels}
        else:
            margins = getattr(pred, "margins", None)
            tables = {} if margins is None else {f"{float(margins.quantile):g}": margins}
        codes = windows.style if name != "transformer_p_unknown" else np.full(len(windows), -1)
        cover[name] = {
            lv: box_coverage(errs[name], windows.mask, codes, t, step_s=step, horizons_s=horizons_s)
            for lv, t in tables.items()
        }
    summary = {n: summarise_scores(sc) for n, sc in scores.items()}
    top = summary["transformer"]
    out: dict[str, Any] = {
        "coverage": {lv: summarise_scores(c)["coverage"] for lv, c in cover["transformer"].items()},
        "min_fde_m": top["min_fde_m"],
        "min_ade_m": top["min_ade_m"],
        "miss_rate_2m": top["miss_rate_2m"],
        "nll": top.get("nll", {}),
        "rmse_top_mode_m": top["rmse_top_mode_m"],
        "min_fde_by_predictor": {n: s["min_fde_m"] for n, s in summary.items()},
        "min_ade_by_predictor": {n: s["min_ade_m"] for n, s in summary.items()},
        "miss_rate_2m_by_predictor": {n: s["miss_rate_2m"] for n, s in summary.items()},
        "nll_by_predictor": {n: s["nll"] for n, s in summary.items() if "nll" in s},
        "coverage_by_predictor": {
            n: {lv: summarise_scores(c)["coverage"] for lv, c in by.items()} for n, by in cover.items() if by
        },
        "probabilistic_n_windows": top["n_windows"],
    }
    by_style: dict[str, dict[str, Any]] = {}
    for style, code in _STYLES.items():
        rows = np.flatnonzero(windows.style == code)
        if len(rows) == 0:
            continue
        st = summarise_scores(scores["transformer"], rows)
        by_style[style] = {
            "coverage": {lv: summarise_scores(c, rows)["coverage"] for lv, c in cover["transformer"].items()},
            "min_fde_m": st["min_fde_m"],
            "min_ade_m": st["min_ade_m"],
            "miss_rate_2m": st["miss_rate_2m"],
            "nll": st.get("nll", {}),
            "rmse_top_mode_m": st["rmse_top_mode_m"],
            "min_fde_by_predictor": {n: summarise_scores(sc, rows)["min_fde_m"] for n, sc in scores.items()},
        }
    merge: dict[str, Any] | None = None
    fc = forecasts["transformer"]
    grid = np.asarray(getattr(default, "merge_tau_s", []), dtype=float)
    if "p_merge" in fc and len(grid):
        taus = [
            t
            for t in MERGE_TAU_S
            if np.isclose(grid, t).any() and round(t / step) <= windows.targets.shape[1]
        ]
        cols = [int(np.argmin(np.abs(grid - t))) for t in taus]
        right = float(cast(Any, default).site.right_d_m)
        tau_index = np.array([round(t / step) - 1 for t in taus], dtype=int)
        labels, known = merge_labels(windows.targets[..., 1], windows.mask, right, tau_index)
        before = windows.inputs[:, -1, 1] < right
        known = known & before[:, None]
        p = fc["p_merge"][:, cols]
        brier = brier_by_tau(p, labels, known, taus)
        raw = _forecast(
            default,
            windows,
            np.where(windows.style < 0, 0.5, windows.style).astype(float),
            calibrated=False,
        )["p_merge"][:, cols]
        out["brier_merge"] = brier["brier"]
        out["merge_probability"] = {
            "tau_s": taus,
            "boundary_d_m": right,
            "base_rate": brier["base_rate"],
            "brier_climatology": brier["brier_climatology"],
            "brier_uncalibrated": brier_by_tau(raw, labels, known, taus)["brier"],
            "n_windows": brier["n_windows"],
            "n_vehicles": {
                hkey(t): len(np.unique(windows.vehicle_id[known[:, j]])) for j, t in enumerate(taus)
            },
        }
        for style, code in _STYLES.items():
            if style in by_style:
                rows_s = (windows.style == code)[:, None]
                sb = brier_by_tau(p, labels, known & rows_s, taus)
                by_style[style]["brier_merge"] = sb["brier"]
                by_style[style]["merge_base_rate"] = sb["base_rate"]
        merge = {"tau_s": taus, "p": p, "labels": labels, "known": known}
    out["probabilistic_definitions"] = PROBABILISTIC_DEFINITIONS
    return {"metrics": out, "by_style": by_style, "scores": scores, "merge": merge}


def _min_fde_target(
    scores: dict[str, HorizonScores], cv_name: str, windows: WindowSet, boot: Bootstrap
) -> dict[str, Any] | None:
    """``minFDE(transformer, K) / FDE(cv)`` at 5 s, paired over windows, with a CI over vehicles."""
    a, b = scores.get("transformer"), scores.get(cv_name)
    if a is None or b is None or 5.0 not in a.horizons_s or 5.0 not in b.horizons_s:
        return None
    ja, jb = a.horizons_s.index(5.0), b.horizons_s.index(5.0)
    valid = a.valid[:, ja] & b.valid[:, jb]
    fa, fb = a.values["min_fde"][:, ja], b.values["min_fde"][:, jb]
    r = mean_ratio_ci(fa, fb, valid, windows.vehicle_id, boot)
    return {
        "reference": cv_name,
        "metric": "minFDE over the K modes / FDE of the reference at 5 s (means over the same windows)",
        "K": a.n_modes,
        "min_fde_m": round(float(fa[valid].mean()), 4) if valid.any() else None,
        "reference_fde_m": round(float(fb[valid].mean()), 4) if valid.any() else None,
        "ratio": r["ratio"],
        "ratio_ci95": r["ci95"],
        "limit": MIN_FDE_LIMIT,
        "met": bool(r["ratio"] is not None and r["ratio"] <= MIN_FDE_LIMIT),
    }


def evaluate_models(
    data: str | Path,
    models: str | Path,
    out: str | Path,
    *,
    horizons_s: tuple[float, ...] = DEFAULT_HORIZONS_S,
    n_bootstrap: int = 1000,
    seed: int = 0,
    figures: bool = True,
    threads: int | None = 1,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """Evaluate a model folder on its test vehicles and write ``metrics.json``, ``metrics.md`` and figures.

    Parameters
    ----------
    data
        The data folder the models were trained on.
    models
        The model folder (:func:`mpcmerge.prediction.training.pipeline.train_models`).
    out
        Output folder.
    horizons_s
        Horizons to report [s].
    n_bootstrap
        Bootstrap resamples of the test vehicles.
    seed
        Seed of the resamples.
    figures
        Also draw the figures (matplotlib).
    threads
        torch CPU threads while predicting (``None``: leave torch's setting).
    progress
        ``progress(stage, done, total)`` per predictor.

    Returns
    -------
    dict
        The contents of ``metrics.json``.

    Raises
    ------
    ConfigError
        If the data folder does not hold the model folder's test vehicles.
    """
    from mpcmerge.prediction.models.fit import thread_limit

    with thread_limit(threads):
        return _evaluate(data, models, out, horizons_s, n_bootstrap, seed, figures, progress)


def _evaluate(
    data: str | Path,
    models: str | Path,
    out: str | Path,
    horizons_s: tuple[float, ...],
    n_bootstrap: int,
    seed: int,
    figures: bool,
    progress: Callable[[str, int, int], None] | None,
) -> dict[str, Any]:
    from mpcmerge.data.dataset import load_dataset

    t_start = time.perf_counter()
    bundle: ModelBundle = load_models(models)
    ds = load_dataset(data)
    cfg = bundle.config
    test_ids = bundle.split["test"]
    events = ds.events[ds.events["vehicle_id"].isin(test_ids)]
    if len(events) != len(test_ids):
        raise ConfigError(
            f"predict evaluate: the data folder {data} holds {len(events)} of the {len(test_ids)} "
            "test vehicles "
            f"of {models}; evaluate on the data the models were trained on ({bundle.index['data']['folder']})"
        )
    h_max = max(*horizons_s, cfg.windows.horizon_s)
    windows = build_windows(events, ds.tracks, cfg.windows, horizon_s=h_max)
    if len(windows) == 0:
        raise ConfigError(f"predict evaluate: the test vehicles of {models} give no windows")
    step = cfg.windows.step_s
    p_true = np.where(windows.style < 0, 0.5, windows.style).astype(float)
    default = bundle.default
    default_name = str(bundle.index["default"])
    names = list(bundle.predictors)
    scene_readers = [p for p in bundle.predictors.values() if _uses_context(p)]
    if scene_readers:
        site = cast(Any, default if _uses_context(default) else scene_readers[0]).site
        windows.extra[CONTEXT_KEY] = window_contexts(
            windows.vehicle_id, windows.t_anchor_s, windows.inputs[:, -1], ds.tracks, site
        )
    errs: dict[str, np.ndarray] = {}
    forecasts: dict[str, dict[str, np.ndarray]] = {}
    total = len(names) + 2
    for j, name in enumerate(names):
        forecasts[name] = _forecast(bundle.predictors[name], windows, p_true)
        fut = forecasts[name]["mean"]
        errs[name] = fut - windows.targets[:, : fut.shape[1]]
        if progress is not None:
            progress("predict", j + 1, total)
    prior = default.default_p_aggressive if default.default_p_aggressive is not None else 0.5
    forecasts["transformer_p_unknown"] = _forecast(default, windows, np.full(len(windows), prior))
    fut = forecasts["transformer_p_unknown"]["mean"]
    errs["transformer_p_unknown"] = fut - windows.targets[:, : fut.shape[1]]
    errs["transformer"] = errs[default_name]
    forecasts["transformer"] = forecasts[default_name]
    n_oracle = round(min(h_max, cfg.windows.horizon_s) / step)
    errs["oracle"] = _oracle_errors(ds.tracks, windows, n_oracle)
    if progress is not None:
        progress("predict", total, total)
    rng = np.random.default_rng(seed)
    boot = Bootstrap.draw(windows.vehicle_id, n_bootstrap, rng)
    all_rows = np.arange(len(windows))
    overall = _row_block(errs, windows, horizons_s, boot, all_rows)
    by_style: dict[str, Any] = {}
    style_boot: dict[str, Bootstrap] = {}
    for style, code in _STYLES.items():
        rows = np.flatnonzero(windows.style == code)
        if len(rows) == 0:
            continue
        style_boot[style] = Bootstrap.draw(windows.vehicle_id[rows], n_bootstrap, rng)
        block = _row_block(errs, windows, horizons_s, style_boot[style], rows)
        by_style[style] = {
            "n_vehicles": len(np.unique(windows.vehicle_id[rows])),
            "rmse_m": {n: b["rmse_m"] for n, b in block.items()},
            "ci95_m": {n: b["ci95_m"] for n, b in block.items()},
            "detail": block,
        }
    # phases: far from the merge vs around it
    phases = {
        "before_A_minus_5s": np.flatnonzero(windows.t_rel_a_s < -5.0),
        "A_minus_5s_to_B": np.flatnonzero(windows.t_rel_a_s >= -5.0),
    }
    key_names = [n for n in ("transformer", "lstm", "cv", "cv_hold_d", "ca") if n in errs]
    by_phase = {}
    for ph, rows in phases.items():
        if len(rows):
            pb = Bootstrap.draw(windows.vehicle_id[rows], n_bootstrap, rng)
            block = _row_block({n: errs[n] for n in key_names}, windows, horizons_s, pb, rows)
            by_phase[ph] = {
                "n_windows": len(rows),
                "rmse_m": {n: b["rmse_m"] for n, b in block.items()},
                "ci95_m": {n: b["ci95_m"] for n, b in block.items()},
            }
    # targets at 5 s
    prob = _probabilistic(bundle, windows, forecasts, errs, horizons_s)
    targets: dict[str, Any] = {}
    if round(5.0 / step) <= errs["transformer"].shape[1]:
        cv_best = min(("cv", "cv_hold_d"), key=lambda n: overall[n]["rmse_m"]["5.0"] or np.inf)
        targets["cv_variant"] = cv_best
        refs = [(cv_best, 0.7, "vs_cv"), ("lstm", 0.85, "vs_lstm")]
        if default_name != "transformer_direct":
            refs.append(("transformer_direct", 0.8, "vs_previous_transformer"))
        for ref, limit, key in refs:
            if ref not in errs:
                continue
            r = ratio_ci(
                errs["transformer"],
                errs[ref],
                windows.mask,
                windows.vehicle_id,
                step_s=step,
                horizon_s=5.0,
                boot=boot,
            )
            targets[key] = {
                "reference": ref,
                "ratio": r["ratio"],
                "ratio_ci95": r["ci95"],
                "limit": limit,
                "met": bool(r["ratio"] is not None and r["ratio"] <= limit),
                "ci_overlap": _overlap(
                    overall["transformer"]["ci95_m"]["5.0"], overall[ref]["ci95_m"]["5.0"]
                ),
            }
        fde_target = _min_fde_target(prob["scores"], cv_best, windows, boot)
        if fde_target is not None:
            targets["min_fde_vs_cv"] = fde_target
    # decoding modes and per-style vs conditioned at the reported horizons
    comparisons: dict[str, Any] = {}
    h_cmp = min(5.0, cfg.windows.horizon_s)
    comparisons["ratio_horizon_s"] = h_cmp
    modes = [n for n in ("transformer_direct", "transformer_rollout") if n in errs]
    if len(modes) == 2:
        comparisons["decoding"] = {
            n: {
                "rmse_m": overall[n]["rmse_m"],
                "ci95_m": overall[n]["ci95_m"],
                "val_score_m": bundle.index["models"][n]["val_score_m"],
            }
            for n in modes
        }
        comparisons["decoding"]["chosen_on_validation"] = bundle.index["selection"]["best_decoding"]
        comparisons["decoding"]["ratio_direct_over_rollout"] = ratio_ci(
            errs[modes[0]],
            errs[modes[1]],
            windows.mask,
            windows.vehicle_id,
            step_s=step,
            horizon_s=h_cmp,
            boot=boot,
        )
    if "transformer_per_style" in errs:
        cond = f"transformer_{bundle.index['selection']['best_decoding']}"
        comparisons["per_style_vs_conditioned"] = {
            "per_style": {
                "rmse_m": overall["transformer_per_style"]["rmse_m"],
                "ci95_m": overall["transformer_per_style"]["ci95_m"],
            },
            "conditioned": {
                "name": cond,
                "rmse_m": overall[cond]["rmse_m"],
                "ci95_m": overall[cond]["ci95_m"],
            },
            **(
                {"conditioned_p_unknown": {"rmse_m": overall["transformer_p_unknown"]["rmse_m"]}}
                if cond == default_name
                else {}
            ),
            "ratio_per_style_over_conditioned": ratio_ci(
                errs["transformer_per_style"],
                errs[cond],
                windows.mask,
                windows.vehicle_id,
                step_s=step,
                horizon_s=h_cmp,
                boot=boot,
            ),
            "validation": bundle.index["selection"].get("per_style_vs_conditioned"),
            "chosen_on_validation": bundle.index["selection"]["default"],
        }
    table2 = _table2(bundle, windows, p_true)
    claim = _horizon_claim(errs, windows, step)
    if progress is not None:
        progress("metrics", 1, 1)
    for style, extra in prob["by_style"].items():
        if style in by_style:
            by_style[style].update(extra)
    metrics: dict[str, Any] = {
        "mpcmerge_version": __version__,
        "data": str(data),
        "models": str(models),
        "horizons_s": overall["cv"]["horizons_s"],
        "n_test_vehicles": len(np.unique(windows.vehicle_id)),
        "n_test_windows": len(windows),
        "default_transformer": bundle.index["default"],
        "rmse_m": {n: b["rmse_m"] for n, b in overall.items()},
        "ci95_m": {n: b["ci95_m"] for n, b in overall.items()},
        "detail": overall,
        "by_style": by_style,
        "by_phase": by_phase,
        **prob["metrics"],
        "targets_5s": targets,
        "comparisons": comparisons,
        "table2_normalised_mse": table2,
        "horizon_claim": claim,
        "protocol": {
            "split": _split_text(cfg.split, cfg.seed),
            "anchors": f"every {cfg.windows.anchor_step_s} s from the first full "
            f"{cfg.windows.window_choices_s[-1]} s "
            "window of the event series to B",
            "inputs": f"{cfg.windows.input_step_s} s grid; outputs {step} s grid",
            "style_input": "ground-truth population (0/1); transformer_p_unknown: training share",
            "scene_context": "the recorded vehicles around the predicted one at each anchor "
            "(window_contexts), for the predictors that read the scene"
            if scene_readers
            else "none (no predictor reads the scene)",
            "bootstrap": f"{n_bootstrap} resamples of vehicles, percentile 95 % CI, seed {seed}",
        },
        "wall_s": round(time.perf_counter() - t_start, 2),
    }
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    if figures:
        from mpcmerge.prediction.evaluation.figures import plot_fig8, plot_rmse_by_horizon

        metrics["figures"] = [
            str(
                plot_fig8(
                    bundle,
                    ds,
                    windows,
                    overall,
                    folder / "prediction_fig8.png",
                    forecast=forecasts["transformer"]["mean"],
                )
            ),
            str(plot_rmse_by_horizon(metrics, folder / "prediction_rmse_horizon.png")),
        ]
        merge = prob["merge"]
        if merge is not None:
            from mpcmerge.prediction.evaluation.figures import plot_merge_reliability

            keep = [j for j, t in enumerate(merge["tau_s"]) if t in RELIABILITY_TAU_S] or list(
                range(len(merge["tau_s"]))
            )
            path = plot_merge_reliability(
                [merge["tau_s"][j] for j in keep],
                merge["p"][:, keep],
                merge["labels"][:, keep],
                merge["known"][:, keep],
                folder / "prediction_merge_reliability.png",
                brier=metrics["brier_merge"],
            )
            metrics["figures"].append(str(path))
    metrics["wall_s"] = round(time.perf_counter() - t_start, 2)
    write_json(_clean(metrics), folder / "metrics.json")
    with atomic_open(folder / "metrics.md", "w") as fh:
        fh.write(markdown_report(metrics))
    return metrics


def _clean(obj: Any) -> Any:
    """JSON-safe copy: NaN/inf -> None, numpy scalars -> Python."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def _table2(bundle: ModelBundle, windows: WindowSet, p_true: np.ndarray) -> dict[str, Any]:
    """Normalised MSE by input window and style, paper protocol and honest, beside the paper's."""
    out: dict[str, Any] = {
        "normalisation": "per vehicle and feature (x, y, v_x, v) min-max over its event series "
        "(35 s before A to 5 s after B); squared normalised error averaged over the 4 features and the "
        "windows' predicted steps per vehicle, then over vehicles (eq. 23)",
        "paper": PAPER_TABLE2,
        "protocols": {
            "one_step": "prediction 0.1 s ahead from the true history (the paper's protocol, at 10 Hz "
            "instead of 30 Hz)",
            "horizon": "mean over the whole predicted horizon from the true history only (rolled out / "
            "decoded; honest)",
        },
    }
    candidates = {"default": bundle.default}
    if "transformer_rollout" in bundle.predictors:
        candidates["rollout"] = bundle.predictors["transformer_rollout"]
    if "lstm" in bundle.predictors:
        candidates["lstm"] = bundle.predictors["lstm"]
    from mpcmerge.prediction.models.neural import position_rmse

    h = windows.targets.shape[1]
    step = windows.config.step_s
    results: dict[str, Any] = {}
    for label, pred in candidates.items():
        rows_by_w: dict[str, Any] = {}
        for w in bundle.config.windows.window_choices_s:
            pw = _with_window(pred, w)
            if pw is None:
                continue
            n = min(h, round(float(pw.max_horizon_s or h * windows.config.step_s) / windows.config.step_s))
            fut = _forecast(pw, windows, p_true, n_steps=n)["mean"]
            err = fut - windows.targets[:, :n]
            cell: dict[str, Any] = {}
            for style, code in _STYLES.items():
                rows = windows.style == code
                if not rows.any():
                    continue
                args = (
                    windows.mask[rows, :n],
                    windows.vehicle_id[rows],
                    windows.event_min[rows],
                    windows.event_max[rows],
                )
                cell[style] = {
                    "one_step": round(normalised_mse(err[rows], *args, steps=slice(0, 1)), 8),
                    "horizon": round(normalised_mse(err[rows], *args), 6),
                }
            rmse = position_rmse(fut, windows.targets[:, :n], windows.mask[:, :n])
            cell["position_rmse_m"] = {
                hkey(t): round(float(rmse[round(t / step) - 1]), 4)
                for t in (1.0, 3.0, 5.0, 10.0)
                if round(t / step) <= n
            }
            rows_by_w[hkey(w)] = cell
        results[label] = {"name": pred.name, "by_window": rows_by_w}
    # constant velocity in the paper's protocol, for scale
    cv = bundle.predictors["cv"]
    fut = cv.predict_states(windows.inputs, None, 1)
    err = fut - windows.targets[:, :1]
    results["cv"] = {
        "name": "cv",
        "one_step": {
            style: round(
                normalised_mse(
                    err[windows.style == code],
                    windows.mask[windows.style == code, :1],
                    windows.vehicle_id[windows.style == code],
                    windows.event_min[windows.style == code],
                    windows.event_max[windows.style == code],
                ),
                8,
            )
            for style, code in _STYLES.items()
            if (windows.style == code).any()
        },
    }
    out["ours"] = results
    return out


def _with_window(pred: WindowPredictor, window_s: float) -> WindowPredictor | None:
    from mpcmerge.prediction.models.core import StyleMixturePredictor
    from mpcmerge.prediction.models.neural import NeuralPredictor

    if isinstance(pred, NeuralPredictor):
        return pred.with_window(window_s)
    if _uses_context(pred) and hasattr(pred, "with_window"):
        return cast(WindowPredictor, cast(Any, pred).with_window(window_s))
    if isinstance(pred, StyleMixturePredictor):
        n, a = _with_window(pred.normal, window_s), _with_window(pred.aggressive, window_s)
        if n is None or a is None:
            return None
        return StyleMixturePredictor(
            n, a, prior_p_aggressive=pred.default_p_aggressive or 0.5, name=pred.name
        )
    return None


def _horizon_claim(errs: dict[str, np.ndarray], windows: WindowSet, step: float) -> dict[str, Any]:
    """The "3.5 x longer horizon at MSE < 0.05" claim, operationalised."""
    out: dict[str, Any] = {
        "definition": "h(X) = the longest horizon up to which predictor X's normalised MSE (Table 2's "
        "normalisation, per step, all test windows) stays below 0.05; claim ratio = h(transformer) / "
        "h(lstm). "
        "Censored (a lower bound) when the threshold is never reached within the predictor's horizon. "
        "The same with position RMSE thresholds of 1, 2 and 5 m.",
        "paper_ratio": 3.5,
    }
    from mpcmerge.prediction.models.neural import position_rmse

    for name in ("transformer", "lstm", "cv", "ca"):
        if name not in errs:
            continue
        err = errs[name]
        k = err.shape[1]
        nmse = normalised_mse_by_step(
            err, windows.mask[:, :k], windows.vehicle_id, windows.event_min, windows.event_max
        )
        rm = position_rmse(err + windows.targets[:, :k], windows.targets[:, :k], windows.mask[:, :k])
        out[name] = {
            "nmse_0.05": dict(first_crossing_s(nmse, 0.05, step)),
            "nmse_at_s": {
                hkey(h): round(float(nmse[round(h / step) - 1]), 6)
                for h in (1, 3, 5, 10, 20, 30)
                if round(h / step) <= k
            },
            **{f"rmse_{t:g}m": dict(first_crossing_s(rm, t, step)) for t in (1.0, 2.0, 5.0)},
        }
    if "transformer" in out and "lstm" in out:
        ratios = {}
        for key in ("nmse_0.05", "rmse_1m", "rmse_2m", "rmse_5m"):
            a, b = out["transformer"][key], out["lstm"][key]
            if b["horizon_s"] > 0:
                ratios[key] = {
                    "ratio": round(a["horizon_s"] / b["horizon_s"], 3),
                    "transformer_censored": a["censored"],
                    "lstm_censored": b["censored"],
                }
            else:
                ratios[key] = {
                    "ratio": None,
                    "transformer_censored": a["censored"],
                    "lstm_censored": b["censored"],
                }
        out["ratio_transformer_over_lstm"] = ratios
    return out


def _report_order(rows: dict[str, Any]) -> list[str]:
    return [n for n in REPORT_ORDER if n in rows] + sorted(n for n in rows if n not in REPORT_ORDER)


def _fmt(x: Any, digits: int = 2) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def _table(
    title: str, cols: list[str], unit: str, rows: list[tuple[str, dict[str, Any]]], digits: int
) -> list[str]:
    out = [title, "", f"| {unit} | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for label, row in rows:
        out.append(f"| {label} | " + " | ".join(_fmt(row.get(c), digits) for c in cols) + " |")
    return [*out, ""]


def _probabilistic_report(m: dict[str, Any]) -> list[str]:
    """The probabilistic section of ``metrics.md`` (coverage, minADE/minFDE, misses, NLL, Brier)."""
    if "min_fde_m" not in m:
        return []
    hs = [h for h in m["min_fde_m"] if h != "K"]
    heads = [f"{h} s" for h in hs]
    k = m["min_fde_m"]["K"]

    def cells(row: dict[str, Any]) -> dict[str, Any]:
        return {f"{h} s": row.get(h) for h in hs}

    lines = [
        f"## Probabilistic forecast of the default (`{m['default_transformer']}`, K = {k})",
        "",
        "Definitions: `probabilistic_definitions` in metrics.json.",
        "",
    ]
    cov_rows = [(f"all, level {lv}", cells(row)) for lv, row in m.get("coverage", {}).items()]
    for style, block in m["by_style"].items():
        cov_rows += [(f"{style}, level {lv}", cells(row)) for lv, row in block.get("coverage", {}).items()]
    if cov_rows:
        lines += _table("### Coverage of the conformal box", heads, "windows, level", cov_rows, 3)
    order = _report_order(m["min_fde_by_predictor"])
    for key, title, unit, digits in (
        ("min_ade_by_predictor", "### minADE over the modes (ADE for K = 1) [m]", "predictor (K)", 2),
        ("min_fde_by_predictor", "### minFDE over the modes (FDE for K = 1) [m]", "predictor (K)", 2),
    ):
        rows = [(f"{n} ({m[key][n].get('K', 1)})", cells(m[key][n])) for n in order if n in m[key]]
        lines += _table(title, heads, unit, rows, digits)
    style_rows = [
        (style, cells(block["min_fde_m"])) for style, block in m["by_style"].items() if "min_fde_m" in block
    ]
    if style_rows:
        lines += _table(f"### minFDE of the default by style (K = {k}) [m]", heads, "style", style_rows, 2)
    miss = m["miss_rate_2m_by_predictor"]
    lines += _table(
        f"### Miss rate (best mode > {MISS_THRESHOLD_M:g} m)",
        heads,
        "predictor",
        [(n, cells(miss[n])) for n in order if n in miss],
        3,
    )
    nll = m.get("nll_by_predictor", {})
    if nll:
        lines += _table(
            "### NLL of the true position [nats] (lower is better)",
            heads,
            "predictor",
            [(n, cells(nll[n])) for n in _report_order(nll)],
            2,
        )
    rm = m["rmse_m"].get("transformer", {})
    lines += _table(
        "### Position RMSE of the mean vs the most likely mode [m]",
        heads,
        "forecast",
        [("mean (rmse_m)", cells(rm)), ("most likely mode", cells(m["rmse_top_mode_m"]))],
        2,
    )
    if "brier_merge" in m:
        mp = m["merge_probability"]
        taus = list(m["brier_merge"])
        cols = [f"τ = {t} s" for t in taus]

        def tcells(row: dict[str, Any]) -> dict[str, Any]:
            return {f"τ = {t} s": row.get(t) for t in taus}

        lines += _table(
            "### Merge probability: Brier score (windows not yet in the lane at the anchor)",
            cols,
            "",
            [
                ("calibrated", tcells(m["brier_merge"])),
                ("uncalibrated", tcells(mp["brier_uncalibrated"])),
                ("climatology (base rate)", tcells(mp["brier_climatology"])),
                ("base rate", tcells(mp["base_rate"])),
            ],
            3,
        )
        lines += [
            "Windows: " + ", ".join(f"{t} s: {n}" for t, n in mp["n_windows"].items()),
            "",
        ]
    return lines


def markdown_report(m: dict[str, Any]) -> str:
    """A readable summary of ``metrics.json``."""
    hs = [hkey(h) for h in m["horizons_s"]]
    lines = [
        "# Trajectory prediction on held-out vehicles",
        "",
        f"{m['n_test_vehicles']} test vehicles, {m['n_test_windows']} windows; default transformer "
        f"`{m['default_transformer']}`. Position RMSE [m] (95 % bootstrap CI over vehicles).",
        "",
        "| predictor | " + " | ".join(f"{h} s" for h in hs) + " |",
        "|---|" + "---|" * len(hs),
    ]
    for name in _report_order(m["rmse_m"]):
        row, cis = m["rmse_m"][name], m["ci95_m"][name]
        cells = [f"{_fmt(row.get(h))} [{_fmt(cis[h][0])}, {_fmt(cis[h][1])}]" if h in row else "" for h in hs]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Vehicles with ground truth at each horizon: "
        + ", ".join(f"{h} s: {n}" for h, n in m["detail"]["cv"]["n_vehicles"].items())
        + "; windows: "
        + ", ".join(f"{h} s: {n}" for h, n in m["detail"]["cv"]["n_windows"].items()),
        "",
    ]
    for style, block in m["by_style"].items():
        lines += [
            f"## {style} ({block['n_vehicles']} vehicles)",
            "",
            "| predictor | " + " | ".join(f"{h} s" for h in hs) + " |",
            "|---|" + "---|" * len(hs),
        ]
        for name in _report_order(block["rmse_m"]):
            row, cis = block["rmse_m"][name], block["ci95_m"][name]
            cells = [
                f"{_fmt(row.get(h))} [{_fmt(cis[h][0])}, {_fmt(cis[h][1])}]" if h in row else "" for h in hs
            ]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    t = m.get("targets_5s", {})
    if t:
        lines += ["## Targets at 5 s", ""]
        for key in ("vs_cv", "vs_lstm", "vs_previous_transformer"):
            if key in t:
                r = t[key]
                lines.append(
                    f"- RMSE transformer / {r['reference']}: {_fmt(r['ratio'], 3)} "
                    f"[{_fmt(r['ratio_ci95'][0], 3)}, {_fmt(r['ratio_ci95'][1], 3)}] (target ≤ {r['limit']}; "
                    f"met: {r['met']}; RMSE CIs overlap: {r['ci_overlap']})"
                )
        if "min_fde_vs_cv" in t:
            r = t["min_fde_vs_cv"]
            lines.append(
                f"- minFDE transformer (K = {r['K']}) / FDE {r['reference']}: {_fmt(r['ratio'], 3)} "
                f"[{_fmt(r['ratio_ci95'][0], 3)}, {_fmt(r['ratio_ci95'][1], 3)}] "
                f"({_fmt(r['min_fde_m'])} m / {_fmt(r['reference_fde_m'])} m; target ≤ {r['limit']}; "
                f"met: {r['met']})"
            )
        lines.append("")
    lines += _probabilistic_report(m)
    t2 = m["table2_normalised_mse"]
    lines += ["## Table 2: normalised MSE by input window", "", t2["normalisation"], ""]
    windows = list(t2["paper"]["normal"])
    lines += ["| row | " + " | ".join(f"{w} s" for w in windows) + " |", "|---|" + "---|" * len(windows)]
    for style in ("normal", "aggressive"):
        lines.append(
            f"| paper {style} | " + " | ".join(f"{t2['paper'][style][w]:.4f}" for w in windows) + " |"
        )
        for res in t2["ours"].values():
            if "by_window" not in res:
                continue
            for proto in ("one_step", "horizon"):
                cells = []
                for w in windows:
                    v = res["by_window"].get(w, {}).get(style, {}).get(proto)
                    cells.append("–" if v is None else f"{v:.2e}" if proto == "one_step" else f"{v:.4f}")
                lines.append(f"| {res['name']} {style} {proto} | " + " | ".join(cells) + " |")
    lines.append("")
    claim = m["horizon_claim"].get("ratio_transformer_over_lstm", {})
    if claim:
        lines += [
            "## Horizon claim (paper: 3.5 × LSTM at MSE < 0.05)",
            "",
            m["horizon_claim"]["definition"],
            "",
        ]
        for key, r in claim.items():
            lines.append(
                f"- {key}: transformer {m['horizon_claim']['transformer'][key]['horizon_s']} s"
                f"{' (censored)' if r['transformer_censored'] else ''}, "
                f"LSTM {m['horizon_claim']['lstm'][key]['horizon_s']} s"
                f"{' (censored)' if r['lstm_censored'] else ''}, ratio {r['ratio']}"
            )
        lines.append("")
    return "\n".join(lines) + "\n"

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
  thresholds in metres).

Style probabilities given to the models on test: the ground-truth population (0 or 1), and for the
``transformer_p_unknown`` row none (the training share). Every window's input is the recorded
history only.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mpcmerge import __version__
from mpcmerge.data.io import atomic_open, write_json
from mpcmerge.exceptions import ConfigError
from mpcmerge.prediction.evaluation.metrics import (
    DEFAULT_HORIZONS_S,
    REPORT_ORDER,
    Bootstrap,
    first_crossing_s,
    hkey,
    horizon_metrics,
    normalised_mse,
    normalised_mse_by_step,
    ratio_ci,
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


def _predict(pred: WindowPredictor, windows: WindowSet, p: np.ndarray | None) -> np.ndarray:
    n_steps = windows.targets.shape[1]
    if pred.max_horizon_s is not None:
        n_steps = min(n_steps, round(pred.max_horizon_s / windows.config.step_s))
    return pred.predict_states(windows.inputs, p if pred.uses_style else None, n_steps)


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
    step = cfg.windows.step_s
    p_true = np.where(windows.style < 0, 0.5, windows.style).astype(float)
    default = bundle.default
    names = list(bundle.predictors)
    errs: dict[str, np.ndarray] = {}
    total = len(names) + 2
    for j, name in enumerate(names):
        pred = bundle.predictors[name]
        fut = _predict(pred, windows, p_true)
        errs[name] = fut - windows.targets[:, : fut.shape[1]]
        if progress is not None:
            progress("predict", j + 1, total)
    prior = default.default_p_aggressive if default.default_p_aggressive is not None else 0.5
    fut = _predict(default, windows, np.full(len(windows), prior))
    errs["transformer_p_unknown"] = fut - windows.targets[:, : fut.shape[1]]
    errs["transformer"] = errs[str(bundle.index["default"])]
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
    targets: dict[str, Any] = {}
    if round(5.0 / step) <= errs["transformer"].shape[1]:
        cv_best = min(("cv", "cv_hold_d"), key=lambda n: overall[n]["rmse_m"]["5.0"] or np.inf)
        targets["cv_variant"] = cv_best
        for ref, limit in ((cv_best, 0.7), ("lstm", 0.9)):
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
            key = "vs_cv" if ref == cv_best else "vs_lstm"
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
            "conditioned_p_unknown": {"rmse_m": overall["transformer_p_unknown"]["rmse_m"]},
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
        "targets_5s": targets,
        "comparisons": comparisons,
        "table2_normalised_mse": table2,
        "horizon_claim": claim,
        "protocol": {
            "split": "vehicles 70/15/15 train/val/test, stratified by style, seed "
            f"{cfg.seed}; test vehicles used only here",
            "anchors": f"every {cfg.windows.anchor_step_s} s from the first full "
            f"{cfg.windows.window_choices_s[-1]} s "
            "window of the event series to B",
            "inputs": f"{cfg.windows.input_step_s} s grid; outputs {step} s grid",
            "style_input": "ground-truth population (0/1); transformer_p_unknown: training share",
            "bootstrap": f"{n_bootstrap} resamples of vehicles, percentile 95 % CI, seed {seed}",
        },
        "wall_s": round(time.perf_counter() - t_start, 2),
    }
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    if figures:
        from mpcmerge.prediction.evaluation.figures import plot_fig8, plot_rmse_by_horizon

        metrics["figures"] = [
            str(plot_fig8(bundle, ds, windows, overall, folder / "prediction_fig8.png")),
            str(plot_rmse_by_horizon(metrics, folder / "prediction_rmse_horizon.png")),
        ]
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
            fut = pw.predict_states(windows.inputs, p_true if pw.uses_style else None, n)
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
        for key in ("vs_cv", "vs_lstm"):
            if key in t:
                r = t[key]
                lines.append(
                    f"- transformer / {r['reference']}: {_fmt(r['ratio'], 3)} "
                    f"[{_fmt(r['ratio_ci95'][0], 3)}, {_fmt(r['ratio_ci95'][1], 3)}] (target ≤ {r['limit']}; "
                    f"met: {r['met']}; RMSE CIs overlap: {r['ci_overlap']})"
                )
        lines.append("")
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

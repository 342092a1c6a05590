"""Figures of the prediction stage: Fig. 8 on held-out vehicles, RMSE by horizon, merge reliability."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mpcmerge.prediction.evaluation.metrics import REPORT_ORDER
from mpcmerge.prediction.training.pipeline import ModelBundle
from mpcmerge.prediction.windows import WindowSet

__all__ = ["pick_vehicle", "plot_fig8", "plot_merge_reliability", "plot_rmse_by_horizon"]

_STYLE_CODE = {"normal": 0, "aggressive": 1}


def pick_vehicle(windows: WindowSet, err: np.ndarray, style: str, horizon_step: int) -> int | None:
    """The test vehicle of ``style`` with the median position RMSE at ``horizon_step`` of its style.

    A typical vehicle, not the best one.
    """
    rows = windows.style == _STYLE_CODE[style]
    if not rows.any():
        return None
    k = min(horizon_step, err.shape[1] - 1)
    vids = np.unique(windows.vehicle_id[rows])
    scores = []
    for v in vids:
        r = rows & (windows.vehicle_id == v) & windows.mask[:, k]
        scores.append(np.sqrt(np.mean(err[r, k, 0] ** 2 + err[r, k, 1] ** 2)) if r.any() else np.inf)
    order = np.argsort(scores, kind="stable")
    finite = [i for i in order if np.isfinite(scores[i])]
    return int(vids[finite[len(finite) // 2]]) if finite else None


def plot_fig8(
    bundle: ModelBundle,
    ds: Any,
    windows: WindowSet,
    overall: dict[str, Any],
    path: str | Path,
    *,
    forecast: np.ndarray | None = None,
) -> Path:
    """Fig. 8 like the paper's: recorded vs predicted speed and trajectory of two test vehicles.

    Top: speed, bottom: trajectory, of a typical normal and a typical aggressive test vehicle;
    predictions of the default transformer every 2 s from the recorded history only (10 s each),
    CV for comparison.

    ``forecast`` is the default's mean forecast of every window ``(N, H, 4)`` (as evaluated, e.g.
    with the scene context of an interaction-aware model); without it the default predicts from
    the windows alone (``predict_states``).

    Returns
    -------
    pathlib.Path
        The PNG written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pred = bundle.default
    cv = bundle.predictors["cv"]
    step = windows.config.step_s
    h = round((pred.max_horizon_s or 10.0) / step)
    p_true = np.where(windows.style < 0, 0.5, windows.style).astype(float)
    if forecast is not None:
        h = min(h, forecast.shape[1])
        fut_all = forecast[:, :h]
    else:
        fut_all = pred.predict_states(windows.inputs, p_true if pred.uses_style else None, h)
    err = fut_all - windows.targets[:, :h]
    fig, axes = plt.subplots(2, 2, figsize=(12, 7.5), constrained_layout=True)
    ev = ds.events.set_index("vehicle_id")
    for col, style in enumerate(("normal", "aggressive")):
        vid = pick_vehicle(windows, err, style, round(5.0 / step) - 1)
        ax_v, ax_x = axes[0, col], axes[1, col]
        letter_v, letter_x = "ab"[col], "cd"[col]
        if vid is None:
            ax_v.set_title(f"({letter_v}) no {style} test vehicle")
            continue
        tr = ds.tracks[ds.tracks["vehicle_id"] == vid]
        e = ev.loc[vid]
        t0 = float(e["t_A_s"])
        keep = (tr["t_s"] >= e["t_series_start_s"] - 1e-9) & (tr["t_s"] <= e["t_B_s"] + 12.0)
        tt = tr.loc[keep, "t_s"].to_numpy() - t0
        ax_v.plot(tt, tr.loc[keep, "vs_mps"], color="k", lw=2, label="recorded")
        ax_x.plot(tr.loc[keep, "s_m"], tr.loc[keep, "d_m"], color="k", lw=2, label="recorded")
        rows = np.flatnonzero(windows.vehicle_id == vid)
        every = max(1, round(2.0 / windows.config.anchor_step_s))
        chosen = rows[::every]  # an anchor every 2 s
        tau = step * np.arange(1, h + 1)
        cv_fut = cv.predict_states(windows.inputs[chosen], None, h)
        for j, i in enumerate(chosen):
            ta = windows.t_anchor_s[i] - t0 + tau
            lab = f"{pred.name} (every 2 s, 10 s ahead)" if j == 0 else None
            ax_v.plot(ta, fut_all[i, :, 2], color="tab:red", lw=1, alpha=0.8, label=lab)
            ax_x.plot(fut_all[i, :, 0], fut_all[i, :, 1], color="tab:red", lw=1, alpha=0.8, label=lab)
            ax_v.plot(
                ta, cv_fut[j, :, 2], color="tab:blue", lw=0.6, alpha=0.5, label="cv" if j == 0 else None
            )
            ax_x.plot(
                cv_fut[j, :, 0],
                cv_fut[j, :, 1],
                color="tab:blue",
                lw=0.6,
                alpha=0.5,
                label="cv" if j == 0 else None,
            )
        for name, tm in (("A", e["t_A_s"]), ("LCP", e["t_LCP_s"]), ("B", e["t_B_s"])):
            ax_v.axvline(float(tm) - t0, color="0.5", ls="--", lw=0.8)
            ax_v.text(float(tm) - t0, ax_v.get_ylim()[1], name, ha="center", va="bottom", fontsize=8)
        ax_v.set_xlabel("time from A [s]")
        ax_v.set_ylabel("longitudinal speed [m/s]")
        ax_v.set_title(f"({letter_v}) {style}: vehicle {vid}, speed")
        ax_x.set_xlabel("station s [m]")
        ax_x.set_ylabel("lateral offset d [m]")
        ax_x.set_title(f"({letter_x}) {style}: vehicle {vid}, trajectory")
        ax_v.legend(fontsize=7, loc="lower left")
        ax_x.legend(fontsize=7, loc="upper left")
    fig.suptitle("Recorded vs predicted (held-out vehicles of median 5 s error)")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_rmse_by_horizon(metrics: dict[str, Any], path: str | Path) -> Path:
    """Position RMSE vs horizon for every predictor (all, normal, aggressive) with 95 % CI bands.

    Top row: linear scale up to the learned models' horizon; bottom row: log scale over every
    horizon with ground truth (the kinematic baselines reach 30 s).

    Returns
    -------
    pathlib.Path
        The PNG written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("all test vehicles", metrics["rmse_m"], metrics["ci95_m"])]
    for style in ("normal", "aggressive"):
        if style in metrics["by_style"]:
            block = metrics["by_style"][style]
            panels.append((f"{style} ({block['n_vehicles']} vehicles)", block["rmse_m"], block["ci95_m"]))
    default = str(metrics.get("default_transformer", ""))
    # "transformer" is the default under its own name or as an alias of another row
    skip = {"oracle", "transformer_p_unknown"} | ({default} if default != "transformer" else set())
    names = [n for n in REPORT_ORDER if n in metrics["rmse_m"] and n not in skip]
    colors = {n: f"C{i % 10}" for i, n in enumerate(names)}
    h_model = max(float(h) for h in metrics["rmse_m"]["transformer"])
    fig, axes = plt.subplots(
        2, len(panels), figsize=(5 * len(panels), 8), constrained_layout=True, squeeze=False
    )
    for col, (title, rmse, ci) in enumerate(panels):
        for row, (ax, log) in enumerate(((axes[0, col], False), (axes[1, col], True))):
            for name in names:
                hs = sorted(
                    (h for h in rmse[name] if rmse[name][h] is not None and (log or float(h) <= h_model)),
                    key=float,
                )
                if not hs or (not log and name == "no_motion"):
                    continue
                x = [float(h) for h in hs]
                y = [rmse[name][h] for h in hs]
                lo = [ci[name][h][0] for h in hs]
                hi = [ci[name][h][1] for h in hs]
                lw = 2.6 if name == "transformer" else 1.2
                label = f"transformer ({default})" if name == "transformer" != default else name
                ax.plot(
                    x,
                    y,
                    marker="o",
                    ms=3,
                    lw=lw,
                    color=colors[name],
                    label=label if row == 0 or name == "no_motion" else None,
                )
                if None not in lo and None not in hi:
                    ax.fill_between(x, lo, hi, color=colors[name], alpha=0.12)
            ax.set_xlabel("horizon [s]")
            ax.set_ylabel("position RMSE [m]")
            ax.set_title(title + (" (log scale)" if log else ""))
            if log:
                ax.set_yscale("log")
            ax.grid(alpha=0.3, which="both")
    axes[0, 0].legend(fontsize=7)
    axes[1, 0].legend(fontsize=7)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_merge_reliability(
    tau_s: list[float],
    p: np.ndarray,
    labels: np.ndarray,
    known: np.ndarray,
    path: str | Path,
    *,
    brier: dict[str, Any] | None = None,
    n_bins: int = 10,
) -> Path:
    """Reliability diagram of the merge probability: predicted vs observed frequency at a few ``τ``.

    Parameters
    ----------
    tau_s
        ``(J,)`` times [s] of the columns.
    p, labels, known
        ``(N, J)`` predicted probabilities, 0/1 outcomes and where the outcome counts (the
        windows scored by the Brier score).
    path
        PNG to write.
    brier
        ``{"<τ s>": score}`` for the legend.
    n_bins
        Equal-width probability bins (``sklearn.calibration.calibration_curve``).

    Returns
    -------
    pathlib.Path
        The PNG written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.calibration import calibration_curve

    from mpcmerge.prediction.evaluation.metrics import hkey

    fig, (ax, ax_h) = plt.subplots(
        2, 1, figsize=(6.5, 7.5), constrained_layout=True, gridspec_kw={"height_ratios": [3, 1]}, sharex=True
    )
    ax.plot([0, 1], [0, 1], color="0.5", ls="--", lw=1, label="perfectly calibrated")
    edges = np.linspace(0, 1, n_bins + 1)
    for j, tau in enumerate(tau_s):
        rows = known[:, j]
        if rows.sum() < 2:
            continue
        y, x = labels[rows, j], np.clip(p[rows, j], 0.0, 1.0)
        label = f"τ = {tau:g} s (n = {int(rows.sum())}"
        if brier is not None and brier.get(hkey(tau)) is not None:
            label += f", Brier {brier[hkey(tau)]:.3f}"
        label += ")"
        frac, mean_p = calibration_curve(y, x, n_bins=n_bins, strategy="uniform")
        ax.plot(mean_p, frac, marker="o", ms=4, color=f"C{j}", label=label)
        ax_h.hist(x, bins=edges, histtype="step", color=f"C{j}")
    ax.set_xlim(0, 1)
    ax.set_ylim(-0.02, 1.02)
    ax.set_ylabel("observed frequency of having entered the lane")
    ax.set_title("Merge probability, held-out vehicles\n(windows not yet in the target lane at the anchor)")
    ax.legend(fontsize=7, loc="upper left")
    ax.grid(alpha=0.3)
    ax_h.set_xlabel("predicted probability")
    ax_h.set_ylabel("windows")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out

"""Scenario figures of the planning stage (the paper's Figs 9–12): RTA without prediction vs AIA with it.

For each population, one HDV event is chosen by :func:`choose_scenario_event`; its episode with
the rule planner without prediction (RTA) is drawn beside its episode with the MPC and the oracle
at t_p = 10 s (AIA): (a) longitudinal positions, (b) gap with D_s / D_f / D_c of the ADS's speed,
(c) velocities, each with the ADS's driving state shaded.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from mpcmerge.data.io import atomic_open
from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.params import StrategyParams
from mpcmerge.sim.closed_loop import Episode

__all__ = ["STATE_COLOURS", "choose_scenario_event", "plot_scenario"]

STATE_COLOURS = {"cruise": "#ffffff", "follow": "#cfe8cf", "aia": "#cfdcf5", "rta": "#f5cfcf"}
"""Shading per driving state."""


def choose_scenario_event(rows: pd.DataFrame, population: str) -> int | None:
    """The event drawn for a population: typical of real-time avoidance without prediction.

    Among the population's rule-planner episodes without prediction that entered RTA and did not
    collide, the one whose maximum deceleration is the median (lower median; ties by event id);
    if there is none, the median over all the population's episodes. ``None`` if the population
    has no such episode.
    """
    g = rows[(rows["planner"] == "rule") & (rows["predictor"] == "none") & (rows["population"] == population)]
    if g.empty:
        return None
    if "time_rta_s" in g.columns:
        h = g[(g["time_rta_s"].fillna(0) > 0) & ~g["collision"].astype(bool)]
        if len(h):
            g = h
    g = g.sort_values(["max_decel_mps2", "event_id"], kind="stable")
    return int(g["event_id"].iloc[(len(g) - 1) // 2])


def _shade(ax: object, series: pd.DataFrame) -> None:
    t = series["t_s"].to_numpy()
    states = series["state"].to_numpy()
    dt = float(t[1] - t[0]) if len(t) > 1 else 0.1
    start = 0
    for i in range(1, len(t) + 1):
        if i == len(t) or states[i] != states[start]:
            colour = STATE_COLOURS.get(str(states[start]), "#eeeeee")
            if colour != "#ffffff":
                ax.axvspan(t[start], t[i - 1] + dt, color=colour, lw=0, zorder=0)  # type: ignore[attr-defined]
            start = i


def plot_scenario(
    rta: Episode,
    aia: Episode,
    out: str | Path,
    *,
    params: StrategyParams | None = None,
    title: str | None = None,
    labels: tuple[str, str] | None = None,
) -> Path:
    """Draw two episodes of one event side by side (columns) in three panels (rows); write a PNG.

    Parameters
    ----------
    rta, aia
        The episode without prediction and the one with it (same event).
    out
        PNG file (written atomically).
    params
        Strategy parameters for the D_s / D_f / D_c lines.
    title
        Figure title.
    labels
        The two columns' titles (default: the rule planner without prediction, RTA, and the
        planner with its predictor, AIA). Steps a contingency MPC planned with branches
        (``branches > 1`` in the series) are ticked under the gap panel.
    """
    if rta.event_id != aia.event_id:
        raise ConfigError(f"plot_scenario: episodes of different events ({rta.event_id}, {aia.event_id})")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    p = params or StrategyParams()
    fig, axes = plt.subplots(3, 2, figsize=(12, 9), sharex="col")
    names = labels or (f"{rta.planner}, no prediction (RTA)", f"{aia.planner} + {aia.predictor} (AIA)")
    for col, (ep, label) in enumerate(((rta, names[0]), (aia, names[1]))):
        s = ep.series
        t = s["t_s"].to_numpy()
        v = s["v_ego_mps"].to_numpy()
        lane = s["in_lane"].to_numpy(dtype=bool)
        t_merge = t[np.argmax(lane)] if lane.any() else None
        ax_s, ax_g, ax_v = axes[:, col]
        for ax in (ax_s, ax_g, ax_v):
            _shade(ax, s)
            if t_merge is not None:
                ax.axvline(t_merge, color="k", ls=":", lw=1)
        ax_s.plot(t, s["s_hdv_m"], color="tab:red", label="HDV")
        ax_s.plot(t, s["s_ego_m"], color="tab:blue", label="ADS")
        ax_s.set_ylabel("longitudinal position [m]")
        ax_s.set_title(f"{label}\n(a) positions")
        ax_s.legend(loc="upper left", fontsize=8)
        gap = s["gap_m"].to_numpy()
        ax_g.plot(t, gap, color="k", label="gap (bumper to bumper)")
        ax_g.plot(t, [p.d_s(x) for x in v], color="tab:red", ls="--", label="D_s")
        ax_g.plot(t, [p.d_f(x) for x in v], color="tab:green", ls="--", label="D_f")
        ax_g.plot(t, [p.d_c(x) for x in v], color="tab:blue", ls="--", label="D_c")
        lo_g = min(-2.0, float(np.nanmin(gap)) - 1)
        ax_g.set_ylim(lo_g, max(80.0, 1.2 * p.d_c(float(v.max()))))
        if "branches" in s and (s["branches"] > 1).any():
            on = (s["branches"] > 1).to_numpy()
            ax_g.plot(
                t[on], np.full(int(on.sum()), lo_g + 1.0), "|", color="tab:purple", label="contingency branch"
            )
        ax_g.set_ylabel("gap [m]")
        ax_g.set_title("(b) gap (dotted: HDV enters the ADS's lane)")
        ax_g.legend(loc="upper left", fontsize=8, ncol=2)
        ax_v.plot(t, s["v_hdv_mps"], color="tab:red", label="HDV")
        ax_v.plot(t, v, color="tab:blue", label="ADS (actual)")
        ax_v.set_ylabel("speed [m/s]")
        ax_v.set_xlabel("t [s]")
        ax_v.set_title(
            f"(c) velocities — collision={ep.metrics['collision']}, "
            f"max decel {ep.metrics['max_decel_mps2']:.1f} m/s²"
        )
        ax_v.legend(loc="lower left", fontsize=8)
    handles = [Patch(color=c, label=k.upper()) for k, c in STATE_COLOURS.items() if k != "cruise"]
    fig.legend(
        handles=handles, loc="lower center", ncol=len(handles), title="ADS state (shaded; white: CRUISE)"
    )
    fig.suptitle(title or f"event {rta.event_id} ({rta.population} HDV)")
    fig.tight_layout(rect=(0, 0.05, 1, 0.97))
    out = Path(out)
    try:
        with atomic_open(out, "wb") as fh:
            fig.savefig(fh, format="png", dpi=110)
    finally:
        plt.close(fig)  # a failed write (full disk) leaves no open figure behind
    return out

"""Closed loop: the HDV replays its recorded merge, the ADS obeys its planner through a longitudinal model."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from mpcmerge.data.events import MergeEvent
from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.base import Observation, Planner, PlanStatus, SurroundingVehicle, VehicleState
from mpcmerge.planning.model import actuator_lag_model
from mpcmerge.prediction.base import HISTORY_COLUMNS, Predictor
from mpcmerge.prediction.windows import STATE_COLUMNS
from mpcmerge.sim.metrics import drac_mps2, overlapping, rms_jerk_mps3, tet_s, tit_s2, ttc_s
from mpcmerge.style.classifier import StyleClassifier
from mpcmerge.style.online import OnlineStyleEstimator

__all__ = ["Episode", "Scenario", "ScenarioConfig", "episode_metrics", "make_scenario", "run_episode"]


@dataclass(frozen=True, kw_only=True)
class ScenarioConfig:
    """How an ADS is placed behind a recorded merge."""

    v0_mps: float = 13.72
    """Initial ADS speed (the paper's v_ADS(t0), Table 4) [m/s]."""
    merge_gap_m: float = 2.0
    """Gap the ADS would have to the HDV at the HDV's LCP if it kept v0 (the HDV merges into the
    ADS's safety zone: D_S(13.72) = 10.6 m) [m]."""
    lead_time_s: float = 30.0
    """The episode starts this long before LCP (or at the first recorded HDV sample) [s]."""
    tail_s: float = 10.0
    """The episode ends this long after B (or at the last recorded HDV sample) [s]."""
    dt_s: float = 0.1
    """Control interval [s]."""
    ego_length_m: float = 4.6
    """ADS length [m]."""
    actuator_lag_s: float = 0.0
    """First-order actuator lag of the ADS [s] (0: the acceleration follows the command)."""

    def __post_init__(self) -> None:
        for name in ("v0_mps", "lead_time_s", "tail_s", "dt_s", "ego_length_m"):
            if not np.isfinite(getattr(self, name)) or getattr(self, name) <= 0:
                raise ConfigError(f"ScenarioConfig.{name} must be positive, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class Scenario:
    """One recorded HDV merge and the ADS's start."""

    event_id: int
    """The merge event."""
    population: str
    """The HDV's ground-truth population ('' if unknown)."""
    hdv: pd.DataFrame = field(repr=False)
    """The HDV's canonical rows over the episode (and its full history before it)."""
    hdv_length_m: float
    """HDV length [m]."""
    boundary_d_m: float
    """The merge boundary."""
    t0_s: float
    """Episode start [s]."""
    t1_s: float
    """Episode end [s]."""
    t_lcp_s: float
    """The HDV's recorded LCP [s]."""
    ego0: VehicleState
    """The ADS at t0."""
    config: ScenarioConfig
    """How it was made."""
    t_a_s: float = float("nan")
    """The HDV's recorded point A (start of its lateral manoeuvre), where online style estimation
    starts [s] (NaN: unknown, no style estimate)."""


def make_scenario(
    event: MergeEvent, hdv_track: pd.DataFrame, config: ScenarioConfig | None = None
) -> Scenario:
    """Place an ADS behind a recorded merge (see :class:`ScenarioConfig`).

    Parameters
    ----------
    event
        The merge event.
    hdv_track
        The HDV's full canonical track (all its rows), increasing time.
    config
        Placement and timing.
    """
    cfg = config or ScenarioConfig()
    f = event.features
    t = hdv_track["t_s"].to_numpy()
    t_lcp = float(f["t_LCP_s"])
    t0 = max(float(t[0]), t_lcp - cfg.lead_time_s)
    t1 = min(float(t[-1]), float(f["t_B_s"]) + cfg.tail_s)
    s_lcp = float(np.interp(t_lcp, t, hdv_track["s_m"].to_numpy()))
    length = float(f["length_m"])
    s0 = s_lcp - 0.5 * (length + cfg.ego_length_m) - cfg.merge_gap_m - cfg.v0_mps * (t_lcp - t0)
    return Scenario(
        event_id=int(f["event_id"]),
        population=str(f["population"]),
        hdv=hdv_track,
        hdv_length_m=length,
        boundary_d_m=float(f["boundary_d_m"]),
        t0_s=t0,
        t1_s=t1,
        t_lcp_s=t_lcp,
        ego0=VehicleState(s_m=s0, v_mps=cfg.v0_mps, a_mps2=0.0),
        config=cfg,
        t_a_s=float(f.get("t_A_s", float("nan"))),
    )


@dataclass(frozen=True)
class Episode:
    """Time series of one closed-loop run and its metrics."""

    planner: str
    """Planner name."""
    predictor: str
    """Predictor name (``"none"`` without one)."""
    event_id: int
    """The merge event."""
    population: str
    """HDV ground-truth population."""
    series: pd.DataFrame = field(repr=False)
    """One row per control step: t_s, s/v/a of the ADS, a_cmd, s/v/d of the HDV, in_lane, gap_m,
    p_aggressive, ttc_s, state, status, escalated (MPC: maximum-braking bounds outside RTA),
    solve_time_s, step_time_s."""
    metrics: dict[str, Any]
    """See :func:`episode_metrics`."""


def episode_metrics(
    series: pd.DataFrame, dt_s: float, overlap_m: float, ttc_star_s: float = 3.0
) -> dict[str, Any]:
    """Safety, comfort, efficiency and solver metrics of one episode's series.

    ``overlap_m`` is the sum of the two vehicle lengths (a collision is an overlap in the lane).
    """
    lane = series["in_lane"].to_numpy()
    ttc = series["ttc_s"].to_numpy()
    gap = series["gap_m"].to_numpy()
    ahead = lane & (gap > -overlap_m)  # the HDV in the lane and not wholly behind the ADS
    finite = ttc[np.isfinite(ttc) & ahead]
    drac = drac_mps2(gap, series["v_ego_mps"], series["v_hdv_mps"], lane, overlap_m)
    a = series["a_ego_mps2"].to_numpy()
    solve = series["solve_time_s"].to_numpy()
    counts = Counter(series["state"])
    return {
        "collision": bool(np.any(overlapping(gap, lane, overlap_m))),
        "fallbacks": int(np.sum(series["status"].to_numpy() == PlanStatus.FALLBACK.value)),
        "escalated_steps": int(series["escalated"].sum()) if "escalated" in series else 0,
        "min_ttc_s": float(ttc.min()) if len(ttc) else float("inf"),
        "mean_finite_ttc_s": float(finite.mean()) if len(finite) else float("inf"),
        "tet_s": tet_s(ttc, dt_s, ttc_star_s),
        "tit_s2": tit_s2(ttc, dt_s, ttc_star_s),
        "max_drac_mps2": float(drac.max()) if len(drac) else 0.0,
        "min_gap_in_lane_m": float(gap[ahead].min()) if ahead.any() else float("inf"),
        "max_decel_mps2": float(max(0.0, -a.min())),
        "rms_jerk_mps3": rms_jerk_mps3(a, dt_s),
        "mean_speed_mps": float(series["v_ego_mps"].mean()),
        "distance_m": float(series["s_ego_m"].iloc[-1] - series["s_ego_m"].iloc[0]),
        "time_in_state_s": {k: round(v * dt_s, 3) for k, v in sorted(counts.items())},
        "solve_ms_median": float(np.median(solve) * 1e3),
        "solve_ms_p99": float(np.percentile(solve, 99) * 1e3),
    }


def _prediction_horizon_s(planner: Planner, dt_s: float) -> float:
    """How far ahead the planner looks: its t_p, and the MPC's horizon if longer [s]."""
    params = getattr(planner, "params", None)
    config = getattr(planner, "config", None)
    if params is None and config is not None:
        params = getattr(config, "strategy", None)
    t_p = float(getattr(params, "prediction_horizon_s", 10.0))
    steps = int(getattr(config, "horizon_steps", 0))
    return max(t_p, steps * dt_s)


def run_episode(
    scenario: Scenario,
    planner: Planner,
    predictor: Predictor | None = None,
    style: StyleClassifier | None = None,
) -> Episode:
    """Run one closed loop and return its series and metrics.

    Every control step: the HDV's recorded state is interpolated at ``t``; its history up to ``t``
    goes to the predictor (if any) for a forecast over the planner's prediction horizon; the planner
    returns a command; the ADS moves by the longitudinal model (with the configured actuator lag)
    for one interval. The ADS's speed never goes below 0.

    With a fitted ``style`` classifier (and a predictor), an :class:`OnlineStyleEstimator` receives
    every recorded HDV sample after its point A up to ``t`` (what a sensor at the data rate sees)
    and its ``p_aggressive`` goes to the predictor; before A, and without a classifier, the
    predictor gets ``None`` (its own prior). Point A is the event's recorded one (detecting A
    online is not modelled). The series records the probability used (NaN for none).
    """
    cfg = scenario.config
    dt = cfg.dt_s
    ad, bd = actuator_lag_model(dt, cfg.actuator_lag_s)
    hdv = scenario.hdv
    th = hdv["t_s"].to_numpy()
    cols = {c: hdv[c].to_numpy() for c in ("s_m", "vs_mps", "d_m")}
    n = int(np.floor((scenario.t1_s - scenario.t0_s) / dt + 1e-9)) + 1
    times = scenario.t0_s + dt * np.arange(n)
    x = np.array([scenario.ego0.s_m, scenario.ego0.v_mps, scenario.ego0.a_mps2])
    planner.reset()
    reset = getattr(predictor, "reset", None)
    if callable(reset):
        reset()  # e.g. a RefreshingPredictor's kept forecasts belong to the last episode
    pred_horizon = _prediction_horizon_s(planner, dt)
    estimator = None
    if style is not None and predictor is not None and np.isfinite(scenario.t_a_s):
        estimator = OnlineStyleEstimator(
            style,
            t_a_s=scenario.t_a_s,
            d_a_m=float(np.interp(scenario.t_a_s, th, cols["d_m"])),
            boundary_d_m=scenario.boundary_d_m,
        )
    next_sample = int(np.searchsorted(th, scenario.t_a_s, side="right")) if estimator else 0
    p_aggr: float | None = None
    # select the history columns once: slicing rows of this frame each step is cheap, selecting a
    # list of columns each step is not (pandas copies through its indexers); predictors with an
    # array path (``predict_arrays``) get views of the state arrays instead of a table
    history_frame = hdv[[c for c in ("vehicle_id", *HISTORY_COLUMNS) if c in hdv.columns]]
    fast = getattr(predictor, "predict_arrays", None)
    states = np.column_stack([hdv[c].to_numpy(dtype=float) for c in STATE_COLUMNS])
    vehicle_id = int(hdv["vehicle_id"].iloc[0])
    rows: list[dict[str, Any]] = []
    for t in times:
        s_h = float(np.interp(t, th, cols["s_m"]))
        v_h = float(np.interp(t, th, cols["vs_mps"]))
        d_h = float(np.interp(t, th, cols["d_m"]))
        in_lane = d_h >= scenario.boundary_d_m
        other = SurroundingVehicle(
            vehicle_id=vehicle_id,
            state=VehicleState(s_m=s_h, v_mps=v_h),
            d_m=d_h,
            length_m=scenario.hdv_length_m,
            in_ego_lane=bool(in_lane),
        )
        obs = Observation(
            t_s=float(t),
            ego=VehicleState(s_m=float(x[0]), v_mps=float(x[1]), a_mps2=float(x[2])),
            others=(other,),
            ego_length_m=cfg.ego_length_m,
            lane_boundary_d_m=scenario.boundary_d_m,
        )
        prediction = None
        if predictor is not None:
            upto = int(np.searchsorted(th, t + 1e-9))
            if estimator is not None and next_sample < upto:
                for i in range(next_sample, upto):
                    estimator.push(float(th[i]), float(cols["d_m"][i]))
                next_sample = upto
                p_aggr = estimator.estimate().p_aggressive
            if fast is not None:
                prediction = fast(
                    th[:upto],
                    states[:upto],
                    pred_horizon,
                    dt_s=dt,
                    p_aggressive=p_aggr,
                    vehicle_id=vehicle_id,
                )
            else:
                prediction = predictor.predict(
                    history_frame.iloc[:upto], pred_horizon, dt_s=dt, p_aggressive=p_aggr
                )
        res = planner.plan(obs, prediction)
        gap = s_h - float(x[0]) - 0.5 * (scenario.hdv_length_m + cfg.ego_length_m)
        rows.append(
            {
                "t_s": float(t),
                "s_ego_m": float(x[0]),
                "v_ego_mps": float(x[1]),
                "a_ego_mps2": float(x[2]),
                "a_cmd_mps2": res.accel_mps2,
                "s_hdv_m": s_h,
                "v_hdv_mps": v_h,
                "d_hdv_m": d_h,
                "in_lane": bool(in_lane),
                "gap_m": gap,
                "p_aggressive": float("nan") if p_aggr is None else p_aggr,
                "state": res.state.value,
                "status": res.status.value,
                "escalated": bool(res.braking_escalated),
                "solve_time_s": res.solve_time_s,
                "step_time_s": res.step_time_s,
            }
        )
        x = ad @ x + bd[:, 0] * res.accel_mps2
        if x[1] < 0.0:  # the ADS stops; it does not reverse
            x[1], x[2] = 0.0, max(x[2], 0.0)
    series = pd.DataFrame(rows)
    overlap = scenario.hdv_length_m + cfg.ego_length_m
    series["ttc_s"] = ttc_s(
        series["gap_m"], series["v_ego_mps"], series["v_hdv_mps"], series["in_lane"], overlap
    )
    return Episode(
        planner=planner.name,
        predictor=predictor.name if predictor is not None else "none",
        event_id=scenario.event_id,
        population=scenario.population,
        series=series,
        metrics=episode_metrics(series, dt, overlap),
    )
